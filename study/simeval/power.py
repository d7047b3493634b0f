"""``disco power``: simulated power of a configured study, per measure, comparison and size.

What is simulated: the study as configured — its conditions (copilot, γ, ρ, β, seeding,
checkpoint), ``trials_per_condition``, goals, order scheme and corruption — with surrogate
participants driven by one pilot's human model (the pilot's own corruption is replaced by the
study's, as for bots). What is analysed: each simulated long table, by the study's own analysis
(:func:`analysis.analyze_frame`). What is reported: per participant count, measure and
comparison (Kruskal-Wallis, every Holm-corrected pairwise rank-sum test, Friedman and every
Holm-corrected signed-rank pair over participant means), the share of simulated datasets with
p < α and its Monte-Carlo standard error ``sqrt(p (1 - p) / sims)``.

The pool design (an episode of an arm task is too expensive to simulate afresh for every
dataset): ``pool`` simulated participants are run once. Participant ``j`` gets the goals the
study would assign (:func:`study.order.plan_sequence` with the study's order scheme, its own
order seed and participant index ``j``) and a fixed block of episode seeds per condition; by
default the blocks of different conditions differ, as a study's trials do (each planned trial
has its own seed), and ``common_seeds`` gives every condition the same block instead. Each
simulated dataset draws ``n`` participants *without replacement* from the pool (a numpy
generator seeded from ``seed`` and ``n``), builds the long table of their trials and analyses
it (:func:`power_from_pool`, the part that needs no simulator). Datasets overlap more as ``n``
nears the pool size, so the Monte-Carlo error then understates the uncertainty; a larger pool
lessens that.

Left out: questionnaire answers (no answer model is fitted to people; the bots' synthetic
answers are no model of people), learning, fatigue and order effects (the simulation has no
learning model, so the order scheme changes only the ``round`` / ``trial_index`` columns), and
differences between people beyond their episodes (every participant has the pilot's human
model), which makes the per-participant tests optimistic.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from analysis import MEASURES, AnalysisConfig, AnalysisResult, analyze_frame
from analysis.columns import LONG_TABLE_COLUMNS, WORKLOAD_ITEMS
from analysis.columns import task_spec as analysis_task_spec
from analysis.stats import PAIR_TEST_DESCRIPTIONS, check_alpha, check_test
from core.hashing import file_sha256
from sim.tasks import task_spec
from sim.version import code_version, library_versions
from study.config import ConditionConfig, StudyConfig
from study.order import plan_sequence
from study.pilots import PilotConfig
from study.simeval.compare import csv_text
from study.simeval.errors import SimEvalError
from study.simeval.jobs import CellJob, run_jobs, snapshot

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: Participants per simulation job: a condition's pool is split into jobs of this many, so the
#: workers share the work; fixed, so the seeds (and results) do not depend on the worker count.
POOL_CHUNK = 8

#: The most participants in a pool and the most simulated datasets per participant count.
MAX_POOL = 2000
MAX_SIMS = 100_000

DRAWER_COLUMNS: tuple[str, ...] = ("correct_drawer", "correct_object")
EXPERIENCE_ITEMS: tuple[str, ...] = ("ease", "control", "effect")
QUESTIONNAIRE_ITEMS: tuple[str, ...] = (*EXPERIENCE_ITEMS, *WORKLOAD_ITEMS)
NO_ANSWER_MODEL = (
    "questionnaire answer: no answer model is fitted to people (the bots' synthetic answers "
    "are no model of people), so the column is left empty"
)

#: Column order of ``power.csv`` (one row per participant count, measure and comparison).
POWER_COLUMNS: tuple[str, ...] = (
    "participants",
    "measure",
    "comparison",
    "test",
    "level",
    "a",
    "b",
    "sims",
    "rejections",
    "untestable",
    "power",
    "mc_se",
)


class PowerError(SimEvalError):
    """A bad power request (participant counts, pool, sims, a study that cannot be simulated)."""


# ------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class PowerSettings:
    """How the power is estimated (every value is stored with the result)."""

    participants: tuple[int, ...]
    sims: int = 200
    pool: int | None = None  # None: 2 × the largest participant count
    alpha: float = 0.01
    test: str = "mannwhitney"
    seed: int = 0
    common_seeds: bool = False

    def __post_init__(self) -> None:
        counts = self.participants
        if not counts:
            raise PowerError("participants must list at least one count")
        for n in counts:
            if isinstance(n, bool) or not isinstance(n, int) or n < 2:
                raise PowerError(f"participant counts must be integers >= 2, got {n!r}")
        if len(set(counts)) != len(counts) or list(counts) != sorted(counts):
            raise PowerError(f"participant counts must be increasing, got {list(counts)}")
        for name, v, top in (("sims", self.sims, MAX_SIMS), ("pool", self.pool, MAX_POOL)):
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= top:
                raise PowerError(f"{name} must be an integer in [1, {top}], got {v!r}")
        if self.pool is not None and self.pool < counts[-1]:
            raise PowerError(
                f"participant count {counts[-1]} exceeds the pool of {self.pool}: datasets "
                "draw participants without replacement from the pool (raise --pool)"
            )
        if self.pool is None and 2 * counts[-1] > MAX_POOL:
            raise PowerError(f"participant counts must be <= {MAX_POOL // 2} (pool: 2 × the most)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise PowerError(f"seed must be an integer >= 0, got {self.seed!r}")
        check_alpha(self.alpha)
        check_test(self.test)

    @property
    def pool_size(self) -> int:
        return self.pool if self.pool is not None else 2 * self.participants[-1]


def parse_participants(text: str) -> tuple[int, ...]:
    """``"6,10,16"`` → ``(6, 10, 16)``: integers >= 2, sorted, duplicates dropped."""
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise PowerError(f"--participants must list participant counts, got {text!r}")
    out: set[int] = set()
    for item in items:
        try:
            n = int(item)
        except ValueError:
            raise PowerError(f"--participants: {item!r} is not a whole number") from None
        if n < 2:
            raise PowerError(f"--participants: {n} is fewer than 2 participants")
        out.add(n)
    return tuple(sorted(out))


def mc_error(power: float, sims: int) -> float:
    """Monte-Carlo standard error of a rejection rate estimated from ``sims`` datasets."""
    return math.sqrt(power * (1.0 - power) / sims)


# ------------------------------------------------------------------------------ the study
@dataclass(frozen=True)
class PlannedCondition:
    """One study condition as simulated: its config, copilot and checkpoint file."""

    config: ConditionConfig
    copilot: dict[str, Any]  # CopilotConfig.to_dict()
    checkpoint: str | None

    @property
    def label(self) -> str:
        return self.config.label


@dataclass(frozen=True)
class StudyPlan:
    """What of a (resolved) study the simulation needs."""

    config: StudyConfig
    conditions: tuple[PlannedCondition, ...]
    source: str
    study_id: str = "sim"

    @property
    def task(self) -> str:
        return self.config.task


def study_plan(
    config: StudyConfig,
    roots: Sequence[Path] | None = None,
    source: str = "study config",
    study_id: str = "sim",
) -> StudyPlan:
    """The plan of a *resolved* study config (:meth:`StudyConfig.resolved` or a stored one):
    each condition's copilot (:func:`study.runner.copilot_config`) and checkpoint
    (:func:`study.runner.checkpoint_path` in ``roots``, its SHA-256 checked, loaded once)."""
    from policies.checkpoint import load_checkpoint, policy_kind_for
    from policies.checkpoint_paths import check_sha256
    from study.runner import checkpoint_path, copilot_config

    task = config.task
    if config.goals is None or config.time_limit_s is None:
        raise PowerError("the study config must be resolved (goals and time limit filled in)")
    default_limit = task_spec(task).time_limit_s
    if abs(float(config.time_limit_s) - default_limit) > 1e-9:
        raise PowerError(
            f"time_limit_s = {config.time_limit_s:g} differs from the {task} task's "
            f"{default_limit:g} s, which the simulation runs; power for another time limit is "
            "not simulated"
        )
    out = []
    loaded: set[str] = set()
    for cond in config.conditions:
        path = None
        if cond.copilot != "none":
            file = check_sha256(checkpoint_path(cond, task, roots), cond.checkpoint_sha256)
            path = str(file)
            if path not in loaded:
                load_checkpoint(file, kind=policy_kind_for(cond.copilot), task=task)
                loaded.add(path)
        out.append(PlannedCondition(cond, copilot_config(cond, task).to_dict(), path))
    return StudyPlan(config, tuple(out), source, study_id)


def load_plan(config: str | Path | None, study: int | None, db: str | None = None) -> StudyPlan:
    """The plan of a study config file (resolved as ``disco study create`` would; a
    ``registry:NAME`` checkpoint is looked up in ``db``) or of stored study ``study`` in ``db``;
    exactly one of ``config`` and ``study``."""
    from policies.checkpoint_paths import registry_name

    if (config is None) == (study is None):
        raise PowerError("give --config FILE or --study ID (one of them)")
    from study.db import open_database, transaction
    from study.registry import engine_checkpoint_roots

    if config is not None:
        from study.config import load_study_config

        cfg = load_study_config(config)
        named = [c.checkpoint for c in cfg.conditions if registry_name(c.checkpoint)]
        if not named:
            return study_plan(cfg.resolved(), source=f"config {config}")
        from study.registry_configs import resolve_study_checkpoints

        engine = open_database(db)
        roots = engine_checkpoint_roots(engine)
        resolved = resolve_study_checkpoints(engine, cfg).resolved(roots)
        return study_plan(resolved, roots, source=f"config {config}")
    from study.store import get_study, study_config

    engine = open_database(db)
    with transaction(engine) as session:
        row = get_study(session, int(study))  # type: ignore[arg-type]
        cfg, study_id = study_config(row), str(row.id)
    url = engine.url.render_as_string(hide_password=True)
    return study_plan(cfg, engine_checkpoint_roots(engine), f"study {study_id} in {url}", study_id)


def simulated_pilot(pilot: PilotConfig, plan: StudyPlan) -> PilotConfig:
    """The pilot's human model with the study's corruption (its own is not used)."""
    return PilotConfig(
        kind=pilot.kind,
        human=pilot.human,
        corruption=plan.config.corruption.runtime(),
        overrides=dict(pilot.overrides),
    )


# ------------------------------------------------------------------------------ seeds
def order_seed(seed: int, participant: int) -> int:
    """The order seed of pool participant ``participant`` (its goals and condition order)."""
    return int(np.random.SeedSequence([int(seed), 0x0DE5, participant]).generate_state(1)[0])


def job_seed(seed: int, condition: int | None, chunk: int) -> int:
    """The seed of a simulation job (``condition`` None: common seeds, the same in every
    condition); participant ``i`` of the job gets ``episode_seeds(job_seed, i, trials)``."""
    cond = 0 if condition is None else condition + 1
    return int(np.random.SeedSequence([int(seed), 0x9013, cond, chunk]).generate_state(1)[0])


def draw_entropy(seed: int, n: int) -> list[int]:
    """The ``SeedSequence`` entropy of the draws of the datasets of ``n`` participants."""
    return [int(seed), 0xD4A5, int(n)]


def participant_code(j: int) -> str:
    return f"sim-{j + 1:04d}"


# ------------------------------------------------------------------------------ the pool
@dataclass(frozen=True)
class PoolJob:
    """A simulation job and where its episodes go: (participant, condition, planned trials)."""

    job: CellJob
    condition: int
    participants: tuple[int, ...]


def _planned(plan: StudyPlan, pool: int, seed: int) -> list[dict[int, list[Any]]]:
    """Per pool participant: condition index → its planned trials in repetition order."""
    cfg = plan.config
    assert cfg.goals is not None
    out = []
    for j in range(pool):
        trials = plan_sequence(
            cfg.order_scheme,
            len(plan.conditions),
            cfg.goals,
            cfg.trials_per_condition,
            order_seed(seed, j),
            participant_index=j,
        )
        by_cond: dict[int, list[Any]] = {c: [] for c in range(len(plan.conditions))}
        for t in trials:
            by_cond[t.condition].append(t)
        for c in by_cond:
            by_cond[c].sort(key=lambda t: t.repetition)
        out.append(by_cond)
    return out


def pool_jobs(
    plan: StudyPlan,
    pilot: PilotConfig,
    settings: PowerSettings,
    checkpoints: dict[str, str] | None = None,
    batch_size: int | None = None,
) -> tuple[list[PoolJob], list[dict[int, list[Any]]]]:
    """The jobs that simulate the pool (one per condition and :data:`POOL_CHUNK` participants)
    and every participant's planned trials. ``checkpoints``: a copy of each condition's file
    to read instead (by original path)."""
    pool = settings.pool_size
    planned = _planned(plan, pool, settings.seed)
    trials = plan.config.trials_per_condition
    jobs = []
    for c, cond in enumerate(plan.conditions):
        for k, start in enumerate(range(0, pool, POOL_CHUNK)):
            members = tuple(range(start, min(pool, start + POOL_CHUNK)))
            goals = tuple(tuple(t.goal for t in planned[j][c]) for j in members)
            path = cond.checkpoint
            job = CellJob(
                key=f"c{c}-p{k}",
                task=plan.task,
                pilot=pilot.as_dict(),
                copilot=cond.copilot,
                episodes=trials,
                repeats=len(members),
                seed=job_seed(settings.seed, None if settings.common_seeds else c, k),
                checkpoint=(checkpoints or {}).get(path, path) if path else None,
                batch_size=batch_size,
                goals=goals,
                records=True,
            )
            jobs.append(PoolJob(job, c, members))
    return jobs, planned


def _opt(value: Any, kind: type) -> Any:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    return kind(value)


def trial_row(
    plan: StudyPlan, condition: int, participant: int, trial: Any, episode: dict[str, Any]
) -> dict[str, Any]:
    """One long-table row of a simulated trial, its columns filled as the export fills them
    (:func:`study.export.long_table`); questionnaire columns empty."""
    cond = plan.conditions[condition].config
    m = episode["metrics"]
    outcome = str(episode["outcome"])
    row: dict[str, Any] = dict.fromkeys(LONG_TABLE_COLUMNS)
    row.update(
        study_id=plan.study_id,
        participant=participant_code(participant),
        is_pilot=False,
        task=plan.task,
        condition=cond.label,
        copilot=cond.copilot,
        gamma=cond.gamma,
        rho=cond.rho,
        beta=cond.beta,
        seeding=cond.seeding,
        round=int(trial.round) + 1,
        trial_index=int(trial.index) + 1,
        goal=episode["goal"],
        status="completed",
        outcome=outcome,
        success=outcome == "success",
        wrong=outcome == "wrong",
        time_s=_opt(m.get("time_s"), float),
        collisions=_opt(m.get("collisions"), int),
        correct_drawer=_opt(m.get("correct_drawer"), bool),
        correct_object=_opt(m.get("correct_object"), bool),
    )
    row["seed"] = int(episode["seed"])
    row["repetition"] = int(trial.repetition)
    return row


def simulate_pool(
    plan: StudyPlan,
    pilot: PilotConfig,
    settings: PowerSettings,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    batch_size: int | None = None,
    progress: Callable[[], None] | None = None,
) -> tuple[pd.DataFrame, dict[str, int], list[dict[str, Any]]]:
    """Simulate the pool: its long table (with ``seed`` and ``repetition`` columns), the seed
    of every job and the failed jobs (any failure leaves the table empty)."""
    with tempfile.TemporaryDirectory(prefix="disco-power-") as tmp:
        files = sorted({c.checkpoint for c in plan.conditions if c.checkpoint})
        copies = snapshot({f"f{i}": p for i, p in enumerate(files)}, tmp)
        by_path = {p: copies[f"f{i}"] for i, p in enumerate(files)}
        jobs, planned = pool_jobs(plan, pilot, settings, by_path, batch_size)
        results: dict[str, dict[str, Any]] = {}
        failures: list[dict[str, Any]] = []
        run_jobs(
            [pj.job for pj in jobs],
            lambda job, res: results.__setitem__(job.key, res),
            lambda job, msg: failures.append(
                {"job": job.key, "params": job.describe(), "error": msg}
            ),
            workers=workers,
            ray_address=ray_address,
            progress=progress,
        )
    seeds = {pj.job.key: pj.job.seed for pj in jobs}
    columns = [*LONG_TABLE_COLUMNS, "seed", "repetition"]
    if failures:
        return pd.DataFrame(columns=columns), seeds, failures
    rows = []
    for pj in jobs:
        episodes = results[pj.job.key]["episodes"]
        for j, reps in zip(pj.participants, episodes, strict=True):
            for trial, episode in zip(planned[j][pj.condition], reps, strict=True):
                rows.append(trial_row(plan, pj.condition, j, trial, episode))
    table = pd.DataFrame.from_records(rows, columns=columns)
    table = table.sort_values(["participant", "trial_index"], kind="stable")
    return table.reset_index(drop=True), seeds, failures


# ------------------------------------------------------------------------------ power
def _comparisons(result: AnalysisResult) -> list[tuple[tuple[str, str, str, str], bool, bool]]:
    """``((measure, test, a, b), significant, testable)`` of every test the analysis ran."""
    out = []
    for k in result.kruskal:
        out.append(((k.measure, "kruskal-wallis", "*", "*"), k.significant, k.testable))
    for p in result.pairwise:
        out.append(((p.measure, p.test, p.a, p.b), p.significant, p.testable))
    for f in result.friedman:
        out.append(((f.measure, "friedman", "*", "*"), f.significant, f.testable))
    for s in result.signed_rank:
        out.append(((s.measure, "signed-rank", s.a, s.b), s.significant, s.testable))
    return out


_TEST_RANK = {"kruskal-wallis": 0, "friedman": 2, "signed-rank": 3}  # pairwise rank-sum: 1


def comparison_name(test: str, a: str, b: str) -> str:
    """How a comparison is named in the tables and the plot's legend."""
    if test == "kruskal-wallis":
        return "Kruskal-Wallis"
    if test == "friedman":
        return "Friedman (participant means)"
    if test == "signed-rank":
        return f"{a} vs {b} (signed-rank, Holm)"
    return f"{a} vs {b} (rank-sum, Holm)"


