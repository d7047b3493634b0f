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
    "scene_update_gap_p50_ms",
    "scene_update_gap_p95_ms",
    "viewer_batches_applied_per_s",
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
    seen = {"scene_updates_per_s": 31.5, "scene_update_gap_p50_ms": 33.0}
    out = summarize(first, last, run, 512.0, {"seconds": 2.0}, viewer_clients=1, delivered=seen)
    assert KEYS <= set(out)
    assert out["input_hz"] == 100.0 and out["viewer_batches_applied_per_s"] == 10.0
    assert out["scene_updates_per_s"] == 31.5 and out["scene_update_gap_p50_ms"] == 33.0
    assert out["control_loop_hz"] == 10.0 and out["measured_s"] == 2.0
    assert out["meets_targets"] == {
        "input_hz": True,
        "scene_updates_per_s": True,
        "control_loop_jitter_p99_ms": True,
        "serve_peak_rss_mb": True,
    }
    slow = summarize(first, Sample(12.0, 150, 9, 20), {"ticks": {}}, 2048.0, {})
    assert not any(slow["meets_targets"].values())
    assert slow["scene_updates_per_s"] is None  # the browser's count is missing: not met
    ten = summarize(first, last, run, 512.0, {}, delivered={"scene_updates_per_s": 10.0})
    assert not ten["meets_targets"]["scene_updates_per_s"]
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
    arm = StudyConfig.parse(tomllib.loads(study_toml(35.0, "none", "drawers")))
    assert arm.task == "drawers" and arm.view.update_hz >= TARGETS["scene_updates_per_s"]
    with pytest.raises(BenchError, match="--task"):
        study_toml(35.0, "none", "juggling")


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
    assert out["viewer_batches_applied_per_s"] > 0 and out["view_decode_errors"] == 0
    assert out["control_loop_hz"] > 0 and out["serve_peak_rss_mb"] > 0
    assert out["viewer_clients"] >= 1, "the browser's viewer was connected"
    assert out["settings"]["seconds"] == 3.0
    assert np.isfinite(out["control_loop_jitter_p99_ms"])


# ----------------------------------------------------------------------------- --participants N
def test_tick_stats_summarise_the_newest_periods_only() -> None:
    ticks = TickStats()
    for i in range(40):
        late = 0.004 if i == 5 else 0.0  # one late start, early in the trial
        ticks.record(i * 0.1, i * 0.1 + late)
    whole, window = ticks.summary(0.1), ticks.summary(0.1, last=20)
    assert whole["n"] == 40 and whole["jitter_max_ms"] == pytest.approx(4.0, abs=1e-6)
    assert window["n"] == 20 and window["jitter_max_ms"] == pytest.approx(0.0, abs=1e-6)
    assert ticks.summary(0.1, last=1000)["n"] == 40
    with pytest.raises(ValueError):
        ticks.summary(0.1, last=0)


def test_the_creep_pad_moves_the_car_every_frame_in_its_lane_to_the_time_limit() -> None:
    """Braked, a car stops and viser sends no pose; the pad's car must move every control
    period by more than viser's tolerance (np.allclose) and time out, never crash or exit —
    with its view's heading and speed a second late, and after a gap in the input."""
    from app.bench_clients import NORTH, CreepPad, _wrap, yaw_of
    from app.input.channel import InputSample
    from app.input.mapping import car_action
    from study.runner import make_trial_env

    limit, lag, gap = 200.0, 10, range(1000, 1010)  # frames
    pad = CreepPad.for_trial(limit)
    for seed in (0, 1):
        env = make_trial_env("intersection", limit)
        obs, _ = env.reset(seed=seed, options={"goal": "left"})
        seen, last, still, info = [], env.poses()["car"], [], {}
        for i in range(int(limit / 0.1)):
            seen.append((env.poses()["car"][1], float(obs[4])))  # heading, speed
            quat, speed = seen[max(0, i - lag)]
            axes, buttons = pad.state(i * 0.1, _wrap(yaw_of(quat) - NORTH), speed)
            sample = InputSample(i, 0.0, tuple(axes), tuple(map(float, buttons)), "gamepad", 0.0)
            action = np.zeros(2) if i in gap else car_action(sample)
            obs, _, done, _, info = env.step(action)
            pose = env.poses()["car"]
            if (
                i * 0.1 > pad.settle_s
                and np.allclose(pose[0], last[0])
                and np.allclose(pose[1], last[1])
            ):
                still.append(i)
            last = pose
            if done:
                break
        env.close()
        assert info.get("outcome") == "timeout", (seed, i, info)
        assert still and all(gap[0] <= i < gap[-1] + 30 for i in still), (seed, still)
    # a view that shows nothing for long: the pad stops speeding up (holds against the drag)
    _, blind = pad.state(100.0, 0.0, 0.0, unseen_s=60.0)
    _, seeing = pad.state(100.0, 0.0, 0.0, unseen_s=0.5)
    assert blind[7] == pad.hold_throttle < seeing[7]
    with pytest.raises(ValueError, match="too long"):
        CreepPad.for_trial(1e5)


