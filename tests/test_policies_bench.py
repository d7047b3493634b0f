"""The copilot benchmark reports every key the issue names (its numbers are measured by hand)."""

from __future__ import annotations

from policies.bench import _time_interleaved, bench_copilot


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