def power_from_pool(
    table: pd.DataFrame,
    participants: Sequence[int],
    sims: int,
    seed: int,
    config: AnalysisConfig,
    progress: Callable[[], None] | None = None,
) -> list[dict[str, Any]]:
    """The power of every comparison the analysis makes, per participant count.

    ``table``: a long table of a pool of participants (every one with trials in every
    condition). For each ``n`` in ``participants``, ``sims`` datasets each draw ``n`` of the
    pool's participants without replacement (``numpy.random.default_rng(SeedSequence(
    draw_entropy(seed, n)))``) and are analysed with ``config``; a comparison's power is the
    share of datasets where it is significant (a test that could not be run counts as not
    significant, and is counted in ``untestable``). One row per (n, measure, comparison).
    """
    codes = list(dict.fromkeys(table["participant"].astype(str)))
    if isinstance(sims, bool) or not isinstance(sims, int) or not 1 <= sims <= MAX_SIMS:
        raise PowerError(f"sims must be an integer in [1, {MAX_SIMS}], got {sims!r}")
    for n in participants:
        if n < 2 or n > len(codes):
            raise PowerError(
                f"cannot draw {n} participants without replacement from a pool of {len(codes)}"
            )
    index = table.groupby(table["participant"].astype(str), sort=False).indices
    base = table[list(LONG_TABLE_COLUMNS)]
    rows: list[dict[str, Any]] = []
    for n in participants:
        rng = np.random.default_rng(np.random.SeedSequence(draw_entropy(seed, n)))
        counts: dict[tuple[str, str, str, str], list[int]] = {}
        for _ in range(sims):
            chosen = np.sort(rng.choice(len(codes), size=n, replace=False))
            frame = base.iloc[np.concatenate([index[codes[i]] for i in chosen])]
            for key, significant, testable in _comparisons(analyze_frame(frame, config)):
                tally = counts.setdefault(key, [0, 0, 0])
                tally[0] += 1
                tally[1] += int(significant)
                tally[2] += int(not testable)
            if progress is not None:
                progress()
        measures = list(dict.fromkeys(key[0] for key in counts))
        keys = sorted(
            counts,
            key=lambda k: (measures.index(k[0]), _TEST_RANK.get(k[1], 1)),
        )  # stable: pairs stay in the conditions' order
        for measure, test, a, b in keys:
            seen, rejected, untestable = counts[(measure, test, a, b)]
            untestable += sims - seen  # a measure without data in some datasets
            power = rejected / sims
            rows.append(
                {
                    "participants": int(n),
                    "measure": measure,
                    "comparison": comparison_name(test, a, b),
                    "test": test,
                    "level": "participants" if test in ("friedman", "signed-rank") else "trials",
                    "a": a,
                    "b": b,
                    "sims": sims,
                    "rejections": rejected,
                    "untestable": untestable,
                    "power": power,
                    "mc_se": mc_error(power, sims),
                }
            )
    return rows


