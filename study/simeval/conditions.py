"""Conditions and how one is run: N episodes stepped together, one copilot call per frame.

A condition is a label plus a :class:`~policies.copilots.CopilotConfig`. :func:`run_condition`
runs ``repeats`` × ``episodes`` episodes of it with :func:`study.evaluation.run_episodes`.
Episode ``(r, i)`` gets the seed ``episode_seeds(seed, r, episodes)[i]`` and the goal
``balanced_goals(task, episodes, offset=r)[i]`` (as ``disco evaluate``), and the copilot draws
its diffusion noise from a generator of its own seeded from that episode seed
(``BatchCopilot.reset(obs, seeds=...)``). So an episode's outcome does not depend on how many
episodes step beside it: all repeats of a condition can share one batch (``batch_size``),
which is what makes a 500-episode condition cheap.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policies.checkpoint import default_checkpoint_path, load_checkpoint, policy_kind_for
from policies.copilots import BatchCopilot, CopilotConfig
from policies.diffusion.modeling import DiffusionPolicy
from sim.tasks import TASK_NAMES, balanced_goals, task_spec
from sim.vector import EpisodeRecord
from study.evaluation import ConditionResult, episode_seeds, run_episodes
from study.pilots import PILOT_KINDS, PilotConfig, PilotConfigError, as_pilot
from study.simeval.errors import SimEvalError


def task_measures(task: str) -> tuple[str, ...]:
    """The per-repeat measures reported for ``task`` (keys of ``ConditionResult.rates()``;
    :attr:`sim.tasks.TaskSpec.measures`)."""
    return task_spec(task).measures


def check_task(task: str) -> str:
    """The task's canonical name, or :class:`SimEvalError` listing the tasks."""
    if task not in TASK_NAMES:
        raise SimEvalError(f"unknown task {task!r}; expected one of {list(TASK_NAMES)}")
    return task_spec(task).name


def check_pilot(pilot: PilotConfig | str, task: str = "intersection") -> PilotConfig:
    """The pilot ``pilot`` names (a kind) or is, for ``task``; else :class:`SimEvalError`."""
    if isinstance(pilot, str) and pilot not in PILOT_KINDS:
        raise SimEvalError(f"unknown pilot {pilot!r}; expected one of {list(PILOT_KINDS)}")
    try:
        return as_pilot(pilot, task)
    except PilotConfigError as exc:
        raise SimEvalError(str(exc)) from None


