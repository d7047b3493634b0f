"""Automatic evaluation of a registered checkpoint, with the functions ``disco evaluate`` runs.

Three conditions, each ``repeats`` × ``episodes`` episodes of :func:`study.evaluation.evaluate`
on the same episode seeds (derived from ``(seed, repeat, episode)``) and balanced goals:

- ``autonomous``: the policy driving alone — for a diffusion checkpoint DiSCo with γ = 1, ρ = 0,
  β = 0 and no inference delay (``disco evaluate``'s ``--delay 0``: with D > 0 the first D frames
  would execute the pilot's action) under the ``clean`` pilot, whose input is then never used;
  for a state-based one the State-Based Copilot with γ = 1 (β is 0 already). It is not told the
  goal, so its headline is reaching some goal (``any_goal_rate``), the prompted one is chance;
- ``no-copilot``: the ``corrupted`` surrogate pilot alone (the baseline);
- ``copilot``: the same pilot through the checkpoint's copilot at the task's preset
  (:mod:`sim.tasks`): DiSCo for a diffusion checkpoint, State-Based for a state-based one.

The stored result keeps, per condition, the settings ``disco evaluate`` reports (copilot config
with γ ρ β and the delay, pilot with its corruption, episodes, repeats, seed) and the command
that reruns it, plus the episode seeds and a summary of the success rates. The entry's
``evaluation_status`` goes ``running`` → ``done``, or ``failed`` with the reason.

It is meant to run in a low-priority background process beside live trials on a small machine:
the default size is modest (:data:`~study.registry.DEFAULT_EPISODES` ×
:data:`~study.registry.DEFAULT_REPEATS` per condition; measured in docs/checkpoints.md), the
copilots run on one thread, and ``should_pause()`` is asked before every batch (one repeat of
one condition) and, within a batch, between frames once :data:`PAUSE_CHECK_S` has passed since
it was last asked: while it returns True the evaluation sleeps. Each repeat is seeded on its own
and the copilots' virtual clock counts frames, so pausing never changes a result.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from sqlalchemy import Engine

from sim.version import code_version
from study.db import transaction
from study.models import PolicyCheckpoint, utcnow
from study.registry import (
    DEFAULT_EPISODES,
    DEFAULT_REPEATS,
    EVALUATED,
    CheckpointInfo,
    RegistryError,
    evaluation_batches,
    get_checkpoint,
)

PAUSE_POLL_S = 1.0
"""How often a paused evaluation asks ``should_pause()`` again."""
PAUSE_CHECK_S = 1.0
"""Within a batch, ``should_pause()`` is asked between frames at most this often (it may be a
database query; a Drawers batch runs for a minute or more)."""
KEPT_KEYS = (
    "copilot",
    "copilot_config",
    "checkpoint",
    "pilot",
    "pilot_config",
    "episodes",
    "repeats",
    "seed",
    "goal_mix",
    "per_repeat",
)
"""What each condition's stored result keeps of ``evaluate``'s dict, besides the rates."""


@dataclass(frozen=True)
class EvaluatedCondition:
    """One condition of an automatic evaluation: how ``disco evaluate`` is asked to run it."""

    key: str  # one of study.registry.EVALUATED
    label: str
    copilot: str  # none | state-based | disco
    pilot: str  # clean | corrupted
    params: dict[str, Any]  # copilot overrides of the task's preset (evaluate's options)

    def command(self, task: str, episodes: int, repeats: int, seed: int, path: str) -> str:
        """The ``disco evaluate`` command line that reruns this condition."""
        flag = {"gamma": "--gamma", "rho": "--rho", "beta": "--beta", "inference_delay": "--delay"}
        parts = [
            f"disco evaluate {task} --copilot {self.copilot} --pilot {self.pilot}",
            f"--episodes {episodes} --repeats {repeats} --seed {seed}",
            *(f"{flag[k]} {v:g}" for k, v in self.params.items()),
        ]
        if self.copilot != "none":
            parts.append(f"--checkpoint {path}")
        return " ".join(parts)


def evaluated_conditions(kind: str) -> list[EvaluatedCondition]:
    """The conditions evaluated for a checkpoint of policy ``kind`` (diffusion, state-based),
    in the order of :data:`study.registry.EVALUATED`."""
    if kind == "diffusion":
        autonomous = EvaluatedCondition(
            "autonomous",
            "Autonomous (DiSCo γ=1, ρ=0, β=0, D=0)",
            "disco",
            "clean",
            {"gamma": 1.0, "rho": 0.0, "beta": 0.0, "inference_delay": 0},
        )
        helped = EvaluatedCondition("copilot", "DiSCo (task preset)", "disco", "corrupted", {})
    elif kind == "state-based":
        autonomous = EvaluatedCondition(
            "autonomous", "Autonomous (State-Based γ=1)", "state-based", "clean", {"gamma": 1.0}
        )
        helped = EvaluatedCondition(
            "copilot", "State-Based (task preset)", "state-based", "corrupted", {}
        )
    else:
        raise RegistryError(f"unknown policy kind {kind!r}; expected diffusion or state-based")
    baseline = EvaluatedCondition("no-copilot", "No Copilot", "none", "corrupted", {})
    out = [autonomous, baseline, helped]
    assert tuple(c.key for c in out) == EVALUATED
    return out


def _set(engine: Engine, checkpoint_id: int, status: str, evaluation: dict[str, Any]) -> None:
    with transaction(engine) as db:
        row = db.get(PolicyCheckpoint, checkpoint_id)
        if row is None:
            raise RegistryError(f"registered checkpoint {checkpoint_id} was deleted meanwhile")
        row.evaluation_status = status
        row.evaluation = evaluation


def _check_counts(episodes: int, repeats: int, seed: int) -> None:
    for n, what in ((episodes, "episodes"), (repeats, "repeats")):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise RegistryError(f"{what} must be a whole number >= 1, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise RegistryError(f"seed must be a whole number >= 0, got {seed!r}")


def _load(info: CheckpointInfo) -> Path:
    """The entry's file, checked: still the registered content, a policy that fits its task."""
    from policies.checkpoint import load_checkpoint
    from policies.checkpoint_paths import file_sha256
    from sim.tasks import task_spec

    path = Path(info.path)
    if not path.is_file():
        raise RegistryError(f"its file {path} is missing")
    if file_sha256(path) != info.sha256:
        raise RegistryError(f"its file {path} has changed since it was registered")
    spec = task_spec(info.task)
    load_checkpoint(
        path, kind=info.kind, task=info.task, obs_dim=spec.obs_dim, action_dim=spec.action_dim
    )
    return path


