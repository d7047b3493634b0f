"""The trial runner with scripted input: frame order, corruption, copilot, deadline, aborts."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from study.config import ConditionConfig
from study.corruption import CorruptionConfig, Corruptor
from study.errors import CopilotUnavailableError
from study.runner import (
    CopilotFrame,
    ScriptedInput,
    SurrogateInput,
    TrialControl,
    TrialPlan,
    VirtualClock,
    WallClock,
    make_copilot,
    make_trial_env,
    run_trial,
)
from study.testing import LineWorld
from study.trajectory import Frames

NONE = ConditionConfig(label="No Copilot")


def _plan(**kw: Any) -> TrialPlan:
    base: dict[str, Any] = dict(
        trial_id=None,
        task="intersection",
        goal="right",
        seed=123,
        condition=NONE,
        corruption=CorruptionConfig.preset("none"),
        time_limit_s=10.0,
        control_dt=0.1,
    )
    base.update(kw)
    return TrialPlan(**base)


def _line(**kw: Any):
    return lambda task: LineWorld(**kw)


def test_scripted_input_reaches_the_goal_and_every_frame_is_recorded() -> None:
    result = run_trial(_plan(), ScriptedInput([[1.0, 0.0]]), env_factory=_line())
    assert result.status == "completed" and result.outcome == "success"
    f = result.frames
    assert f.n == 10 and result.metrics["time_s"] == pytest.approx(1.0)
    np.testing.assert_allclose(f.obs[:, 0], 0.1 * np.arange(10), atol=1e-12)
    np.testing.assert_array_equal(f.raw, f.corrupted)  # corruption "none"
    np.testing.assert_array_equal(f.corrupted, f.executed)  # No Copilot
    assert list(f.input_seq) == list(range(1, 11))
    np.testing.assert_allclose(f.t, 0.1 * np.arange(10))  # virtual clock, one period a frame
    assert not f.stutter.any()


def test_wrong_side_is_wrong() -> None:
    result = run_trial(_plan(goal="left"), ScriptedInput([[1.0, 0.0]]), env_factory=_line())
    assert result.outcome == "wrong" and result.metrics["reached_goal"] == "right"


def test_the_runner_corrupts_with_the_one_model_seeded_per_trial() -> None:
    paper = CorruptionConfig.preset("paper")
    script = np.tile([[0.3, -0.2], [0.1, 0.9], [-0.5, 0.4]], (10, 1))
    plan = _plan(corruption=paper)
    result = run_trial(plan, ScriptedInput(script), env_factory=_line(max_frames=30))
    f = result.frames
    assert result.outcome == "timeout" and f.n == 30
    np.testing.assert_array_equal(f.raw, script)
    expected = Corruptor(paper, 2, [plan.seeds.corruption])
    want = np.stack([np.clip(expected(r[None])[0], -1, 1) for r in script])
    np.testing.assert_array_equal(f.corrupted, want)
    assert (f.corrupted != f.raw).any(axis=1).mean() > 0.5
    np.testing.assert_array_equal(f.executed, f.corrupted)


def test_untrusted_input_is_sanitized() -> None:
    result = run_trial(_plan(), ScriptedInput([[np.nan, np.inf]]), env_factory=_line(max_frames=3))
    np.testing.assert_array_equal(result.frames.raw, [[0.0, 1.0]] * 3)


def test_server_side_deadline_cuts_the_trial() -> None:
    result = run_trial(_plan(time_limit_s=0.5), ScriptedInput([[0.0, 0.0]]), env_factory=_line())
    assert result.status == "completed" and result.outcome == "timeout"
    assert result.frames.n == 5 and result.metrics["time_s"] == pytest.approx(0.5)
    assert result.metrics["outcome"] == "timeout"


def test_abort_and_disconnect() -> None:
    control = TrialControl()

    def stop_after_three(frame: int, *_: Any) -> None:
        if frame == 2:
            control.abort("participant felt unwell")

    result = run_trial(
        _plan(),
        ScriptedInput([[0.1, 0.0]]),
        control=control,
        env_factory=_line(),
        on_frame=stop_after_three,
    )
    assert result.status == "aborted" and result.outcome is None
    assert result.abort_reason == "participant felt unwell" and result.frames.n == 3
    gone = run_trial(_plan(), ScriptedInput([[0.1, 0.0]], disconnect_at=4), env_factory=_line())
    assert gone.status == "aborted" and gone.abort_reason == "disconnect" and gone.frames.n == 4


class Doubler:
    """A copilot stub: executes twice the user's action; every other frame is a stutter."""

    def __init__(self) -> None:
        self.frames = 0
        self.first_obs: np.ndarray | None = None

    def reset(self, first_obs: np.ndarray) -> None:
        self.first_obs = first_obs

    def step(self, obs: np.ndarray, user: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        self.frames += 1
        return user * 2, {"latency_ms": 5.0, "stutter": self.frames % 2 == 0}


def test_the_executed_action_is_the_copilots() -> None:
    copilot = Doubler()
    result = run_trial(_plan(), ScriptedInput([[0.25, 0.1]]), copilot=copilot, env_factory=_line())
    f = result.frames
    assert copilot.first_obs is not None and copilot.frames == f.n == 20
    np.testing.assert_allclose(f.executed, 2 * f.corrupted)
    assert result.stutters == 10 and f.stutter.sum() == 10
    np.testing.assert_allclose(f.latency_ms, 5.0)


def test_the_frame_hook_gets_the_copilots_report() -> None:
    seen: list[CopilotFrame] = []
    run_trial(
        _plan(),
        ScriptedInput([[0.25, 0.1]]),
        copilot=Doubler(),
        env_factory=_line(),
        on_frame=lambda frame, obs, executed, info, copilot: seen.append(copilot),
    )
    assert len(seen) == 20 and [c.stutter for c in seen[:4]] == [False, True, False, True]
    assert all(c.latency_ms == 5.0 and c.counters == {} for c in seen)


def test_a_disco_trial_reports_latency_warmup_and_counters_per_frame(one_thread: None) -> None:
    disco = ConditionConfig(label="DiSCo", copilot="disco", gamma=0.3, rho=0.5, beta=0.0)
    seen: list[CopilotFrame] = []
    result = run_trial(
        _plan(condition=disco, time_limit_s=1.5),
        ScriptedInput([[0.0, 0.5]]),
        on_frame=lambda frame, obs, executed, info, copilot: seen.append(copilot),
    )
    assert len(seen) == result.frames.n == 15
    warm = [c for c in seen if c.warmup]
    assert warm and all(c.latency_ms is None for c in warm)  # before the first plan
    planned = [c for c in seen if not c.warmup and not c.stutter]
    assert planned and all(c.latency_ms > 0 and c.plan_frame is not None for c in planned)
    last = seen[-1].counters
    assert last["frames"] == 15 and last["warmup_frames"] == len(warm)
    assert last["stutters"] == result.stutters and last["plans_used"] >= 1
    assert not any(hasattr(c, "plan") for c in seen)  # the plan array is not passed on


def test_intersection_trials_are_reproducible_from_the_seed() -> None:
    plan = _plan(goal="left", corruption=CorruptionConfig.preset("paper"))
    runs = [run_trial(plan, SurrogateInput("intersection")) for _ in range(2)]
    a, b = (r.frames for r in runs)
    assert runs[0].metrics == runs[1].metrics and a.n == b.n > 5
    for name in ("raw", "corrupted", "executed", "obs"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    other = run_trial(_plan(goal="left", seed=124), SurrogateInput("intersection")).frames
    assert other.n != a.n or not np.array_equal(other.obs, a.obs)


def test_frames_survive_encoding() -> None:
    frames = run_trial(_plan(), ScriptedInput([[0.3, 0.0]]), env_factory=_line()).frames
    back = Frames.decode(frames.encode())
    for name in ("t", "input_seq", "input_t", "keys", "raw", "corrupted", "executed", "obs"):
        np.testing.assert_array_equal(getattr(back, name), getattr(frames, name))
    with pytest.raises(ValueError, match="unknown trajectory encoding"):
        Frames.decode(frames.encode(), "rows-v9")


def test_study_time_limit_reaches_the_environment() -> None:
    env = make_trial_env("intersection", 5.0)
    assert env.config.time_limit_s == 5.0
    assert make_trial_env("intersection", None).config.time_limit_s == 30.0


def test_missing_copilot_is_a_clear_error() -> None:
    disco = ConditionConfig(label="DiSCo", copilot="disco", checkpoint="/nonexistent/d.pt")
    with pytest.raises(CopilotUnavailableError, match="condition 'DiSCo'"):
        make_copilot(disco, "intersection", seed=0, clock="virtual")


def test_wall_clock_runs_to_the_frame_budget() -> None:
    result = run_trial(
        _plan(time_limit_s=0.3), ScriptedInput([[0.0, 0.0]]), clock=WallClock(), env_factory=_line()
    )
    assert result.outcome == "timeout" and 1 <= result.frames.n <= 3
    assert VirtualClock().kind == "virtual" and WallClock().kind == "wall"


def test_live_input_keeps_the_newest_sample_and_notices_a_dead_link() -> None:
    from study.runner import LiveInput

    clock = {"t": 0.0}
    live = LiveInput(2, stale_after_s=1.0, now=lambda: clock["t"])
    obs = np.zeros(2)
    assert live.latest(obs).seq == -1 and not live.latest(obs).action.any()
    assert live.push([0.5, np.nan], seq=3, t=10.0, keys=0b101)
    assert not live.push([0.9, 0.9], seq=2, t=9.0)  # late packet: dropped
    sample = live.latest(obs)
    assert (sample.seq, sample.keys) == (3, 5)
    np.testing.assert_array_equal(sample.action, [0.5, 0.0])
    clock["t"] = 0.9
    assert live.connected()
    clock["t"] = 1.5  # no sample for 1.5 s
    assert not live.connected()
    live.push([0.1, 0.1], seq=4, t=11.0)
    assert live.connected()
    live.disconnect()
    result = run_trial(_plan(), live, env_factory=_line())
    assert result.status == "aborted" and result.abort_reason == "disconnect"
