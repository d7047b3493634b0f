"""Speed of :meth:`IntersectionWorld.step`, in vehicle-steps per second (a measurement only).

The actions are precomputed, so only the world step is timed: ``actions="expert"`` first drives
the batch with the expert and records its actions, then replays them from the same reset (the
replay follows the same trajectories, since the world is deterministic); ``actions="random"``
uses uniform random actions (most cars crash and freeze early — frozen cars cost the same).
numpy's element-wise kernels and the C kernels (:mod:`sim.intersection.kernels`: range sensor,
footprint and exit tests) run on one thread, so this is a one-core figure; ``kernels`` in the
result says whether the C kernels ran (without a C compiler the numpy fallback is far slower).
The range sensor's candidate table is built, and the kernels compiled, before the timing.
"""

from __future__ import annotations

import platform
import time
from typing import Any, Literal

import numpy as np

from . import kernels, raycast
from .expert import IntersectionExpert
from .geometry import GOALS
from .world import IntersectionConfig, IntersectionWorld


def bench_intersection(
    n: int = 500,
    steps: int = 100,
    seed: int = 0,
    actions: Literal["expert", "random"] = "expert",
    repeats: int = 5,
    config: IntersectionConfig | None = None,
) -> dict[str, Any]:
    """Time ``repeats`` runs of ``steps`` world steps of ``n`` cars; returns the figures."""
    if n < 1 or steps < 1 or repeats < 1:
        raise ValueError(f"n, steps and repeats must be >= 1, got {n}, {steps}, {repeats}")
    if actions not in ("expert", "random"):
        raise ValueError(f"actions must be 'expert' or 'random', got {actions!r}")
    cfg = config or IntersectionConfig()
    world = IntersectionWorld(n, cfg)
    goals = [GOALS[i % len(GOALS)] for i in range(n)]
    if actions == "expert":
        expert = IntersectionExpert(cfg)
        obs = world.reset(goals, seed)
        recorded = []
        for _ in range(steps):
            a = expert.act_batch(obs, goals)
            recorded.append(a)
            obs = world.step(a).obs
        plan = np.stack(recorded)
    else:
        plan = np.random.default_rng(seed).uniform(-1.0, 1.0, (steps, n, 2))
    times, cpu = [], []
    running = 0
    for _ in range(repeats):
        world.reset(goals, seed)
        t0, c0 = time.perf_counter(), time.thread_time()
        for k in range(steps):
            world.step(plan[k])
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        running = int((~world.done).sum())
    t = float(np.median(times))
    return {
        "n": n,
        "steps": steps,
        "actions": actions,
        "repeats": repeats,
        "seconds_median": t,
        "seconds_min": float(min(times)),
        "vehicle_steps_per_s": n * steps / t,
        "vehicle_steps_per_s_best": n * steps / float(min(times)),
        # per second of this thread's CPU time: what a core of its own would give, on a
        # machine where other processes take turns on it
        "vehicle_steps_per_cpu_s": n * steps / float(np.median(cpu)),
        "running_at_end": running,
        "kernels": kernels.status(),
        "ray_trigonometry": "C"
        if kernels.load_library() and raycast.c_trig_is_numpys()
        else "numpy",
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