def _summary(kind: str, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The headline rates. The policy alone is not told the goal, so its measure is reaching
    *some* goal (``any_goal_rate``; the prompted one is chance), as in docs/results.md."""
    return {
        "copilot": "disco" if kind == "diffusion" else "state-based",
        "autonomous_any_goal": results["autonomous"]["any_goal_rate"],
        "autonomous_success": results["autonomous"]["success_rate"],
        "no_copilot_success": results["no-copilot"]["success_rate"],
        "copilot_success": results["copilot"]["success_rate"],
        "episodes": results["copilot"]["episodes"] * results["copilot"]["repeats"],
    }


def evaluate_checkpoint(
    engine: Engine,
    checkpoint_id: int,
    *,
    episodes: int = DEFAULT_EPISODES,
    repeats: int = DEFAULT_REPEATS,
    seed: int = 0,
    should_pause: Callable[[], bool] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Evaluate registered checkpoint ``checkpoint_id`` (see the module docstring), store the
    result in its entry and return it.

    ``should_pause()`` is called before each batch (one repeat of one condition) and between
    frames once :data:`PAUSE_CHECK_S` seconds have passed since the last call; while it returns
    True it is called again every :data:`PAUSE_POLL_S` seconds and the evaluation sleeps.
    ``progress(done, total)`` is called with the batches finished (of
    :func:`study.registry.evaluation_batches`). The status is ``running`` while it runs, then
    ``done``; any failure stores ``failed`` with the reason (also when interrupted) and raises
    :class:`RegistryError` (an interruption is re-raised as it is).
    """
    from study.evaluation import copilot_config, episode_seeds, evaluate

    _check_counts(episodes, repeats, seed)
    info = get_checkpoint(engine, checkpoint_id)
    settings = {
        "episodes": episodes,
        "repeats": repeats,
        "seed": seed,
        "episode_seeds": [episode_seeds(seed, r, episodes) for r in range(repeats)],
        "checkpoint": info.path,
        "sha256": info.sha256,
    }
    _set(engine, info.id, "running", {"settings": settings, "started_at": _now()})
    total = evaluation_batches(repeats)
    done = 0
    paused = 0.0
    t0 = time.perf_counter()

    asked = time.monotonic()

    def wait_while_paused() -> None:
        nonlocal paused, asked
        waited = time.perf_counter()
        while should_pause is not None and should_pause():
            time.sleep(PAUSE_POLL_S)
        paused += time.perf_counter() - waited
        asked = time.monotonic()

    def before_batch(base: int, r: int) -> None:
        if progress is not None:
            progress(base + r, total)
        wait_while_paused()

    def between_frames() -> None:
        if should_pause is not None and time.monotonic() - asked >= PAUSE_CHECK_S:
            wait_while_paused()

    results: dict[str, dict[str, Any]] = {}
    try:
        path = _load(info)
        for cond in evaluated_conditions(info.kind):
            base = done
            out = evaluate(
                info.task,
                pilot=cond.pilot,
                episodes=episodes,
                repeats=repeats,
                seed=seed,
                copilot=copilot_config(info.task, cond.copilot, **cond.params),
                checkpoint=None if cond.copilot == "none" else path,
                before_repeat=partial(before_batch, base),
                between_frames=between_frames,
            )
            done = base + repeats
            rates = {k: v for k, v in out.items() if k.endswith("_rate") or k.startswith("mean_")}
            results[cond.key] = {
                "label": cond.label,
                **{k: out[k] for k in KEPT_KEYS},
                **rates,
                "command": cond.command(info.task, episodes, repeats, seed, str(path)),
            }
    except BaseException as exc:
        reason = "interrupted" if not isinstance(exc, Exception) else f"{exc}"
        failed = {
            "settings": settings,
            "error": reason,
            "error_type": type(exc).__name__,
            "finished_at": _now(),
            "conditions": results,
        }
        _set(engine, info.id, "failed", failed)
        if not isinstance(exc, Exception):
            raise
        raise RegistryError(f"evaluation of checkpoint {info.name!r} failed: {reason}") from exc
    if progress is not None:
        progress(total, total)
    evaluation = {
        "settings": settings,
        "conditions": results,
        "summary": _summary(info.kind, results),
        "seconds": round(time.perf_counter() - t0, 1),
        "paused_s": round(paused, 2),
        "code_version": code_version(),
        "finished_at": _now(),
    }
    _set(engine, info.id, "done", evaluation)
    return evaluation


def _now() -> str:
    return utcnow().isoformat(timespec="seconds")
