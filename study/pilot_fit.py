"""Fitting the surrogate pilot's human model to people: the paper's No Copilot rows, or a study.

What is fitted: some parameters of :class:`study.pilots.HumanModel` (the task's :class:`FitPlan`
names which, with their bounds; the others keep fixed values), so that simulated No Copilot
episodes — the pilot's corrupted input executed as it is, as in a study's No Copilot condition —
show the targets' measures.

The objective: the sum over the targets' measures of ``((simulated − target) / scale)²``, where
``scale`` is :data:`RATE_SCALE` for a rate and :data:`RELATIVE_SCALE` of the target (at least
:data:`MIN_SCALE`) for a time, a count or an input statistic. Every evaluation runs the same
episode seeds (common random numbers), so two parameter sets are compared on the same episodes.

Ties: the paper's rows have four or five numbers and many parameter sets can match them (any
pilot bad enough matches the car's 0.998 crash rate), so the objective adds a small prior,
:data:`PRIOR_WEIGHT` times the squared distance from the task's default human model in units of
each parameter's range: of the models that fit, the one that departs least from the default.

The optimiser: a Latin-hypercube design over the bounds (``scipy.stats.qmc``, seeded) plus the
plan's start point, then Nelder–Mead (``scipy.optimize.minimize``, bounded) from the best of them.
Each simulated measure and its residual are returned, so how close the fit came is on record.

Input statistics (a study's recorded trajectories; the paper has none): ``input_mean_abs`` — the
mean absolute raw input over the motion axes and the frames of a trial; ``input_rest_fraction`` —
the share of frames whose motion axes are all under :data:`REST_LEVEL` (hands at rest).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sim.tasks import balanced_goals, task_spec
from study.corruption import CorruptionConfig
from study.evaluation import ConditionResult, episode_seeds, run_episodes
from study.pilots import HumanModel, PilotConfig, inert_parameters

#: Residual scale of a rate (a binomial standard error at about 100 trials).
RATE_SCALE = 0.05
#: Residual scale of a time, a count or an input statistic, relative to its target.
RELATIVE_SCALE = 0.1
MIN_SCALE = 0.02
#: Weight of the prior (squared distance from the default model, in units of each range): moving
#: one parameter across its whole range costs as much as a rate missed by 0.016.
PRIOR_WEIGHT = 0.1
#: A motion axis under this (fraction of full scale) counts as at rest.
REST_LEVEL = 0.02

INPUT_STATISTICS = ("input_mean_abs", "input_rest_fraction")
RATES = (
    "success_rate",
    "wrong_rate",
    "any_goal_rate",
    "crash_rate",
    "timeout_rate",
    "correct_drawer_rate",
    "correct_object_rate",
)
#: Every measure a target may name.
MEASURES = (*RATES, "mean_time_s", "mean_collisions", *INPUT_STATISTICS)

#: The paper's No Copilot rows (Tables 1–3): the participants' (arm tasks) and the paper's
#: corrupted surrogate's (intersection) measures.
PAPER_NO_COPILOT: dict[str, dict[str, float]] = {
    "intersection": {"success_rate": 0.002, "crash_rate": 0.998},
    "block-choice": {
        "success_rate": 0.45,
        "wrong_rate": 0.00,
        "mean_time_s": 17.82,
        "mean_collisions": 4.24,
    },
    "drawers": {
        "success_rate": 0.28,
        "correct_drawer_rate": 0.89,
        "correct_object_rate": 0.67,
        "mean_time_s": 93.03,
        "mean_collisions": 9.11,
    },
}


class PilotFitError(ValueError):
    """A fit that cannot run: no targets, unknown measures or parameters, bad counts."""


#: The range a fit searches for each parameter it may vary.
PARAMETER_BOUNDS: dict[str, tuple[float, float]] = {
    "lag_frames": (0.0, 8.0),  # rounded to whole frames
    "gain": (0.1, 1.0),
    "overshoot": (0.0, 1.5),
    "noise_std": (0.0, 0.6),
    "noise_corr": (0.0, 0.95),
    "deadband": (0.0, 0.3),
    "pause_rate": (0.0, 1.0),
    "pause_s": (0.2, 5.0),
    "depth_error": (0.0, 0.08),
    "depth_error_s": (0.3, 5.0),
    "wrong_object_rate": (0.0, 0.7),
    "wrong_place_rate": (0.0, 0.7),
    "notice_s": (1.0, 60.0),
}


@dataclass(frozen=True)
class FitPlan:
    """What a fit varies: ``free`` (within :data:`PARAMETER_BOUNDS`, or the plan's own
    ``limits``) from ``start``; every other parameter is the task's default human model with
    ``fixed`` applied."""

    free: tuple[str, ...]
    start: dict[str, float] = field(default_factory=dict)
    fixed: dict[str, float] = field(default_factory=dict)
    limits: dict[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = [n for n in self.free if n not in PARAMETER_BOUNDS]
        if unknown:
            raise PilotFitError(
                f"cannot fit {unknown}; a fit varies some of {sorted(PARAMETER_BOUNDS)}"
            )
        if not self.free:
            raise PilotFitError("the fit varies no parameter")
        if len(set(self.free)) != len(self.free):
            raise PilotFitError(f"the fit names a parameter twice: {list(self.free)}")

    def base(self, task: str) -> HumanModel:
        return HumanModel.for_task(task).with_overrides({**self.fixed, **self.start})

    def bounds(self) -> list[tuple[float, float]]:
        return [self.limits.get(n, PARAMETER_BOUNDS[n]) for n in self.free]


#: The parameters each task's fit to the paper varies, and from where.
#:
#: - The car: its reaction lag and overshoot (slow corrections, over-steering). The paper's row
#:   (success and crash only) is also matched by noise large enough to leave the road on the
#:   straight within seconds: a pilot that carries no goal for a copilot to follow.
#: - Block Choice: speed, rests, the misjudged depth of the gripper and how fast that
#:   misjudgement changes, which sets how often a descent bumps the table or the block.
#: - Drawers: the gain within 0.3–0.7 (under the paper's corruption the pilot succeeds only in a
#:   narrow band of speeds: slower runs out of time, faster knocks things over), the overshoot,
#:   and first heading for the wrong drawer or object, noticed after 30 s on average (a person
#:   who misread the prompt finds out when the wrong drawer is open or the wrong object is in
#:   hand). Rests and a depth error only cost it success, which it already lacks.
FIT_PLANS: dict[str, FitPlan] = {
    "intersection": FitPlan(free=("lag_frames", "overshoot"), start={"lag_frames": 2}),
    "block-choice": FitPlan(
        free=("gain", "pause_rate", "depth_error", "depth_error_s"),
        start={"gain": 0.4, "pause_rate": 0.1, "depth_error": 0.03, "depth_error_s": 2.0},
    ),
    "drawers": FitPlan(
        free=("gain", "overshoot", "wrong_place_rate", "wrong_object_rate"),
        start={"gain": 0.5, "wrong_place_rate": 0.1, "wrong_object_rate": 0.3},
        fixed={"notice_s": 30.0},
        limits={"gain": (0.3, 0.7)},
    ),
}


def fit_plan(task: str, free: Sequence[str] | None = None) -> FitPlan:
    """The task's plan, or one varying ``free`` instead (starting from the plan's start where it
    has one, else from the task's default human model)."""
    plan = FIT_PLANS[task_spec(task).name]
    if free is None:
        return plan
    inert = sorted(set(free) & inert_parameters(task))
    if inert:
        raise PilotFitError(f"cannot fit {inert} on {task}: they change nothing there")
    return FitPlan(
        free=tuple(free),
        start={k: v for k, v in plan.start.items() if k in free},
        fixed={k: v for k, v in plan.fixed.items() if k not in free},
        limits={k: v for k, v in plan.limits.items() if k in free},
    )


