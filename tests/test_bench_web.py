"""``disco bench web``: its pure parts (rates, the JSON object, the study it creates, the tick
statistics of the control loop, peak memory), and one end-to-end run of the command with a
real headless Chromium (skipped without Chromium or Playwright, except under CI=true, where it
fails and says how to fix it — as the other browser tests do)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from app.bench_web import (
    TARGETS,
    BenchError,
    PeakMemory,
    Sample,
    bench_web,
    sample_from_row,
    study_toml,
    summarize,
)
from study.config import StudyConfig
from study.runner import TickStats, WallClock

KEYS = {
    "input_hz",
    "scene_updates_per_s",
    "control_loop_hz",
    "control_loop_jitter_p50_ms",
    "control_loop_jitter_p99_ms",
    "control_loop_jitter_max_ms",
    "control_loop_late_p99_ms",
    "serve_peak_rss_mb",
    "targets",
    "meets_targets",
    "settings",
}


def test_tick_stats_measure_the_deviation_from_the_period() -> None:
    ticks = TickStats(maxlen=100)
    assert ticks.summary(0.1)["jitter_p99_ms"] is None
    t = 0.0
    for i in range(50):
        late = 0.005 if i == 10 else 0.0  # one period starts 5 ms late
        ticks.record(t + i * 0.1, t + i * 0.1 + late)
    s = ticks.summary(0.1)
    assert s["n"] == 50
    assert s["jitter_p50_ms"] == pytest.approx(0.0, abs=1e-6)
    assert s["jitter_max_ms"] == pytest.approx(5.0, abs=1e-6)  # 105 ms, then 95 ms
    assert s["late_max_ms"] == pytest.approx(5.0, abs=1e-6)
    for i in range(200):
        ticks.record(float(i), float(i))
    assert len(ticks) == 100  # bounded


def test_the_wall_clock_records_each_period() -> None:
    ticks = TickStats()
    clock = WallClock(ticks)
    t0 = clock.now()
    for i in range(4):
        clock.wait_until(t0 + 0.01 * i)
    s = ticks.summary(0.01)
    assert s["n"] == 4 and s["late_max_ms"] >= 0.0
    assert WallClock().ticks is None


def test_summarize_gives_rates_targets_and_settings() -> None:
    row = {"input_received": 100, "viewer_updates": 7, "run": {"frames": 12}}
    first = sample_from_row(row, 10.0)
    assert first == Sample(t=10.0, input_received=100, viewer_updates=7, frames=12)
    last = Sample(t=12.0, input_received=300, viewer_updates=27, frames=32)
    run = {"ticks": {"n": 32, "jitter_p50_ms": 0.1, "jitter_p99_ms": 1.5, "jitter_max_ms": 3.0}}
    out = summarize(first, last, run, 512.0, {"seconds": 2.0}, viewer_clients=1)
    assert KEYS <= set(out)
    assert out["input_hz"] == 100.0 and out["scene_updates_per_s"] == 10.0
    assert out["control_loop_hz"] == 10.0 and out["measured_s"] == 2.0
    assert out["meets_targets"] == {
        "input_hz": True,
        "control_loop_jitter_p99_ms": True,
        "serve_peak_rss_mb": True,
    }
    slow = summarize(first, Sample(12.0, 150, 9, 20), {"ticks": {}}, 2048.0, {})
    assert not any(slow["meets_targets"].values())
    assert set(slow["targets"]) == set(TARGETS)
    json.dumps(out)
    with pytest.raises(ValueError):
        summarize(last, first, run, 1.0, {})


def test_the_bench_study_is_a_valid_intersection_study() -> None:
    cfg = StudyConfig.parse(tomllib.loads(study_toml(35.0)))
    assert cfg.task == "intersection" and cfg.time_limit_s == 35.0
    assert cfg.demographics == () and cfg.practice.duration_s == 0
    assert [c.copilot for c in cfg.conditions] == ["none"]
    for copilot in ("state-based", "disco"):
        cfg = StudyConfig.parse(tomllib.loads(study_toml(35.0, copilot)))
        assert [c.copilot for c in cfg.conditions] == [copilot]
        if copilot == "disco":
            assert cfg.conditions[0].beta == 1.0  # plans run, the braking pad is what executes
    with pytest.raises(BenchError, match="--copilot"):
        study_toml(35.0, "autopilot")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_peak_memory_reads_the_process_tree() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(5)"])
    try:
        mem = PeakMemory(os.getpid())
        deadline = 50
        while child.pid not in mem.hwm_kib and deadline:
            mem.sample()
            deadline -= 1
        assert child.pid in mem.hwm_kib
        assert 10 < mem.peak_mb <= mem.hwm_sum_mb and mem.peak_rss_sum_kib > 0
    finally:
        child.kill()
        child.wait()


def test_bad_seconds_are_refused() -> None:
    with pytest.raises(BenchError, match="--seconds"):
        bench_web(0)
    with pytest.raises(BenchError, match="--seconds"):
        bench_web(1e9)


def test_disco_bench_web_end_to_end(needs_browser: None) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "bench", "web", "--seconds", "3", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    print({k: out[k] for k in sorted(KEYS - {"settings", "targets"})})
    assert KEYS <= set(out)
    assert out["input_hz"] > 0 and out["scene_updates_per_s"] > 0
    assert out["control_loop_hz"] > 0 and out["serve_peak_rss_mb"] > 0
    assert out["viewer_clients"] >= 1, "the browser's viewer was connected"
    assert out["settings"]["seconds"] == 3.0
    assert np.isfinite(out["control_loop_jitter_p99_ms"])
