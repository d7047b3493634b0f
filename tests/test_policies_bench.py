"""The copilot benchmark reports every key the issue names (its numbers are measured by hand)."""

from __future__ import annotations

import os

from policies.bench import _time_interleaved, bench_copilot, time_forward
from policies.diffusion.configuration import DiffusionConfig
from policies.diffusion.engine import load_kernels


def test_interleaved_timing_runs_the_recipes_in_turn() -> None:
    calls: list[str] = []
    times = _time_interleaved((lambda: calls.append("a"), lambda: calls.append("b")), 3, warm=1)
    assert calls == ["a", "b"] * 4
    assert [len(t) for t in times] == [3, 3]
    assert all(x >= 0 for t in times for x in t)


def test_bench_copilot_reports_the_named_keys() -> None:
    result = bench_copilot(threads=1, obs_dim=4, action_dim=2, down_dims=(8, 16), n_plans=2)
    for key in (
        "disco_plan_gamma0.3_p50_ms",
        "disco_plan_gamma0.3_p99_ms",
        "disco_plan_gamma1_p99_ms",
        "state_based_step_p99_ms",
        "forward_mflops",
        "achieved_gflops",
        "peer_ratio",
        "peak_rss_mb",
    ):
        assert isinstance(result[key], float) and result[key] > 0, key
    assert result["down_dims"] == (8, 16)
    assert result["disco_plan_gamma0.3_p50_ms"] <= result["disco_plan_gamma0.3_p99_ms"]
    fused = load_kernels() is not None
    assert fused or not os.environ.get("CI")
    assert result["plan_path"] == ("fused C loop (one thread)" if fused else "frozen TorchScript")


def test_time_forward_times_the_live_torchscript_and_eager_forwards() -> None:
    cfg = DiffusionConfig(obs_dim=4, action_dim=2, down_dims=(8, 16), n_groups=4)
    row = time_forward(cfg, threads=1, n=3)
    keys = ["fast_p50_ms", "fast_p99_ms", "eager_p50_ms", "eager_p99_ms"]
    if load_kernels() is not None:
        keys += ["fused_p50_ms", "fused_p99_ms"]
    for key in keys:
        assert isinstance(row[key], float) and row[key] > 0, key
    assert row["mflops"] > 0 and row["params_k"] > 0
