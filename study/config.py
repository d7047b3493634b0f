"""A study's configuration as validated data, loadable from TOML or JSON.

Every field except ``task`` has a default taken from the paper, so a file holding only
``task = "block-choice"`` (and perhaps ``trials_per_condition = 2``) is a complete study:
three conditions — No Copilot; State-Based; DiSCo, both at the task's copilot preset (the task
registry, :mod:`sim.tasks`) — in a randomized interleaved order, the paper's corruption, the
task's time limit, Ease / Control / Effect and the NASA-TLX items after every trial, a
five-minute No Copilot practice and Appendix B's demographics form.

Invalid input raises :class:`~study.errors.StudyConfigError` whose message names the field
(``conditions[1].gamma: ...``). A study stores :meth:`StudyConfig.resolved` — defaults that
depend on the task (time limit, goals, every copilot parameter a condition leaves out) and the
random seed filled in — as its snapshot.
"""

from __future__ import annotations

import json
import secrets
import tomllib
from pathlib import Path
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from core.kinds import COPILOT_KINDS, CopilotKind, Seeding
from sim.tasks import TASK_NAMES, task_spec
from study.corruption import CorruptionConfig, CorruptionKind
from study.errors import StudyConfigError
from study.questionnaires import FormField, default_demographics

OrderScheme = Literal["randomized-interleaved", "latin-square", "blocked"]
ORDER_SCHEMES: tuple[str, ...] = get_args(OrderScheme)

# Which copilot parameters apply to which kind. Parameters that do not apply must be left out
# (they are stored as null); those that apply and are left out get the task's preset when the
# study is resolved (:func:`task_preset`).
_PARAMS: dict[str, tuple[str, ...]] = {
    "none": (),
    "state-based": ("gamma", "checkpoint"),
    "disco": ("gamma", "rho", "beta", "seeding", "replan_interval", "checkpoint"),
}
_ALL_PARAMS: tuple[str, ...] = _PARAMS["disco"]
assert set(_PARAMS) == set(COPILOT_KINDS)


def task_preset(task: str, copilot: str) -> dict[str, Any]:
    """The copilot parameters a condition of ``copilot`` on ``task`` gets when it leaves them
    out: the task's preset (:class:`sim.tasks.TaskSpec` ``disco`` / ``state_based_gamma``).
    ``replan_interval`` stays None (the copilot's real-time preset) and is not listed."""
    spec = task_spec(task)
    if copilot == "disco":
        return spec.disco.as_dict()
    if copilot == "state-based":
        return {"gamma": spec.state_based_gamma}
    return {}


