"""Latency benchmarks for the copilots (run by hand; tests check what they report, not times).

``bench_copilot()`` times what the study needs in real time — one DiSCo plan (K = 100, ρ = 1,
P = 16, 7-D actions, batch 1) at γ = 0.3 and γ = 1, one State-Based Copilot frame — plus the
network's FLOPs, the throughput achieved, and the speed-up over a peer recipe (diffusers'
``DDPMScheduler`` loop around the same network, eager, the same steps and inpainting; the
two timed in alternation, plan by plan).
``network_size_table()`` times one denoiser forward for several widths. Weights are random
(latency does not depend on them) unless a checkpoint is given.

Example::

    .venv/bin/python -c "from policies.bench import bench_copilot; print(bench_copilot())"
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from policies.checkpoint import Checkpoint, load_checkpoint
from policies.copilots import BatchCopilot, CopilotConfig
from policies.diffusion.configuration import DiffusionConfig
from policies.diffusion.modeling import DiffusionModel, DiffusionPolicy
from policies.normalize import MinMax, Normalizer
from policies.schedule import OUTPUT_CODES

DEFAULT_SIZES: tuple[tuple[int, ...], ...] = (
    (16, 32),
    (32, 64),
    (48, 96),
    (64, 128),
    (32, 64, 128),
    (32,),
    (64,),
)


def percentiles(ms: Sequence[float]) -> tuple[float, float]:
    """(p50, p99) of a list of milliseconds."""
    a = np.asarray(ms, dtype=np.float64)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def forward_flops(model: DiffusionModel, batch: int = 1) -> float:
    """FLOPs (2 × multiply-adds of convolutions and linears) of one denoiser body forward."""
    cfg = model.config
    total = [0.0]

    def hook(mod: nn.Module, inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        if isinstance(mod, nn.Conv1d | nn.ConvTranspose1d):
            per_out = mod.in_channels // mod.groups * mod.kernel_size[0]
            if isinstance(mod, nn.ConvTranspose1d):  # each input element scatters to k outputs
                total[0] += 2.0 * inp[0].numel() * mod.out_channels * mod.kernel_size[0]
            else:
                total[0] += 2.0 * out.numel() * per_out
        elif isinstance(mod, nn.Linear):
            total[0] += 2.0 * out.numel() * mod.in_features

    unet = model.unet
    handles = [m.register_forward_hook(hook) for m in unet.body.modules()]
    try:
        with torch.inference_mode():
            x = torch.zeros(batch, cfg.horizon, cfg.action_dim)
            film = torch.zeros(batch, unet.film_dim, 1)
            unet.body(x, film)
    finally:
        for h in handles:
            h.remove()
    return total[0]


def _random_policy(config: DiffusionConfig, seed: int, fast: bool = True) -> DiffusionPolicy:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = DiffusionModel(config).eval()
    ones = torch.ones(config.obs_dim)
    norm = Normalizer(
        MinMax(-ones, ones), MinMax(-torch.ones(config.action_dim), torch.ones(config.action_dim))
    )
    return DiffusionPolicy(config, norm, model, fast=fast)


def _time(fn: Callable[[], Any], n: int, warm: int = 5) -> list[float]:
    for _ in range(warm):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _time_interleaved(fns: Sequence[Callable[[], Any]], n: int, warm: int = 2) -> list[list[float]]:
    """Times of each of ``fns`` run in turn ``n`` times (ms), so drift hits all of them alike.

    The shared machines we measure on change speed within minutes; timing one recipe after the
    other let that drift into their ratio (measured: the peer ratio varied widely between runs
    on one machine; docs/performance.md, ``disco bench copilot``).
    """
    for _ in range(warm):
        for fn in fns:
            fn()
    out: list[list[float]] = [[] for _ in fns]
    for _ in range(n):
        for times, fn in zip(out, fns, strict=True):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    return out


def time_forward(
    config: DiffusionConfig, threads: int = 2, n: int = 200, seed: int = 0
) -> dict[str, float]:
    """Latency of one denoiser step, batch 1: the live path's (the fused C loop's forward;
    None without the kernels), the frozen TorchScript body's and one eager full forward."""
    torch.set_num_threads(threads)
    policy = _random_policy(config, seed)
    model = policy.model
    sampler = policy.sampler
    x = torch.randn(1, config.horizon, config.action_dim)
    cond = torch.randn(1, config.global_cond_dim)
    film = sampler.film([5], cond)[0]
    k = torch.tensor([5])
    with torch.inference_mode():
        fast = percentiles(_time(lambda: sampler._body(x, film), n))
        eager = percentiles(_time(lambda: model.unet(x, k, cond), n))
    loop = sampler.live_loop()
    fused = percentiles(_time(lambda: loop.forward(x, film), n)) if loop else (None, None)
    return {
        "params_k": sum(p.numel() for p in model.parameters()) / 1e3,
        "mflops": forward_flops(model) / 1e6,
        "fused_p50_ms": fused[0],
        "fused_p99_ms": fused[1],
        "fast_p50_ms": fast[0],
        "fast_p99_ms": fast[1],
        "eager_p50_ms": eager[0],
        "eager_p99_ms": eager[1],
    }


