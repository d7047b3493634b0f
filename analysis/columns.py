"""The long-table column contract and the measure catalogue, defined once for the analysis.

The long table has one row per trial. Its first columns are fixed (:data:`LONG_TABLE_COLUMNS`,
the contract shared with the study core's exporter); the exporter writes
:data:`AFTER_FIXED_COLUMNS` right after them (the input's network quality); more columns may
follow and are ignored, except ``is_bot`` / ``synthetic``, which mark bot sessions like
``is_pilot`` does.

The catalogue (:data:`MEASURES`) says, per column, how the analysis reports it: its label, the
desirable direction (the paper's arrows), its scale and kind. Questionnaire wording belongs to the
study core; this catalogue only holds what the statistics need, keyed by column name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Literal

#: The columns every long table starts with, in this order (the "Study core" contract).
LONG_TABLE_COLUMNS: tuple[str, ...] = (
    "study_id",
    "participant",
    "is_pilot",
    "task",
    "condition",
    "copilot",
    "gamma",
    "rho",
    "beta",
    "seeding",
    "round",
    "trial_index",
    "goal",
    "status",
    "outcome",
    "success",
    "wrong",
    "time_s",
    "collisions",
    "correct_drawer",
    "correct_object",
    "ease",
    "control",
    "effect",
    "mental_demand",
    "physical_demand",
    "effort",
    "performance",
    "frustration",
)

#: The input's network quality per trial (measured by the server, see docs/analysis.md): the
#: round trip's median and 95th percentile (ms), input messages received per second of the
#: trial, and input frames that reached the server over one control period after the browser
#: sampled them. Empty for trials stored before they were measured (and for bots).
NETWORK_COLUMNS: tuple[str, ...] = (
    "input_rtt_p50_ms",
    "input_rtt_p95_ms",
    "input_msgs_per_s",
    "input_late_frames",
)

#: The columns the exporter writes right after the fixed ones, in this order. They are not part
#: of the fixed contract: the analysis reads tables with or without them.
AFTER_FIXED_COLUMNS: tuple[str, ...] = NETWORK_COLUMNS

#: Optional columns that, when present and true, mark a bot (synthetic) session.
BOT_COLUMNS: tuple[str, ...] = ("is_bot", "synthetic")

#: The trial status that is analysed; every other status (e.g. "aborted") is excluded and counted.
COMPLETED_STATUS = "completed"

#: The three tasks of the study, in the order the paper reports them.
TASK_ORDER: tuple[str, ...] = ("intersection", "block-choice", "drawers")

Kind = Literal["binary", "continuous", "count", "likert"]


@dataclass(frozen=True)
class Measure:
    """How one long-table column is reported.

    ``direction`` is +1 when higher is better (arrow up) and -1 when lower is better (arrow
    down), in the direction the value is *stored*. ``workload_sign`` is set for NASA-TLX items
    only: +1 when a higher stored answer means more workload, -1 when the item's anchors are
    reversed (so ``lo + hi - r`` turns it into "higher = more workload").
    """

    name: str
    label: str
    kind: Kind
    direction: Literal[1, -1]
    scale: tuple[float, float] | None = None
    decimals: int = 2
    group: Literal["performance", "experience", "workload"] = "performance"
    workload_sign: Literal[1, -1] | None = None
    derived: bool = False

    @property
    def arrow(self) -> str:
        """The paper's arrow for the desirable direction, as a Unicode glyph."""
        return "\u2191" if self.direction > 0 else "\u2193"

    @property
    def latex_arrow(self) -> str:
        """The paper's arrow for the desirable direction, in LaTeX math."""
        return r"$\uparrow$" if self.direction > 0 else r"$\downarrow$"

    @property
    def is_workload(self) -> bool:
        """True for the NASA-TLX items."""
        return self.workload_sign is not None

    def normalised(self) -> Measure:
        """This measure after rescoring to "higher = more workload" (TLX items only).

        Every workload item then has lower = better (arrow down); other measures are unchanged.
        """
        if not self.is_workload:
            return self
        return dataclasses.replace(self, direction=-1, workload_sign=1)


def _likert(
    name: str, label: str, hi: int, group: str, direction: int, sign: int | None
) -> Measure:
    return Measure(
        name=name,
        label=label,
        kind="likert",
        direction=direction,  # type: ignore[arg-type]
        scale=(1.0, float(hi)),
        group=group,  # type: ignore[arg-type]
        workload_sign=sign,  # type: ignore[arg-type]
    )