class ConditionConfig(BaseModel):
    """One experimental condition: a label the experimenter reads and a copilot with parameters.

    ``gamma`` (diffusion ratio), ``rho`` (inpainting ratio), ``beta`` (blending ratio) are in
    [0, 1]; ``seeding`` is ``user`` (user-centric anchoring) or ``hybrid``; left out, each gets
    the task's preset when the study is resolved (:meth:`StudyConfig.resolved`).
    ``replan_interval`` in frames (None: the copilot's real-time preset, a new plan every
    frame); ``checkpoint`` the policy file (None: ``<checkpoint dir>/<task>-<diffusion|
    state-based>.pt``, see :mod:`study.runner`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    label: str = Field(min_length=1, max_length=80)
    copilot: CopilotKind = "none"
    gamma: float | None = Field(default=None, ge=0.0, le=1.0)
    rho: float | None = Field(default=None, ge=0.0, le=1.0)
    beta: float | None = Field(default=None, ge=0.0, le=1.0)
    seeding: Seeding | None = None
    replan_interval: int | None = Field(default=None, ge=1)
    checkpoint: str | None = Field(default=None, min_length=1)

    @model_validator(mode="before")
    @classmethod
    def _only_applicable_params(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        kind = data.get("copilot", "none")
        if kind not in _PARAMS:
            return data  # the Literal check reports it
        for name in _ALL_PARAMS:
            if name not in _PARAMS[kind] and data.get(name) is not None:
                raise ValueError(f"{name} does not apply to copilot {kind!r}")
        return data

    def copilot_params(self) -> dict[str, Any]:
        """The parameters that apply to this copilot kind (without the checkpoint); None where
        left out (the task's preset, filled in by :meth:`StudyConfig.resolved`)."""
        return {name: getattr(self, name) for name in _PARAMS[self.copilot] if name != "checkpoint"}

    def with_task_preset(self, task: str) -> ConditionConfig:
        """A copy with every parameter left out set to ``task``'s preset (:func:`task_preset`)."""
        preset = task_preset(task, self.copilot)
        update = {k: v for k, v in preset.items() if getattr(self, k) is None}
        return self.model_copy(update=update) if update else self


def _default_conditions() -> tuple[ConditionConfig, ...]:
    return (
        ConditionConfig(label="No Copilot", copilot="none"),
        ConditionConfig(label="State-Based Copilot", copilot="state-based"),
        ConditionConfig(label="DiSCo", copilot="disco"),
    )


class CorruptionSettings(BaseModel):
    """The corruption applied to every input (see :mod:`study.corruption`): a preset + overrides."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: CorruptionKind = "paper"
    delay_frames: int | None = Field(default=None, ge=0, le=100)
    delay_prob: float | None = Field(default=None, ge=0.0, le=1.0)
    negate_prob: float | None = Field(default=None, ge=0.0, le=1.0)
    pedal_index: int | None = Field(default=None, ge=0)
    pedal_zero_prob: float | None = Field(default=None, ge=0.0, le=1.0)

    def runtime(self) -> CorruptionConfig:
        """The :class:`CorruptionConfig` the runner uses."""
        overrides = {k: v for k, v in self.model_dump().items() if k != "kind" and v is not None}
        return CorruptionConfig.preset(self.kind, **overrides)


class QuestionnaireSchedule(BaseModel):
    """When each instrument is asked. ``every-block``: after the last trial of each condition
    block (only meaningful, and only allowed, with the ``blocked`` order scheme)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ease_control_effect: Literal["every-trial", "never"] = "every-trial"
    nasa_tlx: Literal["every-trial", "every-block", "never"] = "every-trial"


class PracticeConfig(BaseModel):
    """The practice period before the trials (the paper gave 5 minutes), stored but flagged.

    Practice time is the simulated time of finished practice trials, so it means the same for a
    live participant and a fast bot. ``duration_s = 0`` skips practice.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    duration_s: float = Field(default=300.0, ge=0.0, le=3600.0)
    condition: ConditionConfig = Field(
        default_factory=lambda: ConditionConfig(label="Practice", copilot="none")
    )


class ConsentConfig(BaseModel):
    """The consent text shown first; its version is stored with the participant's consent."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    text: str = (
        "You are invited to take part in a study of shared control of a simulated robot. "
        "You will control the robot with an input device while a software assistant may help. "
        "Taking part is voluntary and you may stop at any time. Your answers are stored under "
        "a code, not your name."
    )
    version: str = "1"


