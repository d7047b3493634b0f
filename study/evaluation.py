"""Headless evaluation: surrogate pilots drive N episodes of a task through a copilot.

Seeds: the episode seeds of repeat ``r`` are derived from ``(seed, r, i)`` with numpy's
SeedSequence, so any (repeat, episode) can be re-run alone and gives the same result. Goals cycle
through the task's goals so each repeat is balanced. The result dict records every setting
(task, pilot with its human model and corruption, copilot, seed), so it can be reproduced.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from policies.checkpoint import default_checkpoint_path, policy_kind_for
from policies.copilots import CopilotConfig, make_batch_copilot
from sim.tasks import balanced_goals, task_spec
from sim.vector import EpisodeRecord, make_batch
from study.pilots import PilotConfig, SurrogatePilots, as_pilot


class EvaluationError(ValueError):
    """A bad evaluation request (non-positive counts)."""


class BatchCopilot(Protocol):
    """The shape of ``policies.copilots.BatchCopilot``: plans for N episodes at once."""

    def reset(self, first_obs: np.ndarray, seed: int | None = None) -> None: ...

    def step(
        self, obs: np.ndarray, user: np.ndarray, active: np.ndarray | None = None
    ) -> tuple[np.ndarray, Any]: ...

    def close(self) -> None: ...


def episode_seeds(seed: int, repeat: int, episodes: int) -> list[int]:
    """Deterministic per-episode seeds for one repeat."""
    return [
        int(np.random.SeedSequence([seed, repeat, i]).generate_state(1)[0]) for i in range(episodes)
    ]


@dataclass
class ConditionResult:
    """All episodes of one repeat."""

    records: list[EpisodeRecord]

    def rates(self) -> dict[str, float | None]:
        """Outcome rates and mean metrics of these episodes."""
        n = len(self.records)
        outcomes = [r.outcome for r in self.records]

        def rate(label: str) -> float:
            return sum(o == label for o in outcomes) / n

        def mean(key: str) -> float | None:
            vals = [r.metrics.get(key) for r in self.records]
            vals = [float(v) for v in vals if v is not None]
            return float(np.mean(vals)) if vals else None

        return {
            "success_rate": rate("success"),
            "wrong_rate": rate("wrong"),
            "any_goal_rate": rate("success") + rate("wrong"),
            "crash_rate": rate("crash"),
            "timeout_rate": rate("timeout"),
            "mean_time_s": mean("time_s"),
            "mean_collisions": mean("collisions"),
            "correct_drawer_rate": mean("correct_drawer"),
            "correct_object_rate": mean("correct_object"),
        }


def run_episodes(
    task: str,
    pilot: PilotConfig,
    copilot: BatchCopilot,
    goals: list[str],
    seeds: list[int],
    copilot_seed: int = 0,
    record_positions: bool = False,
    progress: bool = False,
    on_frame: Callable[[], None] | None = None,
    on_input: Callable[[np.ndarray], None] | None = None,
) -> tuple[list[EpisodeRecord], dict[str, Any]]:
    """Run one batch of episodes to the end; one copilot call per frame for the whole batch.

    Returns the episode records and the copilot's counters / latencies for the batch.
    ``on_frame()`` is called before each frame (a background evaluation may wait there: the
    copilots' virtual clock counts frames, not seconds, so waiting changes nothing);
    ``on_input(raw)`` gets each frame's raw pilot input of the episodes still running.
    """
    batch = make_batch(task, len(seeds), record_positions=record_positions)
    obs = batch.reset(goals, seeds)
    pilots = SurrogatePilots(task, pilot, seeds)
    pilots.reset(goals, obs)
    copilot.reset(obs, seed=copilot_seed)
    max_frames = task_spec(task).max_frames + 1
    latencies: list[float] = []
    counters: dict[str, int] = {}
    last_plan: int | None = None
    bar = tqdm(total=max_frames, desc=task, leave=False, disable=not progress)
    for _ in range(max_frames):
        if batch.done.all():
            break
        if on_frame is not None:
            on_frame()
        raw, user = pilots.act(obs)
        if on_input is not None:
            on_input(raw[~batch.done])
        action, info = copilot.step(obs, user, active=~batch.done)
        obs = batch.step(action)
        if info is not None:
            if info.latency_ms is not None and info.plan_frame != last_plan:
                latencies.append(float(info.latency_ms))
                last_plan = info.plan_frame
            counters = dict(info.counters)
        bar.update(1)
    bar.close()
    stats: dict[str, Any] = {"counters": counters}
    if latencies:
        stats["plan_latency_ms_p50"] = float(np.percentile(latencies, 50))
        stats["plan_latency_ms_p99"] = float(np.percentile(latencies, 99))
        stats["plan_latency_ms_sum"] = float(np.sum(latencies))
    return batch.records, stats


def copilot_config(task: str, copilot: str = "none", **params: Any) -> CopilotConfig:
    """The paper's preset of ``copilot`` for ``task`` with ``params`` (None = preset) applied."""
    overrides = {k: v for k, v in params.items() if v is not None}
    return CopilotConfig.preset(task, copilot, **overrides)


def evaluate(
    task: str,
    pilot: PilotConfig | str = "corrupted",
    episodes: int = 50,
    repeats: int = 1,
    seed: int = 0,
    copilot: CopilotConfig | None = None,
    checkpoint: str | Path | None = None,
    progress: bool = False,
    before_repeat: Callable[[int], None] | None = None,
    between_frames: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Evaluate one condition: ``repeats`` × ``episodes`` episodes; returns the summary dict.

    ``copilot`` defaults to No Copilot; ``checkpoint`` defaults to the shipped one for the task.
    ``before_repeat(r)`` is called before repeat ``r`` runs and ``between_frames()`` before each
    of its frames (a background evaluation waits there while live trials need the CPU); each
    repeat's episodes are seeded on their own and the copilot's clock counts frames, so a wait
    does not change any result.
    """
    spec = task_spec(task)
    if episodes < 1 or repeats < 1:
        raise EvaluationError(f"episodes and repeats must be >= 1, got {episodes} and {repeats}")
    pilot_cfg = as_pilot(pilot, spec.name)
    config = copilot or CopilotConfig.preset(spec.name, "none")
    engine = make_batch_copilot(config, checkpoint, task=spec.name)
    per_repeat: list[dict[str, Any]] = []
    all_records: list[EpisodeRecord] = []
    copilot_stats: list[dict[str, Any]] = []
    try:
        for r in tqdm(range(repeats), desc="repeats", disable=not progress or repeats == 1):
            if before_repeat is not None:
                before_repeat(r)
            seeds = episode_seeds(seed, r, episodes)
            goals = balanced_goals(task, episodes, offset=r)
            records, stats = run_episodes(
                task,
                pilot_cfg,
                engine,
                goals,
                seeds,
                copilot_seed=seeds[0],
                progress=progress,
                on_frame=between_frames,
            )
            all_records.extend(records)
            copilot_stats.append(stats)
            per_repeat.append({"repeat": r, **ConditionResult(records).rates()})
    finally:
        engine.close()
    summary = ConditionResult(all_records).rates()
    reached = [r.metrics.get("reached_goal") for r in all_records]
    summary["goal_mix"] = {g: reached.count(g) for g in spec.goals}
    if task != "intersection":
        summary.pop("crash_rate")
    if task != "drawers":
        summary.pop("correct_drawer_rate")
        summary.pop("correct_object_rate")
    for row in per_repeat:
        for key in list(row):
            if key != "repeat" and key not in summary:
                row.pop(key)
    return {
        "task": spec.name,
        "copilot": config.kind,
        "copilot_config": config.to_dict(),
        "checkpoint": None
        if config.kind == "none"
        else str(checkpoint or default_checkpoint_path(spec.name, policy_kind_for(config.kind))),
        "pilot": pilot_cfg.kind,
        "pilot_config": pilot_cfg.as_dict(),
        "episodes": episodes,
        "repeats": repeats,
        "seed": seed,
        **summary,
        "per_repeat": per_repeat,
        "copilot_stats": copilot_stats,
    }
