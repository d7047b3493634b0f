"""``disco bench sweep``: rollout throughput of one DiSCo condition and what a grid would cost.

For N = 50 and N = 500 episodes stepped together (one condition, one repeat, one thread):
episodes per second, the denoiser FLOPs per episode (:func:`policies.bench.forward_flops` per
batch row × the rows the denoiser ran: a finished episode leaves the batch), the FLOPs done per
second, and that as a fraction of the bound: a float32 matmul's FLOP/s measured in the same run
on the same thread count, before and after the rollouts (the larger of the two: this machine's
speed drifts over minutes). The denoiser alone (plans at the same batch size, no simulation) is
timed too, and the plans' share of the rollout time (the sum of their latencies). ``engine``
says which inference path ran (fused kernels or TorchScript only, and why).

Projection: a cell of ``E`` episodes costs about ``F × base + plans × k_sw × step`` seconds,
with ``F`` the frames a batch runs and ``plans`` the plans it made (measured), ``base`` the
per-frame rest of the rollout (simulation, pilots, copilot bookkeeping) at that batch size, and
``step`` the cost of one denoiser step averaged over the run's plans (finished episodes leave
the batch, so later plans are smaller), both from the measured run. Summed over the paper's
full grid (γ, ρ ∈ {0, 0.1, …, 1}, 50 × 10 episodes per cell) for one worker, and for W workers
as the makespan of a longest-first schedule of the cells.
"""

from __future__ import annotations

import heapq
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from policies.bench import forward_flops
from policies.checkpoint import Checkpoint, default_checkpoint_path
from policies.copilots import CopilotConfig, diffusion_levels
from policies.diffusion.configuration import DiffusionConfig
from policies.diffusion.engine import kernel_status
from policies.diffusion.modeling import DiffusionModel
from policies.normalize import MinMax, Normalizer
from sim.tasks import task_spec
from study.simeval.conditions import check_task, load_policy, run_condition
from study.simeval.errors import SimEvalError

FULL_GRID = tuple(round(0.1 * i, 1) for i in range(11))