def network_size_table(
    sizes: Sequence[tuple[int, ...]] = DEFAULT_SIZES,
    threads: int = 2,
    obs_dim: int = 24,
    action_dim: int = 7,
    n: int = 200,
) -> list[dict[str, Any]]:
    """One :func:`time_forward` row per ``down_dims`` (plus projected plan times)."""
    rows = []
    for dims in sizes:
        cfg = DiffusionConfig(obs_dim=obs_dim, action_dim=action_dim, down_dims=dims)
        row: dict[str, Any] = {"down_dims": dims, **time_forward(cfg, threads, n)}
        row["plan30_est_ms"] = 30 * row["fast_p50_ms"]
        if row["fused_p50_ms"] is not None:
            row["plan30_fused_est_ms"] = 30 * row["fused_p50_ms"]
        rows.append(row)
    return rows


def _peer_plan(
    model: DiffusionModel,
    cond: torch.Tensor,
    seed: torch.Tensor,
    k_sw: int,
    k_ip: int,
    n_known: int,
    generator: torch.Generator,
) -> torch.Tensor:
    """The peer recipe: diffusers' DDPMScheduler loop, eager network call per step."""
    from diffusers import DDPMScheduler

    cfg = model.config
    # one diffusers scheduler per way of reading the output ("hybrid" switches by level)
    type_of = {code: name for name, code in OUTPUT_CODES.items()}
    by_code = {
        code: DDPMScheduler(
            num_train_timesteps=cfg.num_train_timesteps,
            beta_schedule="squaredcos_cap_v2",
            clip_sample=True,
            prediction_type=type_of[code],
            variance_type="fixed_small",
        )
        for code in set(model.schedule.predictions)
    }
    sched = by_code[model.schedule.predictions[0]]
    with torch.no_grad():
        noise = torch.randn(seed.shape, generator=generator)
        x = sched.add_noise(seed, noise, torch.tensor([k_sw - 1]))
        for i, t in enumerate(range(k_sw - 1, -1, -1)):
            sched = by_code[model.schedule.predictions[t]]
            eps = model.unet(x, torch.full((x.shape[0],), t, dtype=torch.long), cond)
            x = sched.step(eps, t, x, generator=generator).prev_sample
            if i < k_ip:
                if t > 0:
                    z = torch.randn(seed[:, :n_known].shape, generator=generator)
                    x[:, :n_known] = sched.add_noise(seed[:, :n_known], z, torch.tensor([t - 1]))
                else:
                    x[:, :n_known] = seed[:, :n_known]
    return x


def _disco_plan_times(policy: DiffusionPolicy, gamma: float, n: int, seed: int) -> list[float]:
    """Per-plan latency of the DiSCo copilot path (seed, sampler, unnormalize), batch 1."""
    cfg = CopilotConfig(
        kind="disco",
        gamma=gamma,
        rho=1.0,
        beta=0.3,
        replan_interval=1,
        inference_delay=0,
        seed=seed,
    )
    cop = BatchCopilot(cfg, policy)
    rng = np.random.default_rng(seed)
    pc = policy.config
    cop.reset(rng.uniform(-1, 1, (1, pc.obs_dim)))
    out = []
    for i in range(n + 5):
        _, info = cop.step(
            rng.uniform(-1, 1, (1, pc.obs_dim)), rng.uniform(-1, 1, (1, pc.action_dim))
        )
        if i >= 5:
            out.append(float(info.latency_ms))
    return out