def test_a_session_object_has_window_rates_and_its_misses() -> None:
    from app.bench_load import TARGETS, session_summary, summarize_load

    def row(t: int, jitter: float, stutters: int) -> dict:
        run = {"frames": 10 * t, "late_frames": 0, "loop": {"where": "process", "pid": 7}}
        run["copilot_stats"] = {"stutters": stutters, "warmup_frames": 0}
        run["ticks"] = {"n": 10 * t, "jitter_p99_ms": jitter}
        return {
            "participant": "P001",
            "input_received": 100 * t,
            "viewer_updates": 10 * t,
            "run": run,
        }

    first, last = row(5, 0.1, 0), row(15, 0.3, 0)
    ok = session_summary(first, last, 10.0, delivered=(99, 150.0), inputs_sent=1000)
    assert ok["input_hz"] == 100.0 and ok["scene_updates_pushed_per_s"] == 10.0
    assert ok["scene_updates_per_s"] == 9.9  # one update short of 100: still one per period
    assert ok["control_loop_hz"] == 10.0 and ok["stutters"] == 0 and ok["meets_targets"]
    # a window of 20.01 s holds at least 200 pushes; one fewer delivered (a delivery delay grown
    # by a period) still counts, two fewer does not
    edge = session_summary(first, last, 10.0, delivered=(199, 150.0), client_window_s=20.01)
    assert "scene_updates_per_s" not in edge["misses"] and edge["scene_updates_per_s"] == 9.95
    short = session_summary(first, last, 10.0, delivered=(198, 150.0), client_window_s=20.01)
    assert short["misses"] == ["scene_updates_per_s"]
    bad = session_summary(first, row(15, 2.5, 3), 10.0, delivered=(50, 900.0))
    assert set(bad["misses"]) == {"control_loop_jitter_p99_ms", "stutters", "scene_updates_per_s"}
    out = summarize_load([ok, bad], 1000.0, 8, 8)
    assert out["meets_targets"]["live_sessions"] and out["meets_targets"]["input_hz"]
    assert not out["meets_targets"]["stutters"] and not out["meets_targets"]["all"]
    assert out["worst"]["control_loop_jitter_p99_ms"] == 2.5
    assert set(out["targets"]) == set(TARGETS)


def test_bad_participant_counts_are_refused() -> None:
    from app.bench_load import bench_load

    for n in (0, 1000):
        with pytest.raises(BenchError, match="--participants"):
            bench_load(n)


def test_disco_bench_web_participants_end_to_end() -> None:
    """Two protocol-level participants through a real server: both sessions get input and
    scene updates at their viewer clients, and the JSON has the load run's shape."""
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "app.cli",
            "bench",
            "web",
            "--participants",
            "2",
            "--seconds",
            "3",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=480,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert out["participants"] == 2 and len(out["sessions"]) == 2 and out["serve_pss_mb"] > 0
    assert {"cpu", "admission", "targets", "meets_targets", "settings"} <= set(out)
    for s in out["sessions"]:
        print({k: s[k] for k in ("input_hz", "scene_updates_per_s", "control_loop_jitter_p99_ms")})
        assert s["client"] == "protocol" and s["input_hz"] > 0 and s["input_sent_hz"] > 0
        assert s["scene_updates_per_s"] > 0 and s["view_decode_errors"] == 0
        assert s["stutters"] == 0 and np.isfinite(s["control_loop_jitter_p99_ms"])
        assert s["scheduling"]["where"] == "process"
        # the window's jitter is over the window's periods, not the whole trial's
        assert s["control_periods"] < s["trial_control_periods"]
    assert out["admission"]["max_live"] == 2 and out["admission"]["waiting"] == 0  # all live
    roles = {p["role"] for p in out["cpu"]["processes"]}
    assert {"server", "trial"} <= roles
    trials = [p for p in out["cpu"]["processes"] if p["role"] == "trial"]
    assert {p["participant"] for p in trials} == {s["participant"] for s in out["sessions"]}


def test_a_browser_participant_beside_protocol_ones_is_measured_for_the_whole_window(
    needs_browser: None,
) -> None:
    """With ``--browser`` participant 1 is a real Chromium, whose trial the benchmark reads
    only from the admin list every few seconds: between those reads it still counts as live,
    so the window runs its full length with both sessions in it."""
    seconds = 6.0
    cmd = [sys.executable, "-m", "app.cli", "bench", "web", "--participants", "2", "--browser"]
    cmd += ["--seconds", str(seconds), "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=480)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert sorted(s["client"] for s in out["sessions"]) == ["chromium", "protocol"]
    assert out["live_sessions"] == 2
    assert out["measured_s"] >= seconds - 0.5


def test_the_view_counter_counts_pose_messages_of_the_bodies_only() -> None:
    """What the browser's view receives, decoded as viser's wire format (the real encoder):
    a message with a body's pose counts, a camera move or the depth cue alone does not."""
    import msgspec
    import zstandard

    from app.bench_view import ViewCounter

    stamp = [100.0]

    def wire(*messages: dict) -> bytes:
        inner = msgspec.msgpack.encode({"messages": list(messages), "timestampSec": stamp[0]})
        stamp[0] += 0.025
        packed = zstandard.ZstdCompressor(level=1).compress(inner)
        return len(inner).to_bytes(8, "little") + len(packed).to_bytes(8, "little") + packed

    car = {"type": "SetPositionMessage", "name": "/disco/car", "position": [1.0, 2.0, 0.0]}
    cue = {"type": "SetPositionMessage", "name": "/disco_cue/disc", "position": [0, 0, 0]}
    cam = {"type": "SetCameraPositionMessage", "position": [0, 0, 5]}
    counter = ViewCounter()
    for payload in (wire(car, cam), wire(cue), wire(cam), "ack", b"short", wire(car)):
        counter._on_frame(payload)
    assert len(counter.times) == 2 and counter.decode_errors == 1 and counter.messages == 5
    assert counter.car_track[-1][1:] == (1.0, 2.0)
    t0, t1 = counter.times[0] - 0.5, counter.times[-1] + 0.5
    w = counter.window(t0, t1)
    assert w["scene_updates"] == 2 and w["scene_updates_per_s"] == round(2 / (t1 - t0), 2)
    assert w["scene_update_gap_p50_ms"] == pytest.approx(75.0)  # viser's send stamps
    with pytest.raises(ValueError):
        counter.window(t1, t0)