def check_counts(episodes: int, repeats: int) -> None:
    """Episodes and repeats must be positive integers."""
    for name, v in (("episodes", episodes), ("repeats", repeats)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise SimEvalError(f"{name} must be an integer >= 1, got {v!r}")


def check_ratio(name: str, value: float) -> float:
    """A ratio in [0, 1] (γ, ρ, β), else :class:`SimEvalError` naming it."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SimEvalError(f"{name} must be a number in [0, 1], got {value!r}")
    if not (0.0 <= float(value) <= 1.0):  # also rejects NaN
        raise SimEvalError(f"{name} must be in [0, 1], got {value!r}")
    return float(value)


@dataclass(frozen=True)
class Condition:
    """One evaluated condition: a display label and the copilot's settings."""

    label: str
    copilot: CopilotConfig

    @property
    def kind(self) -> str:
        return self.copilot.kind

    def params(self) -> dict[str, Any]:
        """``copilot, gamma, rho, beta, seeding``; None where the copilot has no such setting."""
        c = self.copilot
        return {
            "copilot": c.kind,
            "gamma": None if c.kind == "none" else c.gamma,
            "rho": c.rho if c.kind == "disco" else None,
            "beta": None if c.kind == "none" else c.beta,
            "seeding": c.seeding if c.kind == "disco" else None,
        }


def _fmt(x: float) -> str:
    return f"{x:g}" if x != int(x) else f"{x:.1f}"


def state_based_label(config: CopilotConfig) -> str:
    """``State-Based (γ=0.3)``."""
    return f"State-Based (γ={_fmt(config.gamma)})"


def disco_label(config: CopilotConfig, task: str) -> str:
    """``DiSCo (γ=0.3, ρ=0.5)``; β and the seeding are added where the task's compared DiSCo
    conditions differ in them or its preset blends (the arm tasks)."""
    parts = [f"γ={_fmt(config.gamma)}", f"ρ={_fmt(config.rho)}"]
    spec = task_spec(task)
    if spec.disco.beta != 0.0 or len(spec.compared_seedings) > 1 or config.beta != 0.0:
        parts += [f"β={_fmt(config.beta)}", "hybrid" if config.seeding == "hybrid" else "user"]
    return f"DiSCo ({', '.join(parts)})"


def paper_conditions(task: str) -> list[Condition]:
    """The conditions of the paper's comparison for ``task`` (Table 1; the arm tasks' study).

    No Copilot, State-Based at the task's γ and DiSCo at each of the task's compared settings
    (:attr:`sim.tasks.TaskSpec.compare`; one of them is the task's preset). Intersection: (γ, ρ)
    = (0.3, 0), (0.3, 0.5), (1.0, 0.9) with β = 0; arm tasks: γ = 0.3, ρ = 1, β = 0.3 with
    user-centric and with hybrid seeding.
    """
    task = check_task(task)
    sb = CopilotConfig.preset(task, "state-based")
    out = [
        Condition("No Copilot", CopilotConfig.preset(task, "none")),
        Condition(state_based_label(sb), sb),
    ]
    for setting in task_spec(task).compare:
        cfg = CopilotConfig.preset(task, "disco", **setting.as_dict())
        out.append(Condition(disco_label(cfg, task), cfg))
    return out


def resolve_checkpoints(
    task: str,
    conditions: Sequence[Condition],
    checkpoints: dict[str, str | Path | None] | None = None,
) -> dict[str, str]:
    """Checkpoint path per policy kind the conditions need, each loaded once to check it.

    ``checkpoints`` maps ``"diffusion"`` / ``"state-based"`` to a path (None / missing: the
    shipped one, or ``$DISCO_CHECKPOINT_DIR``). A missing or unfit file raises a ``ValueError``
    naming it, before anything runs.
    """
    given = checkpoints or {}
    out: dict[str, str] = {}
    for cond in conditions:
        if cond.kind == "none":
            continue
        kind = policy_kind_for(cond.kind)
        if kind in out:
            continue
        path = Path(given.get(kind) or default_checkpoint_path(task, kind))
        load_checkpoint(path, kind=kind, task=task)
        out[kind] = str(path)
    return out


_POLICY_CACHE: dict[tuple[str, str, float], DiffusionPolicy] = {}


def load_policy(path: str | Path, kind: str, task: str) -> DiffusionPolicy:
    """The policy in ``path`` (cached per process and file version; frozen fast sampler)."""
    p = Path(path)
    key = (str(p.resolve()), kind, p.stat().st_mtime)
    if key not in _POLICY_CACHE:
        _POLICY_CACHE[key] = load_checkpoint(p, kind=kind, task=task).policy(fast=True, threads=1)
    return _POLICY_CACHE[key]


class _PerEpisodeNoise:
    """Passes the batch's episode seeds to the copilot's ``reset`` (per-episode noise)."""

    def __init__(self, copilot: BatchCopilot, seeds: Sequence[int]) -> None:
        self.copilot = copilot
        self.seeds = [int(s) for s in seeds]

    def reset(self, first_obs: np.ndarray, seed: int | None = None) -> None:
        self.copilot.reset(first_obs, seeds=self.seeds)

    def step(
        self, obs: np.ndarray, user: np.ndarray, active: np.ndarray | None = None
    ) -> tuple[np.ndarray, Any]:
        return self.copilot.step(obs, user, active)

    def close(self) -> None:
        self.copilot.close()


@dataclass
class ConditionRun:
    """The episodes of one condition, grouped by repeat, with rates and copilot counters."""

    task: str
    repeats: list[list[EpisodeRecord]]
    seconds: float
    network_calls: int = 0  # denoiser body calls (each for a whole batch)
    network_rows: int = 0  # denoiser body calls × the active rows each planned
    frames: int = 0  # batch frames stepped
    stats: list[dict[str, Any]] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return sum(len(r) for r in self.repeats)

    def per_repeat(self) -> list[dict[str, float | None]]:
        """The task's measures per repeat."""
        keys = task_measures(self.task)
        return [{k: ConditionResult(r).rates()[k] for k in keys} for r in self.repeats]

    def summary(self) -> dict[str, float | None]:
        """The task's measures over all episodes."""
        rates = ConditionResult([e for r in self.repeats for e in r]).rates()
        return {k: rates[k] for k in task_measures(self.task)}


def run_condition(
    task: str,
    pilot: PilotConfig | str,
    copilot: CopilotConfig,
    episodes: int,
    repeats: int,
    seed: int = 0,
    checkpoint: str | Path | None = None,
    *,
    batch_size: int | None = None,
    record_positions: bool = False,
    progress: bool = False,
    goal: str | None = None,
    goal_lists: Sequence[Sequence[str]] | None = None,
) -> ConditionRun:
    """Run ``repeats`` × ``episodes`` episodes of one condition (see the module docstring).

    ``checkpoint``: the policy for ``copilot`` (None: the shipped one). ``batch_size``: episodes
    stepped together (default: the task's ``eval_batch``, :class:`sim.tasks.TaskSpec`);
    outcomes do not depend on it.
    ``goal``: give every episode this goal instead of the balanced cycle. ``goal_lists``: the
    goals of each repeat's episodes (``repeats`` lists of ``episodes`` goals; ``disco power``
    gives each simulated participant the goals the study would assign); not with ``goal``.
    """
    task = check_task(task)
    pilot_cfg = check_pilot(pilot, task)
    check_counts(episodes, repeats)
    limit = batch_size or task_spec(task).eval_batch
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise SimEvalError(f"batch size must be an integer >= 1, got {batch_size!r}")
    spec = task_spec(task)
    if goal is not None:
        spec.check_goal(goal)
    if goal_lists is not None:
        if goal is not None:
            raise SimEvalError("give goal or goal_lists, not both")
        if len(goal_lists) != repeats or any(len(g) != episodes for g in goal_lists):
            raise SimEvalError(f"goal_lists must hold {repeats} lists of {episodes} goals")
        for g in (g for gs in goal_lists for g in gs):
            spec.check_goal(g)
    policy = None
    if copilot.kind != "none":
        kind = policy_kind_for(copilot.kind)
        policy = load_policy(checkpoint or default_checkpoint_path(task, kind), kind, task)
    engine = BatchCopilot(copilot, policy)
    jobs: list[tuple[int, int, str]] = []  # (repeat, seed, goal)
    for r in range(repeats):
        if goal_lists is not None:
            goals = list(goal_lists[r])
        else:
            goals = [goal] * episodes if goal else balanced_goals(task, episodes, offset=r)
        jobs += [(r, s, g) for s, g in zip(episode_seeds(seed, r, episodes), goals, strict=True)]
    grouped: list[list[EpisodeRecord]] = [[] for _ in range(repeats)]
    run = ConditionRun(task, grouped, 0.0)
    t0 = time.perf_counter()
    try:
        for start in range(0, len(jobs), limit):
            chunk = jobs[start : start + limit]
            seeds = [s for _, s, _ in chunk]
            records, stats = run_episodes(
                task,
                pilot_cfg,
                _PerEpisodeNoise(engine, seeds),
                [g for _, _, g in chunk],
                seeds,
                record_positions=record_positions,
                progress=progress,
            )
            for (r, _, _), rec in zip(chunk, records, strict=True):
                grouped[r].append(rec)
            counters = stats.get("counters", {})
            frames = int(counters.get("frames", 0))
            calls = engine.k_sw * int(counters.get("plans_requested", 0))
            run.frames += frames
            run.network_calls += calls
            run.network_rows += engine.k_sw * int(counters.get("plan_rows", 0))
            run.stats.append(stats)
    finally:
        engine.close()
    run.seconds = time.perf_counter() - t0
    return run