def residual_scale(measure: str, target: float) -> float:
    if measure in RATES:
        return RATE_SCALE
    return max(abs(target) * RELATIVE_SCALE, MIN_SCALE)


def input_statistics(raw_blocks: Sequence[np.ndarray], task: str) -> dict[str, float | None]:
    """``input_mean_abs`` and ``input_rest_fraction`` of raw input frames (blocks of
    ``(frames, action_dim)``: a trial's, or a batch's active rows of one frame)."""
    motion = task_spec(task).motion_mask
    abs_sum = rest = frames = 0.0
    for raw in raw_blocks:
        m = np.abs(np.asarray(raw, dtype=np.float64)[:, motion])
        if not m.size:
            continue
        abs_sum += float(m.mean(axis=1).sum())
        rest += float((m.max(axis=1) < REST_LEVEL).sum())
        frames += m.shape[0]
    if not frames:
        return {"input_mean_abs": None, "input_rest_fraction": None}
    return {"input_mean_abs": abs_sum / frames, "input_rest_fraction": rest / frames}


def simulate_no_copilot(
    task: str,
    pilot: PilotConfig,
    episodes: int,
    seed: int = 0,
    goals: Sequence[str] | None = None,
) -> dict[str, float | None]:
    """``episodes`` No Copilot episodes (the corrupted input executed; the episodes of ``disco
    evaluate TASK`` with this pilot and seed): the evaluation's rates plus the input statistics
    of the raw input."""
    from policies.copilots import CopilotConfig, make_batch_copilot

    spec = task_spec(task)
    seeds = episode_seeds(seed, 0, episodes)
    goal_list = list(goals) if goals is not None else balanced_goals(task, episodes)
    copilot = make_batch_copilot(CopilotConfig.preset(spec.name, "none"), None, task=spec.name)
    records = []
    raw_blocks: list[np.ndarray] = []
    try:
        for start in range(0, episodes, spec.eval_batch):
            chunk = slice(start, start + spec.eval_batch)
            done, _ = run_episodes(
                spec.name,
                pilot,
                copilot,
                goal_list[chunk],
                seeds[chunk],
                copilot_seed=seeds[chunk][0],
                on_input=raw_blocks.append,
            )
            records += done
    finally:
        copilot.close()
    out: dict[str, float | None] = dict(ConditionResult(records).rates())
    out.update(input_statistics(raw_blocks, task))
    return out