def left_out_measures(plan: StudyPlan, table: pd.DataFrame) -> list[dict[str, str]]:
    """The analysis's measures of the task that get no power, each with the reason."""
    cfg = plan.config.questionnaires
    asked = {
        **dict.fromkeys(EXPERIENCE_ITEMS, cfg.ease_control_effect != "never"),
        **dict.fromkeys(WORKLOAD_ITEMS, cfg.nasa_tlx != "never"),
    }
    out = []
    for name in analysis_task_spec(plan.task).stats_measures:
        if name in QUESTIONNAIRE_ITEMS:
            why = NO_ANSWER_MODEL if asked[name] else "not asked by this study"
        elif MEASURES[name].derived or table[name].notna().any():
            continue
        else:
            why = f"the {plan.task} task records no value for it"
        out.append({"measure": name, "label": MEASURES[name].label, "why": why})
    return out


def _pool_summary(plan: StudyPlan, table: pd.DataFrame) -> list[dict[str, Any]]:
    out = []
    for cond in plan.conditions:
        rows = table[table["condition"] == cond.label]
        summary: dict[str, Any] = {"label": cond.label, "trials": len(rows)}
        for name in ("success", "wrong", "time_s", "collisions", *DRAWER_COLUMNS):
            values = pd.to_numeric(rows[name], errors="coerce").astype(float)
            summary[name] = float(values.mean()) if values.notna().any() else None
        crash = (rows["outcome"] == "crash").astype(float)
        summary["crash"] = float(crash.mean()) if len(rows) else None
        out.append(summary)
    return out


