"""Recording expert demonstrations (the data ``disco train`` learns from).

Each episode runs the task's scripted expert towards a goal; goals cycle so they are balanced.
With ``noise > 0`` the *executed* action is the expert's plus Gaussian noise (clipped to
[-1, 1]) for state diversity, while the recorded label stays the expert's action; the executed
action is kept too, as the extra ``action.executed`` (:mod:`sim.demos`), so expert sets have
the columns sets made by people have. Only
successful episodes are kept: a failed attempt is replaced by a new one with the next seed, and
the number of attempts is stored in the metadata.
"""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
from tqdm import tqdm

from sim.demos import EXECUTED, Demos
from sim.tasks import balanced_goals, make_env, make_expert, task_spec
from sim.version import code_version, library_versions


class ExpertFailedError(ValueError):
    """The (noisy) expert succeeded too rarely to record the episodes asked for."""


def record_demos(
    task: str,
    episodes: int | None = None,
    seed: int = 0,
    noise: float | None = None,
    progress: bool = True,
    max_attempts_factor: int = 3,
) -> Demos:
    """Record ``episodes`` successful expert episodes of ``task`` from ``seed``; ``episodes`` /
    ``noise`` None: the task's ``demo_episodes`` / ``demo_noise`` (:class:`sim.tasks.TaskSpec`)."""
    spec = task_spec(task)
    n = spec.demo_episodes if episodes is None else episodes
    noise = spec.demo_noise if noise is None else noise
    if n < 1:
        raise ValueError(f"episodes must be >= 1, got {n}")
    if not 0.0 <= noise <= 1.0:
        raise ValueError(f"noise must be in [0, 1], got {noise}")
    env = make_env(task)
    expert = make_expert(task)
    noise_rng = np.random.default_rng(np.random.SeedSequence([seed, 0xD3]))
    kept: list[tuple[np.ndarray, np.ndarray]] = []
    executed_kept: list[dict[str, np.ndarray]] = []
    goals_out: list[str] = []
    seeds_out: list[int] = []
    outcomes: list[str] = []
    attempts = 0
    goals = balanced_goals(task, n)
    bar = tqdm(total=n, desc=f"demos {task}", disable=not progress)
    try:
        for goal in goals:
            while True:
                if attempts >= max_attempts_factor * n:
                    raise ExpertFailedError(
                        f"the {task} expert failed too often ({attempts} attempts for {len(kept)} "
                        f"successful episodes; at most {max_attempts_factor} per episode): "
                        "lower --noise"
                    )
                ep_seed = seed + attempts
                attempts += 1
                obs, _ = env.reset(seed=ep_seed, options={"goal": goal})
                expert.reset(goal, obs)
                obs_list, act_list, exec_list = [], [], []
                info: dict = {}
                for _ in range(spec.max_frames + 1):
                    label = np.asarray(expert.act(obs), dtype=np.float64)
                    executed = label
                    if noise > 0:
                        executed = np.clip(label + noise_rng.normal(0.0, noise, label.shape), -1, 1)
                    obs_list.append(np.asarray(obs, dtype=np.float32))
                    act_list.append(label.astype(np.float32))
                    exec_list.append(np.asarray(executed, dtype=np.float32))
                    obs, _, terminated, truncated, info = env.step(executed)
                    if terminated or truncated:
                        break
                if info.get("outcome") == "success":
                    kept.append((np.stack(obs_list), np.stack(act_list)))
                    executed_kept.append({EXECUTED: np.stack(exec_list)})
                    goals_out.append(goal)
                    seeds_out.append(ep_seed)
                    outcomes.append("success")
                    bar.update(1)
                    break
    finally:  # a failed recording must not leave a half-drawn bar after its error
        bar.close()
    meta = {
        "task": task,
        "obs_fields": list(spec.obs_fields),
        "action_fields": list(spec.action_fields),
        "seed": seed,
        "episodes": n,
        "attempts": attempts,
        "noise": noise,
        "control_dt": spec.control_dt,
        "code_version": code_version(),
        "libraries": library_versions(),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    return Demos.from_episodes(kept, goals_out, seeds_out, outcomes, meta, executed_kept)