def matmul_peak_gflops(threads: int = 1, size: int = 1024, seconds: float = 1.0) -> float:
    """Best float32 ``size``² matmul rate (GFLOP/s) on ``threads`` threads over ~``seconds``."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        g = torch.Generator().manual_seed(0)
        a = torch.randn(size, size, generator=g)
        b = torch.randn(size, size, generator=g)
        out = torch.empty(size, size)
        for _ in range(3):
            torch.mm(a, b, out=out)
        best = 0.0
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            for _ in range(4):
                torch.mm(a, b, out=out)
            dt = (time.perf_counter() - t0) / 4
            best = max(best, 2.0 * size**3 / dt / 1e9)
        return best
    finally:
        torch.set_num_threads(before)


def _random_checkpoint(task: str, folder: Path) -> Path:
    spec = task_spec(task)
    config = DiffusionConfig(obs_dim=spec.obs_dim, action_dim=spec.action_dim)
    torch.manual_seed(0)
    model = DiffusionModel(config)
    norm = Normalizer(
        MinMax(-torch.ones(spec.obs_dim), torch.ones(spec.obs_dim)),
        MinMax(-torch.ones(spec.action_dim), torch.ones(spec.action_dim)),
    )
    return Checkpoint(config, norm, model.state_dict(), {"task": task}).save(
        folder / f"{task}-random.pt"
    )


def _denoiser_step_s(policy: Any, batch: int, k_sw: int, k_ip: int, reps: int = 3) -> float:
    """Seconds per denoiser step of a plan for ``batch`` rows (fast sampler)."""
    cfg = policy.config
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(batch, cfg.global_cond_dim, generator=g)
    seed = torch.rand(batch, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1
    policy.sampler.warmup(batch)
    kw = {"k_sw": k_sw, "k_ip": k_ip, "n_known": cfg.n_obs_steps, "generator": g}
    policy.sampler.plan(cond, seed, **kw)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        policy.sampler.plan(cond, seed, **kw)
        best = min(best, time.perf_counter() - t0)
    return best / k_sw


def _lpt_makespan(costs: list[float], workers: int) -> float:
    loads = [0.0] * workers
    heapq.heapify(loads)
    for c in sorted(costs, reverse=True):
        heapq.heappush(loads, heapq.heappop(loads) + c)
    return max(loads)


def bench_sweep(
    task: str = "intersection",
    sizes: tuple[int, ...] = (50, 500),
    *,
    gamma: float | None = None,
    rho: float | None = None,
    pilot: str = "corrupted",
    checkpoint: str | Path | None = None,
    seed: int = 0,
    cell_episodes: int = 50,
    cell_repeats: int = 10,
    workers: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64),
) -> dict[str, Any]:
    """Throughput at each batch size and the projected full-grid cost (module docstring);
    ``gamma`` / ``rho`` None: the task's DiSCo preset."""
    task = check_task(task)
    if not sizes or any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in sizes):
        raise SimEvalError(f"sizes must be integers >= 1, got {sizes!r}")
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(checkpoint) if checkpoint else default_checkpoint_path(task, "diffusion")
        weights = "checkpoint"
        if checkpoint is None and not path.is_file():
            path, weights = _random_checkpoint(task, Path(tmp)), "random (no shipped checkpoint)"
        policy = load_policy(path, "diffusion", task)
        flops_row = forward_flops(policy.model)
        over = {k: v for k, v in (("gamma", gamma), ("rho", rho)) if v is not None}
        config = CopilotConfig.preset(task, "disco", **over)
        k_sw, k_ip = diffusion_levels(config.gamma, config.rho, policy.config.num_train_timesteps)
        peak_before = matmul_peak_gflops(threads=1)
        runs = []
        for n in sizes:
            run = run_condition(task, pilot, config, n, 1, seed, path, batch_size=n, progress=False)
            step_s = _denoiser_step_s(policy, n, max(k_sw, 1), min(k_ip, max(k_sw, 1)))
            flops = run.network_rows * flops_row
            # the plans' own compute time in this run (the sum of their latencies)
            net_s = sum(st.get("plan_latency_ms_sum", 0.0) / 1e3 for st in run.stats)
            base_s = max(run.seconds - net_s, 0.0) / max(run.frames, 1)
            runs.append(
                {
                    "episodes": n,
                    "seconds": run.seconds,
                    "episodes_per_s": n / run.seconds,
                    "frames": run.frames,
                    "denoiser_calls": run.network_calls,
                    "network_gflop_per_episode": flops / n / 1e9,
                    "achieved_gflops": flops / run.seconds / 1e9,
                    "denoiser_only_gflops": flops_row * n / step_s / 1e9,
                    "network_share_of_time": min(net_s / run.seconds, 1.0),
                    "plans": run.network_calls // max(k_sw, 1),
                    "plan_ms": net_s / max(run.network_calls // max(k_sw, 1), 1) * 1e3,
                    "base_ms_per_frame": base_s * 1e3,
                    "denoiser_step_ms": step_s * 1e3,
                    "success_rate": run.summary()["success_rate"],
                    "k_sw": k_sw,
                }
            )
        # The bound: the better of two matmul measurements, before and after the runs (this
        # machine's speed drifts over minutes; the larger bound gives the smaller fraction).
        peak_after = matmul_peak_gflops(threads=1)
        peak = max(peak_before, peak_after)
        rows = [
            {
                **r,
                "fraction_of_bound": r["achieved_gflops"] / peak,
                "denoiser_only_fraction": r["denoiser_only_gflops"] / peak,
            }
            for r in runs
        ]
        big = max(rows, key=lambda r: r["episodes"])
        projection = _project(
            policy, big, task, cell_episodes * cell_repeats, workers, sizes=max(sizes)
        )
    return {
        "task": task,
        "pilot": pilot,
        "copilot": {"gamma": config.gamma, "rho": config.rho, "k_sw": k_sw, "k_ip": k_ip},
        "checkpoint": str(path) if weights == "checkpoint" else None,
        "weights": weights,
        "seed": seed,
        "threads": 1,
        "cpu_count": os.cpu_count(),
        "forward_mflop_per_row": flops_row / 1e6,
        "matmul_peak_gflops": peak,
        "matmul_peak_before_after_gflops": [peak_before, peak_after],
        "engine": kernel_status(),
        "sizes": rows,
        "projection": projection,
    }


def _project(
    policy: Any,
    measured: dict[str, Any],
    task: str,
    episodes_per_cell: int,
    workers: tuple[int, ...],
    sizes: int,
) -> dict[str, Any]:
    """The full-grid estimate from the largest measured batch (module docstring)."""
    cfg = policy.config
    batch = min(episodes_per_cell, sizes)
    n_batches = -(-episodes_per_cell // batch)
    frames = measured["frames"]  # frames one batch ran
    base = measured["base_ms_per_frame"] / 1e3
    step = measured["plan_ms"] / 1e3 / max(measured["k_sw"], 1)  # per step, averaged over plans
    plans = measured["plans"]  # as many plans per batch as the measured run made
    costs = []
    for g in FULL_GRID:
        k_sw, _ = diffusion_levels(g, 0.0, cfg.num_train_timesteps)
        cell = n_batches * (frames * base + plans * k_sw * step)
        costs += [cell] * len(FULL_GRID)
    total = sum(costs)
    return {
        "grid": f"gamma, rho in {{0, 0.1, ..., 1}}: {len(costs)} cells x {episodes_per_cell} "
        f"episodes = {len(costs) * episodes_per_cell} episodes",
        "assumes": f"batches of {batch} episodes, {frames} frames per batch, one thread per worker",
        "one_worker_s": total,
        "two_cores_s": _lpt_makespan(costs, 2),
        "workers": {
            str(w): {"makespan_s": _lpt_makespan(costs, w), "ideal_s": total / w} for w in workers
        },
        "largest_cell_s": max(costs),
    }