def notes(plan: StudyPlan, settings: PowerSettings) -> list[str]:
    """What the numbers do not cover (stored with every result)."""
    largest = settings.participants[-1]
    share = largest / settings.pool_size
    return [
        f"Datasets draw participants without replacement from one simulated pool of "
        f"{settings.pool_size}; at n = {largest} each dataset holds {share:.0%} of the pool, so "
        "datasets overlap and the Monte-Carlo error understates the uncertainty (raise --pool).",
        "Condition order does not change a simulated outcome (the simulation has no learning "
        "or fatigue model); the order scheme only sets the round and trial_index columns.",
        "Every simulated participant has the pilot's human model: participants differ only by "
        "their episodes, which makes the per-participant tests (Friedman, signed-rank) "
        "optimistic.",
        "The power is that of the pilot's behaviour: it is as good as the pilot's fit to people.",
        "Questionnaire measures are not simulated (see left_out).",
        "Simulated trials never abort, so re-runs of aborted trials are not simulated.",
    ]


def power(
    plan: StudyPlan,
    pilot: PilotConfig,
    settings: PowerSettings,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    batch_size: int | None = None,
    on_stage: Callable[[str, int], None] | None = None,
    progress: Callable[[], None] | None = None,
) -> tuple[dict[str, Any], pd.DataFrame]:
    """Simulate the pool, estimate the power; the result (plain values) and the pool's table.

    ``on_stage(name, total)`` is called before each stage ("pool": simulation jobs,
    "datasets": analysed datasets); ``progress()`` after each step of it.
    """
    sim_pilot = simulated_pilot(pilot, plan)
    stage = on_stage or (lambda name, total: None)
    n_jobs = len(plan.conditions) * math.ceil(settings.pool_size / POOL_CHUNK)
    stage("pool", n_jobs)
    t0 = time.perf_counter()
    table, seeds, failures = simulate_pool(
        plan,
        sim_pilot,
        settings,
        workers=workers,
        ray_address=ray_address,
        batch_size=batch_size,
        progress=progress,
    )
    pool_s = time.perf_counter() - t0
    rows: list[dict[str, Any]] = []
    left_out: list[dict[str, str]] = []
    t1 = time.perf_counter()
    if not failures:
        stage("datasets", settings.sims * len(settings.participants))
        config = AnalysisConfig(
            alpha=settings.alpha,
            test=settings.test,  # type: ignore[arg-type]
            condition_order=tuple(c.label for c in plan.conditions),
        )
        rows = power_from_pool(
            table, settings.participants, settings.sims, settings.seed, config, progress
        )
        left_out = left_out_measures(plan, table)
    cfg = plan.config
    result = {
        "command": "power",
        "task": plan.task,
        "study": {"source": plan.source, "study_id": plan.study_id, "name": cfg.name},
        "conditions": [
            {
                "label": c.label,
                "copilot": c.config.copilot,
                "gamma": c.config.gamma,
                "rho": c.config.rho,
                "beta": c.config.beta,
                "seeding": c.config.seeding,
                "copilot_config": c.copilot,
                "checkpoint": None
                if c.checkpoint is None
                else {"path": c.checkpoint, "sha256": file_sha256(c.checkpoint)},
            }
            for c in plan.conditions
        ],
        "trials_per_condition": cfg.trials_per_condition,
        "order_scheme": cfg.order_scheme,
        "goals": list(cfg.goals or ()),
        "corruption": asdict(sim_pilot.corruption),
        "pilot": pilot.kind,
        "pilot_config": sim_pilot.as_dict(),
        "participants": list(settings.participants),
        "sims": settings.sims,
        "pool": settings.pool_size,
        "alpha": settings.alpha,
        "test": settings.test,
        "test_description": PAIR_TEST_DESCRIPTIONS[settings.test]
        + "; Holm over the pairs of a measure",
        "seed": settings.seed,
        "common_seeds": settings.common_seeds,
        "seeds": {
            "order_seed": "participant j: SeedSequence([seed, 0x0DE5, j]).generate_state(1)[0] "
            "(study.order.plan_sequence with participant_index j)",
            "episode_seeds": "participant j, job seed s of its condition and chunk of "
            f"{POOL_CHUNK}: study.evaluation.episode_seeds(s, j % {POOL_CHUNK}, "
            "trials_per_condition); the pool table's seed column",
            "job_seeds": seeds,
            "draws": {
                str(n): {"seed_sequence": draw_entropy(settings.seed, n)}
                for n in settings.participants
            },
        },
        "study_config": cfg.snapshot(),
        "pool_summary": _pool_summary(plan, table) if not failures else [],
        "left_out": left_out,
        "notes": notes(plan, settings),
        "power": rows,
        "failures": failures,
        "seconds": {"pool": pool_s, "analysis": time.perf_counter() - t1},
        "code_version": code_version(),
        "library_versions": library_versions(),
    }
    return result, table