#: The measure catalogue, keyed by long-table column (``crash`` is derived from ``outcome``).
#: NASA-TLX directions follow the paper's Appendix A: every item is asked on 1 = very low,
#: 7 = very high, except Frustration, asked with reversed anchors (1 = very high, 7 = very low).
#: So Mental Demand, Physical Demand and Effort: lower is better; Performance ("How successful
#: were you ...") and Frustration as stored: higher is better (the arrows of tab:survey).
MEASURES: Mapping[str, Measure] = {
    m.name: m
    for m in (
        Measure("success", "Success", "binary", 1),
        Measure("wrong", "Wrong", "binary", -1),
        Measure("crash", "Crash", "binary", -1, derived=True),
        Measure("correct_drawer", "Correct Drawer", "binary", 1),
        Measure("correct_object", "Correct Object", "binary", 1),
        Measure("time_s", "Time (s)", "continuous", -1),
        Measure("collisions", "Collisions", "count", -1),
        _likert("ease", "Ease", 5, "experience", 1, None),
        _likert("control", "Control", 5, "experience", 1, None),
        _likert("effect", "Effect", 5, "experience", 1, None),
        _likert("mental_demand", "Mental Demand", 7, "workload", -1, 1),
        _likert("physical_demand", "Physical Demand", 7, "workload", -1, 1),
        _likert("effort", "Effort", 7, "workload", -1, 1),
        _likert("performance", "Performance", 7, "workload", 1, -1),
        _likert("frustration", "Frustration", 7, "workload", 1, -1),
    )
}

#: The NASA-TLX items in the paper's column order (tab:survey).
WORKLOAD_ITEMS: tuple[str, ...] = (
    "mental_demand",
    "physical_demand",
    "effort",
    "performance",
    "frustration",
)

_EXPERIENCE = ("ease", "control", "effect")


@dataclass(frozen=True)
class TaskSpec:
    """Which measures a task reports: its descriptive table (the paper's columns) and its tests.

    ``stats_measures`` is the order of the Kruskal-Wallis table; a measure without data in the
    task is skipped. ``headers`` overrides a measure's label in this task's descriptive table.
    """

    name: str
    label: str
    table_measures: tuple[str, ...]
    stats_measures: tuple[str, ...]
    decimals: int | None = None
    headers: Mapping[str, str] = field(default_factory=dict)


TASKS: Mapping[str, TaskSpec] = {
    "intersection": TaskSpec(
        name="intersection",
        label="Intersection",
        table_measures=("success", "crash"),
        stats_measures=("success", "crash", "time_s", "collisions", *_EXPERIENCE, *WORKLOAD_ITEMS),
        decimals=3,
        headers={"success": "Success Rate", "crash": "Crash Rate"},
    ),
    "block-choice": TaskSpec(
        name="block-choice",
        label="Block Choice",
        table_measures=("success", "wrong", "time_s", "collisions", *_EXPERIENCE),
        stats_measures=("success", "time_s", "collisions", "wrong", *_EXPERIENCE, *WORKLOAD_ITEMS),
    ),
    "drawers": TaskSpec(
        name="drawers",
        label="Drawers",
        table_measures=(
            "success",
            "correct_drawer",
            "correct_object",
            "time_s",
            "collisions",
            *_EXPERIENCE,
        ),
        stats_measures=(
            "correct_drawer",
            "correct_object",
            "success",
            "time_s",
            "collisions",
            *_EXPERIENCE,
            *WORKLOAD_ITEMS,
        ),
    ),
}


def task_spec(task: str) -> TaskSpec:
    """The spec of a task; an unknown task gets every non-derived measure of the catalogue."""
    if task in TASKS:
        return TASKS[task]
    generic = tuple(name for name, m in MEASURES.items() if not m.derived)
    core = tuple(name for name in generic if not MEASURES[name].is_workload)
    return TaskSpec(
        name=task, label=task.replace("-", " ").title(), table_measures=core, stats_measures=generic
    )


def order_tasks(tasks: Iterable[str]) -> list[str]:
    """Tasks in the paper's order, unknown tasks after them alphabetically."""
    unique = set(tasks)
    known = [t for t in TASK_ORDER if t in unique]
    return known + sorted(unique - set(TASK_ORDER))


def copilot_rank(copilot: object) -> int:
    """Sort key of a copilot kind: No Copilot, then State-Based, then DiSCo, then others."""
    if copilot is None or (isinstance(copilot, float) and copilot != copilot):
        return 0
    key = "".join(ch for ch in str(copilot).lower() if ch.isalnum())
    if key in {"", "none", "no", "nocopilot", "off"}:
        return 0
    if key.startswith("state"):
        return 1
    if key.startswith("disco"):
        return 2
    return 3