class StudyConfig(BaseModel):
    """A whole study. Only ``task`` is required."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    task: str
    name: str = ""
    conditions: tuple[ConditionConfig, ...] = Field(default_factory=_default_conditions)
    trials_per_condition: int = Field(default=4, ge=1, le=200)
    time_limit_s: float | None = Field(default=None, gt=0.0, le=3600.0)
    goals: tuple[str, ...] | None = Field(default=None, min_length=1)
    corruption: CorruptionSettings = Field(default_factory=CorruptionSettings)
    order_scheme: OrderScheme = "randomized-interleaved"
    rerun_aborted: Literal["end-of-round", "end-of-session", "never"] = "end-of-round"
    max_attempts: int = Field(default=3, ge=1, le=10)
    questionnaires: QuestionnaireSchedule = Field(default_factory=QuestionnaireSchedule)
    practice: PracticeConfig = Field(default_factory=PracticeConfig)
    demographics: tuple[FormField, ...] = Field(default_factory=default_demographics)
    consent: ConsentConfig = Field(default_factory=ConsentConfig)
    instructions: str | None = None
    seed: int | None = Field(default=None, ge=0, lt=2**63)

    @field_validator("task")
    @classmethod
    def _known_task(cls, task: str) -> str:
        if task not in TASK_NAMES:
            raise ValueError(f"unknown task {task!r}; expected one of {list(TASK_NAMES)}")
        return task

    @field_validator("conditions")
    @classmethod
    def _some_conditions(
        cls, conditions: tuple[ConditionConfig, ...]
    ) -> tuple[ConditionConfig, ...]:
        if not 1 <= len(conditions) <= 12:
            raise ValueError(f"need 1 to 12 conditions, got {len(conditions)}")
        return conditions

    @model_validator(mode="after")
    def _consistent(self) -> StudyConfig:
        labels = [c.label for c in self.conditions]
        dupes = sorted({x for x in labels if labels.count(x) > 1})
        if dupes:
            raise ValueError(f"conditions: duplicate labels {dupes}")
        if self.practice.condition.label in labels:
            raise ValueError(
                f"practice.condition.label {self.practice.condition.label!r} is also the label "
                "of a main condition"
            )
        if self.questionnaires.nasa_tlx == "every-block" and self.order_scheme != "blocked":
            raise ValueError(
                "questionnaires.nasa_tlx = 'every-block' needs order_scheme = 'blocked' "
                f"(got {self.order_scheme!r}); use 'every-trial'"
            )
        names = [f.name for f in self.demographics]
        if len(set(names)) != len(names):
            raise ValueError(f"demographics: duplicate field names {names}")
        if self.goals is not None:
            if len(set(self.goals)) != len(self.goals):
                raise ValueError(f"goals: duplicates in {list(self.goals)}")
            known = task_facts(self.task)["goals"]
            bad = [g for g in self.goals if g not in known]
            if bad:
                raise ValueError(f"goals: {bad} are not goals of {self.task}; expected {known}")
        return self

    # -- construction -------------------------------------------------------------------

    @classmethod
    def parse(cls, data: dict[str, Any], source: str = "study config") -> StudyConfig:
        """Validate ``data``; raises :class:`StudyConfigError` naming each bad field."""
        if not isinstance(data, dict):
            raise StudyConfigError(f"invalid {source}: expected a table/object at the top level")
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise StudyConfigError(f"invalid {source}: {format_validation_error(exc)}") from None

    def resolved(self) -> StudyConfig:
        """A copy with the task-dependent defaults and the seed filled in (the stored snapshot):
        time limit, goals, and the task's copilot preset for every parameter a condition (or the
        practice condition) leaves out."""
        facts = task_facts(self.task)
        update: dict[str, Any] = {
            "conditions": tuple(c.with_task_preset(self.task) for c in self.conditions),
            "practice": self.practice.model_copy(
                update={"condition": self.practice.condition.with_task_preset(self.task)}
            ),
        }
        if self.time_limit_s is None:
            update["time_limit_s"] = facts["time_limit_s"]
        if self.goals is None:
            update["goals"] = tuple(facts["goals"])
        if self.seed is None:
            update["seed"] = secrets.randbits(62)
        out = self.model_copy(update=update)
        try:
            from study.corruption import Corruptor

            Corruptor(out.corruption.runtime(), len(facts["action_fields"]), [0])
        except ValueError as exc:
            raise StudyConfigError(f"invalid study config: {exc}") from None
        return out

    def snapshot(self) -> dict[str, Any]:
        """JSON-ready dict of this config (store :meth:`resolved` 's)."""
        return self.model_dump(mode="json")


def format_validation_error(exc: ValidationError) -> str:
    """Pydantic's errors as ``field.path: message`` joined by ``; ``."""
    parts = []
    for err in exc.errors():
        loc = ""
        for piece in err["loc"]:
            if isinstance(piece, int):
                loc += f"[{piece}]"
            else:
                loc += f".{piece}" if loc else str(piece)
        msg = str(err["msg"]).removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
        shown = f"{loc}: {msg}" if loc else msg
        if "input" in err and err["type"] not in ("missing", "extra_forbidden") and loc:
            value = err["input"]
            if not isinstance(value, dict | list):
                shown += f" (got {value!r})"
        parts.append(shown)
    return "; ".join(parts)


def load_study_config(path: str | Path) -> StudyConfig:
    """Read a study config from a ``.toml`` or ``.json`` file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise StudyConfigError(f"cannot read study config {p}: {exc.strerror}") from None
    suffix = p.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            raise StudyConfigError(f"study config {p} must end in .toml or .json")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise StudyConfigError(f"cannot parse study config {p}: {exc}") from None
    return StudyConfig.parse(data, source=f"study config {p}")


def task_facts(task: str) -> dict[str, Any]:
    """The facts about ``task`` a study stores (goals, fields, time limit, control period)."""
    from sim.tasks import task_spec

    spec = task_spec(task)
    return {
        "goals": list(spec.goals),
        "obs_fields": list(spec.obs_fields),
        "action_fields": list(spec.action_fields),
        "time_limit_s": float(spec.time_limit_s),
        "control_dt": float(spec.control_dt),
    }