# ------------------------------------------------------------------------------ outputs
def _measure_order(result: dict[str, Any]) -> list[str]:
    return list(dict.fromkeys(r["measure"] for r in result["power"]))


def to_markdown(result: dict[str, Any]) -> str:
    """Per measure, a table of power ± Monte-Carlo error by participant count."""
    counts = result["participants"]
    lines = [
        f"## Power: {result['task']}, {result['pilot']} pilot, α = {result['alpha']:g}, "
        f"{result['sims']} datasets per count from a pool of {result['pool']}",
        "",
        f"Pairwise: {result['test_description']}.",
        "",
    ]
    for measure in _measure_order(result):
        rows = [r for r in result["power"] if r["measure"] == measure]
        lines += [f"### {MEASURES[measure].label}", ""]
        lines += ["| Comparison | " + " | ".join(f"n = {n}" for n in counts) + " |"]
        lines += ["|---|" + "---|" * len(counts)]
        for name in dict.fromkeys(r["comparison"] for r in rows):
            cells = []
            for n in counts:
                row = next(
                    (r for r in rows if r["comparison"] == name and r["participants"] == n), None
                )
                cells.append("–" if row is None else f"{row['power']:.2f} ± {row['mc_se']:.2f}")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    if result["left_out"]:
        lines.append("Left out:")
        lines += [f"- {m['label']}: {m['why']}" for m in result["left_out"]]
        lines.append("")
    lines += [f"- {note}" for note in result["notes"]]
    for f in result["failures"]:
        lines.append(f"- FAILED {f['params']}: {f['error']}")
    return "\n".join(lines) + "\n"