@dataclass
class FitResult:
    """A fitted human model with how well it reproduces each target."""

    task: str
    human: dict[str, Any]
    free: list[str]
    targets: dict[str, float]
    simulated: dict[str, float | None]
    residuals: dict[str, float | None]
    objective: float  # misfit + prior
    misfit: float  # the sum of the squared scaled residuals alone
    evaluations: int
    episodes: int
    seed: int
    corruption: dict[str, Any]
    seconds: float
    optimiser: str
    history: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def objective_value(simulated: dict[str, float | None], targets: dict[str, float]) -> float:
    total = 0.0
    for measure, target in targets.items():
        value = simulated.get(measure)
        if value is None:
            return math.inf
        total += ((value - target) / residual_scale(measure, target)) ** 2
    return total


def fit_human_model(
    task: str,
    targets: dict[str, float],
    *,
    corruption: CorruptionConfig | None = None,
    plan: FitPlan | None = None,
    episodes: int = 40,
    seed: int = 0,
    design_points: int = 12,
    max_evaluations: int = 60,
    goals: Sequence[str] | None = None,
    on_evaluation: Callable[[int, float], None] | None = None,
) -> FitResult:
    """Fit the human model of ``task`` to ``targets`` (measure → value); see the module
    docstring. ``corruption``: the input corruption of the data (default: the paper's)."""
    from scipy.optimize import minimize
    from scipy.stats import qmc

    spec = task_spec(task)
    plan = plan or FIT_PLANS[spec.name]
    if not targets:
        raise PilotFitError("no targets to fit")
    unknown = set(targets) - set(MEASURES)
    if unknown:
        raise PilotFitError(f"unknown target measure(s) {sorted(unknown)}")
    if episodes < 1 or max_evaluations < 1 or design_points < 0:
        raise PilotFitError(
            f"a fit needs episodes >= 1 (got {episodes}), evaluations >= 1 (got "
            f"{max_evaluations}) and design points >= 0 (got {design_points})"
        )
    corruption = corruption or CorruptionConfig.preset("paper")
    names = list(plan.free)
    low = np.array([lo for lo, _ in plan.bounds()], dtype=np.float64)
    high = np.array([hi for _, hi in plan.bounds()], dtype=np.float64)
    base = plan.base(spec.name)
    default = HumanModel.for_task(spec.name).with_overrides(plan.fixed)
    default_unit = np.clip(
        (np.array([getattr(default, n) for n in names], dtype=np.float64) - low) / (high - low),
        0.0,
        1.0,
    )
    cache: dict[tuple[float, ...], tuple[float, dict[str, float | None], HumanModel]] = {}
    history: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def human_at(unit: np.ndarray) -> HumanModel:
        values = low + np.clip(unit, 0.0, 1.0) * (high - low)
        chosen = {n: float(v) for n, v in zip(names, values, strict=True)}
        if "lag_frames" in chosen:
            chosen["lag_frames"] = round(chosen["lag_frames"])
        return base.with_overrides(chosen)

    def evaluate(unit: np.ndarray) -> float:
        human = human_at(np.round(np.clip(unit, 0.0, 1.0), 6))
        key = tuple(float(getattr(human, n)) for n in names)  # one evaluation per model
        if key in cache:
            return cache[key][0]
        if len(cache) >= max_evaluations:
            return math.inf  # the budget is spent: Nelder–Mead stops on maxfev as well
        pilot = PilotConfig("fit", human, corruption)
        sim = simulate_no_copilot(spec.name, pilot, episodes, seed, goals)
        at = (np.array(key) - low) / (high - low)
        prior = PRIOR_WEIGHT * float(np.sum((at - default_unit) ** 2))
        value = objective_value(sim, targets) + prior
        cache[key] = (value, sim, human)
        history.append({**{n: getattr(human, n) for n in names}, "objective": value})
        if on_evaluation is not None:
            on_evaluation(len(cache), value)
        return value

    start = (np.array([getattr(base, n) for n in names], dtype=np.float64) - low) / (high - low)
    points = [np.clip(start, 0.0, 1.0)]
    if design_points:
        sampler = qmc.LatinHypercube(d=len(names), seed=seed)
        points += list(sampler.random(design_points))
    scores = [evaluate(p) for p in points]
    best = points[int(np.argmin(scores))]
    remaining = max_evaluations - len(cache)
    if remaining > 0:
        step = 0.15
        simplex = [best] + [
            np.clip(best + step * (1 if best[i] < 0.5 else -1) * np.eye(len(names))[i], 0, 1)
            for i in range(len(names))
        ]
        minimize(
            evaluate,
            best,
            method="Nelder-Mead",
            bounds=[(0.0, 1.0)] * len(names),
            options={
                "initial_simplex": np.array(simplex),
                "maxfev": remaining,
                "xatol": 1e-3,
                "fatol": 1e-3,
            },
        )
    key = min(cache, key=lambda k: cache[k][0])
    value, sim, human = cache[key]
    residuals = {
        m: (None if sim.get(m) is None else float(sim[m]) - t)  # type: ignore[arg-type]
        for m, t in targets.items()
    }
    return FitResult(
        task=spec.name,
        human=asdict(human),
        free=names,
        targets=dict(targets),
        simulated={k: v for k, v in sim.items() if v is not None},
        residuals=residuals,
        objective=float(value),
        misfit=float(objective_value(sim, targets)),
        evaluations=len(cache),
        episodes=episodes,
        seed=seed,
        corruption=corruption.as_dict(),
        seconds=time.perf_counter() - t0,
        optimiser=(
            f"Latin hypercube ({design_points} points + start, scipy.stats.qmc, seed {seed}), "
            f"then Nelder-Mead (scipy.optimize.minimize, bounded, initial step 0.15 of each "
            f"range); budget {max_evaluations} evaluations of {episodes} episodes"
        ),
        history=history,
    )