def bench_copilot(
    threads: int = 2,
    *,
    obs_dim: int = 24,
    action_dim: int = 7,
    down_dims: tuple[int, ...] | None = None,
    checkpoint: str | Checkpoint | None = None,
    n_plans: int = 100,
    seed: int = 0,
) -> dict[str, Any]:
    """Latency and throughput of the copilots on this machine (see the module docstring).

    Keys: ``disco_plan_gamma0.3_p50_ms``, ``disco_plan_gamma0.3_p99_ms``,
    ``disco_plan_gamma1_p99_ms``, ``state_based_step_p99_ms``, ``forward_mflops``,
    ``achieved_gflops``, ``peer_ratio`` (peer time / ours; None without diffusers),
    ``peak_rss_mb``, plus the settings used and ``plan_path``, the path a live plan took.
    """
    if threads < 1 or n_plans < 1:
        raise ValueError(f"threads and plans must be >= 1, got {threads}, {n_plans}")
    torch.set_num_threads(threads)
    if checkpoint is not None:
        ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
        policy = ckpt.policy()
    else:
        extra = {} if down_dims is None else {"down_dims": down_dims}
        policy = _random_policy(
            DiffusionConfig(obs_dim=obs_dim, action_dim=action_dim, **extra), seed
        )
    pc = policy.config
    t03 = _disco_plan_times(policy, 0.3, n_plans, seed)
    t1 = _disco_plan_times(policy, 1.0, max(20, n_plans // 2), seed)
    p03 = percentiles(t03)
    p1 = percentiles(t1)

    sb_cfg = DiffusionConfig.state_based(pc.obs_dim, pc.action_dim)
    sb = BatchCopilot(
        CopilotConfig.preset("block-choice", "state-based"), _random_policy(sb_cfg, seed)
    )
    rng = np.random.default_rng(seed)
    sb.reset(rng.uniform(-1, 1, (1, pc.obs_dim)))
    obs = rng.uniform(-1, 1, (1, pc.obs_dim))
    user = rng.uniform(-1, 1, (1, pc.action_dim))
    sb_times = _time(lambda: sb.step(obs, user), n_plans * 2)

    k_sw = 30
    mflops = forward_flops(policy.model) / 1e6
    result: dict[str, Any] = {
        "threads": threads,
        "plan_path": (
            "fused C loop (one thread)"
            if policy.sampler.live_loop() is not None
            else "frozen TorchScript"
        ),
        "down_dims": pc.down_dims,
        "params": sum(p.numel() for p in policy.model.parameters()),
        "disco_plan_gamma0.3_p50_ms": p03[0],
        "disco_plan_gamma0.3_p99_ms": p03[1],
        "disco_plan_gamma1_p50_ms": p1[0],
        "disco_plan_gamma1_p99_ms": p1[1],
        "state_based_step_p50_ms": percentiles(sb_times)[0],
        "state_based_step_p99_ms": percentiles(sb_times)[1],
        "forward_mflops": mflops,
        "achieved_gflops": mflops * k_sw / p03[0],
        "peer_ratio": None,
        "peer_plan_gamma0.3_p50_ms": None,
    }
    try:
        import diffusers  # noqa: F401
    except ImportError:
        pass
    else:
        cond = torch.randn(1, pc.global_cond_dim)
        seed_t = torch.rand(1, pc.horizon, pc.action_dim) * 2 - 1
        gen = torch.Generator().manual_seed(seed)
        peer, ours = _time_interleaved(
            (
                lambda: _peer_plan(policy.model, cond, seed_t, k_sw, k_sw, pc.n_obs_steps, gen),
                lambda: policy.sampler.plan(
                    cond, seed_t, k_sw=k_sw, k_ip=k_sw, n_known=pc.n_obs_steps, generator=gen
                ),
            ),
            max(20, n_plans // 2),
        )
        result["peer_plan_gamma0.3_p50_ms"] = percentiles(peer)[0]
        result["peer_ratio"] = percentiles(peer)[0] / percentiles(ours)[0]
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


__all__ = [
    "DEFAULT_SIZES",
    "bench_copilot",
    "forward_flops",
    "network_size_table",
    "percentiles",
    "time_forward",
]