def power_csv(result: dict[str, Any]) -> str:
    """One row per participant count, measure and comparison."""
    return csv_text(result["power"], POWER_COLUMNS)


def power_figure(result: dict[str, Any]) -> Figure:
    """Power against participants: one panel per measure, one line per comparison with its
    Monte-Carlo error as error bars (a pair's colour is the same in every panel and for both of
    its tests: rank-sum solid, signed-rank dashed; the omnibus tests black), 0.8 dotted, and one
    legend for all panels below them."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    measures = _measure_order(result) or ["success"]
    pairs = list(dict.fromkeys((r["a"], r["b"]) for r in result["power"] if r["a"] != "*"))
    cmap = "tab10" if len(pairs) <= 10 else "tab20"

    def colour(a: str, b: str) -> Any:
        if a == "*":
            return "black"
        from matplotlib import colormaps

        return colormaps[cmap](pairs.index((a, b)) % (10 if cmap == "tab10" else 20))

    cols = min(3, len(measures))
    rows_n = math.ceil(len(measures) / cols)
    legend_rows = math.ceil((len(pairs) + 1) / 2)
    height = 3.4 * rows_n + 0.5 + 0.22 * legend_rows
    fig = Figure(figsize=(5.2 * cols, height), layout="constrained")
    axes = fig.subplots(rows_n, cols, squeeze=False).ravel()
    for ax, measure in zip(axes, measures, strict=False):
        rows = [r for r in result["power"] if r["measure"] == measure]
        for name in dict.fromkeys(r["comparison"] for r in rows):
            mine = sorted(
                (r for r in rows if r["comparison"] == name), key=lambda r: r["participants"]
            )
            ax.errorbar(
                [r["participants"] for r in mine],
                [r["power"] for r in mine],
                yerr=[r["mc_se"] for r in mine],
                marker="o",
                markersize=3,
                capsize=2,
                linestyle="--" if mine[0]["level"] == "participants" else "-",
                color=colour(mine[0]["a"], mine[0]["b"]),
            )
        ax.axhline(0.8, color="grey", linewidth=0.8, linestyle=":")
        ax.set_ylim(-0.03, 1.03)
        ax.set_xticks(result["participants"])
        ax.set_xlabel("participants")
        ax.set_ylabel(f"P(p < {result['alpha']:g})")
        ax.set_title(MEASURES[measure].label, fontsize=10)
    for ax in axes[len(measures) :]:
        ax.set_visible(False)
    handles = [Line2D([], [], color="black", label="Kruskal-Wallis (solid), Friedman (dashed)")]
    handles += [Line2D([], [], color=colour(a, b), label=f"{a} vs {b}") for a, b in pairs]
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=7, frameon=False)
    fig.suptitle(
        f"{result['task']}: simulated power ({result['pilot']} pilot, {result['sims']} datasets "
        f"per count, pool {result['pool']}); pairs: rank-sum solid, signed-rank dashed, Holm",
        fontsize=10,
    )
    return fig


def write_outputs(result: dict[str, Any], pool: pd.DataFrame, out_dir: str | Path) -> list[Path]:
    """``power.csv``, ``power.json``, ``power.md``, ``power.png`` and ``power_pool.csv`` (the
    pool's long table, which ``disco analyze --csv`` reads) in ``out_dir``."""
    from study.export import write_table
    from study.simeval.plots import save_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    texts = {
        "power.csv": power_csv(result),
        "power.json": json.dumps(result, indent=2, ensure_ascii=False, default=_plain) + "\n",
        "power.md": to_markdown(result),
    }
    paths = []
    for name, text in texts.items():
        path = out / name
        path.write_text(text, encoding="utf-8")
        paths.append(path)
    paths.append(write_table(pool, out / "power_pool.csv", "csv"))
    paths.append(save_figure(power_figure(result), out / "power.png"))
    return paths


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
