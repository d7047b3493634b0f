"""A live trial's loop in its own process: input through shared memory, frames and ticks back,
abort, a missing copilot before anything starts, a dying child, the stored result."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select

from policies.realtime import raise_priority
from study.config import ConditionConfig
from study.corruption import CorruptionConfig
from study.db import open_database, transaction
from study.errors import CopilotUnavailableError
from study.models import Trial
from study.runner import (
    CopilotFrame,
    LiveInput,
    TickStats,
    TrialControl,
    TrialPlan,
    WallClock,
)
from study.session.flow import Flow
from study.session.trials import run_next_trial
from study.store import add_participant, create_study
from study.testing import quick_study
from study.trial_process import (
    REALTIME_PRIORITY,
    InputMirror,
    MirroredInput,
    TrialProcess,
    TrialProcessError,
    context,
)

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs a fork server")


def _plan(time_limit_s: float = 0.6, **kw: Any) -> TrialPlan:
    base: dict[str, Any] = dict(
        trial_id=None,
        task="intersection",
        goal="left",
        seed=5,
        condition=ConditionConfig(label="No Copilot"),
        corruption=CorruptionConfig.preset("none"),
        time_limit_s=time_limit_s,
        control_dt=0.1,
    )
    base.update(kw)
    return TrialPlan(**base)


def test_the_mirror_carries_the_newest_sample_and_the_link_state() -> None:
    source = LiveInput(2, stale_after_s=None)
    mirror = InputMirror(context(), 2)
    child = MirroredInput(mirror.array, 2)
    assert child.connected() and np.array_equal(child.latest(np.zeros(0)).action, [0.0, 0.0])
    source.push([0.25, -1.0], seq=7, t=1.5, keys=3)
    mirror.publish(source)
    s = child.latest(np.zeros(0))
    assert s.seq == 7 and s.t == 1.5 and s.keys == 3 and np.array_equal(s.action, [0.25, -1.0])
    source.disconnect()
    mirror.publish(source)
    assert not child.connected()


def test_a_trial_runs_in_the_child_with_the_parents_input() -> None:
    source = LiveInput(2, stale_after_s=None)
    source.push([0.0, 0.5], seq=1, t=0.0)
    proc = TrialProcess(_plan(), source, 2)
    assert proc.pid is not None and proc.pid != os.getpid()
    proc.wait_ready()
    frames: list[tuple[int, dict[str, Any]]] = []
    ticks = TickStats()
    result = proc.run(
        _plan(), TrialControl(), lambda f, o, e, info, c: frames.append((f, info)), ticks
    )
    assert result.status == "completed" and result.outcome == "timeout"
    assert result.frames.n == 6 and [f for f, _ in frames] == list(range(6))
    assert np.allclose(result.frames.raw, [[0.0, 0.5]] * 6)  # the parent's sample, every frame
    assert all("poses" in info for _, info in frames)  # the viewer's poses come with each frame
    assert len(ticks) == 6 and ticks.summary(0.1)["jitter_p99_ms"] < 100.0
    assert proc.priority.startswith(("SCHED_FIFO", "normal"))
    assert proc.planner == "none"  # No Copilot: no planner thread
    assert proc.stats.frames == 6 and proc.stats.hook_errors == 0


def test_a_disco_trial_runs_its_planner_just_below_the_sender() -> None:
    """The planner thread takes SCHED_FIFO (loop priority - 2) where the loop got it: at normal
    priority, preempted while holding the interpreter lock, it made the loop wait."""
    disco = ConditionConfig(label="DiSCo", copilot="disco")
    source = LiveInput(2, stale_after_s=None)
    source.push([0.0, 0.5], seq=1, t=0.0)
    proc = TrialProcess(_plan(condition=disco, time_limit_s=1.0), source, 2)
    proc.wait_ready()
    frames: list[CopilotFrame] = []
    result = proc.run(
        _plan(condition=disco, time_limit_s=1.0),
        TrialControl(),
        lambda f, o, e, info, c: frames.append(c),
    )
    assert result.status == "completed" and frames[-1].counters["plans_used"] >= 1
    want = f"SCHED_FIFO {proc.realtime_priority - 2}"
    if proc.priority.startswith("SCHED_FIFO"):
        assert proc.planner == want
    else:  # no permission for real-time scheduling: the planner says so too
        assert proc.planner.startswith("normal")


def test_the_parents_abort_stops_the_child_with_the_parents_reason() -> None:
    source = LiveInput(2, stale_after_s=None)
    proc = TrialProcess(_plan(time_limit_s=30.0), source, 2)
    proc.wait_ready()
    control = TrialControl()

    def on_frame(frame: int, *_: Any) -> None:
        if frame == 2:
            control.abort("experimenter: wrong participant")

    result = proc.run(_plan(time_limit_s=30.0), control, on_frame)
    assert result.status == "aborted" and result.abort_reason == "experimenter: wrong participant"
    assert 3 <= result.frames.n < 20


def test_a_hook_that_raises_is_counted_and_the_trial_goes_on() -> None:
    proc = TrialProcess(_plan(time_limit_s=0.3), LiveInput(2, stale_after_s=None), 2)
    proc.wait_ready()

    def bad_hook(*_: Any) -> None:
        raise RuntimeError("viewer gone")

    result = proc.run(_plan(time_limit_s=0.3), TrialControl(), bad_hook)
    assert result.status == "completed" and proc.stats.hook_errors == 3


def test_a_missing_checkpoint_fails_before_the_trial_starts() -> None:
    disco = ConditionConfig(label="DiSCo", copilot="disco", checkpoint="/nonexistent/d.pt")
    proc = TrialProcess(_plan(condition=disco), LiveInput(2), 2)
    with pytest.raises(CopilotUnavailableError, match="condition 'DiSCo'"):
        proc.wait_ready()


def test_a_child_that_dies_is_an_error_not_a_hang() -> None:
    proc = TrialProcess(_plan(time_limit_s=30.0), LiveInput(2, stale_after_s=None), 2)
    proc.wait_ready()
    assert proc.pid is not None
    killer = threading.Timer(0.5, os.kill, args=(proc.pid, 9))
    killer.start()
    t0 = time.monotonic()
    with pytest.raises(TrialProcessError, match="exited with code -9"):
        proc.run(_plan(time_limit_s=30.0), TrialControl())
    assert time.monotonic() - t0 < 10.0


def test_raise_priority_reports_what_the_thread_got() -> None:
    out: dict[str, Any] = {}

    reset_flag = getattr(os, "SCHED_RESET_ON_FORK", 0)

    def later() -> None:
        out["later"] = os.sched_getscheduler(0) & ~reset_flag

    def probe() -> None:
        out["got"] = raise_priority(10)
        out["policy"] = os.sched_getscheduler(0) & ~reset_flag
        t = threading.Thread(target=later)  # started by the real-time thread
        t.start()
        t.join()

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    if out["got"] == "SCHED_FIFO 10":
        assert out["policy"] == os.SCHED_FIFO
        assert out["later"] == os.SCHED_OTHER  # does not inherit the real-time policy
    else:
        assert out["got"].startswith("normal") and out["policy"] == os.SCHED_OTHER
    assert raise_priority(0) == "normal"


def test_run_next_trial_isolated_stores_the_trial(tmp_path: Path) -> None:
    engine = open_database(f"sqlite:///{tmp_path / 'study.db'}")
    study_id = create_study(engine, quick_study(corruption={"kind": "none"}, time_limit_s=0.5))
    cred = add_participant(engine, study_id)
    flow = Flow(engine)
    sid = flow.open_session(cred.participant_id).session_id
    flow.consent(sid, True)
    if flow.view(sid).state == "demographics":
        flow.submit_demographics(sid, {})
    flow.acknowledge_instructions(sid)
    source = LiveInput(2, stale_after_s=None)
    source.push([0.0, 1.0], seq=1, t=0.0)
    seen: list[TrialProcess] = []
    ticks = TickStats()
    result = run_next_trial(flow, sid, source, clock=WallClock(ticks), isolate=seen.append)
    assert len(seen) == 1 and result.status == "completed" and result.frames.n == 5
    assert len(ticks) == 5
    with transaction(engine) as db:
        trial = db.scalar(select(Trial).where(Trial.session_id == sid, Trial.status == "completed"))
        assert trial is not None and trial.outcome == "timeout"


def test_the_child_stops_when_the_parent_is_gone() -> None:
    proc = TrialProcess(_plan(time_limit_s=30.0), LiveInput(2, stale_after_s=None), 2)
    proc.wait_ready()
    proc._go.send((_plan(time_limit_s=30.0), 0))  # started ...
    proc._started = True
    time.sleep(1.0)  # ... frames pile up unread ...
    proc._go.close()  # ... and the parent's ends close, as when it dies
    proc._in.close()
    proc._proc.join(10)
    assert proc._proc.exitcode == 0


def test_ctrl_c_is_the_servers_and_sigterm_ends_the_trial_with_its_frames() -> None:
    proc = TrialProcess(_plan(time_limit_s=30.0), LiveInput(2, stale_after_s=None), 2)
    proc.wait_ready()
    assert proc.pid is not None
    pid = proc.pid
    sent: dict[str, int] = {}

    def signal_on_frames(frame: int, *_: object) -> None:
        # Signals keyed to the trial's own frames, not wall time, so a slow start cannot move
        # them: SIGINT after frame 3 (ignored by the child), SIGTERM after frame 8 (ends it).
        if frame >= 3 and "int" not in sent:
            sent["int"] = frame
            os.kill(pid, signal.SIGINT)
        if frame >= 8 and "term" not in sent:
            sent["term"] = frame
            os.kill(pid, signal.SIGTERM)

    result = proc.run(_plan(time_limit_s=30.0), TrialControl(), on_frame=signal_on_frames)
    assert result.status == "aborted" and result.abort_reason == "aborted"
    # SIGINT was ignored (the trial ran past it), SIGTERM stopped it within a second (the
    # parent sees frames a little after the child ran them).
    assert sent["term"] < result.frames.n <= sent["term"] + 10, (sent, result.frames.n)


def test_a_stale_mirror_reads_as_no_input() -> None:
    source = LiveInput(2, stale_after_s=None)
    source.push([1.0, 1.0], seq=1, t=0.0)
    mirror = InputMirror(context(), 2)
    child = MirroredInput(mirror.array, 2, max_age_s=0.05)
    mirror.publish(source)
    assert np.array_equal(child.latest(np.zeros(0)).action, [1.0, 1.0])
    time.sleep(0.1)  # the parent stopped refreshing
    assert np.array_equal(child.latest(np.zeros(0)).action, [0.0, 0.0])


def test_the_seqlock_never_hands_out_half_a_write() -> None:
    mirror = InputMirror(context(), 64)
    child = MirroredInput(mirror.array, 64)

    class Flip:
        seq = 0

        def latest(self, obs: Any) -> Any:
            from study.runner import InputSample

            self.seq += 1
            return InputSample(action=np.full(64, 1.0 if self.seq % 2 else -1.0), seq=self.seq)

        def connected(self) -> bool:
            return True

    flip, stop = Flip(), threading.Event()

    def write() -> None:
        while not stop.is_set():
            mirror.publish(flip)

    before = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    writer = threading.Thread(target=write)
    writer.start()
    try:
        # Count reads of published samples, not loop turns: on a loaded machine the writer
        # thread may not run for a while after start(), and reads before its first write
        # (or while it holds the block) hand back the previous sample, seq 0 at first.
        seen, distinct, deadline = 0, set(), time.monotonic() + 30.0
        while (seen < 3000 or len(distinct) < 50) and time.monotonic() < deadline:
            s = child.latest(np.zeros(0))
            if s.seq:
                seen += 1
                distinct.add(s.seq)
                assert np.all(s.action == (1.0 if s.seq % 2 else -1.0)), s.seq
    finally:
        stop.set()
        writer.join()
        sys.setswitchinterval(before)
    assert seen >= 3000 and len(distinct) >= 50  # the reads overlapped many writes


@pytest.mark.parametrize("priority", [0, REALTIME_PRIORITY])
def test_a_loop_clock_without_sched_fifo_shortens_its_processs_switch_interval(
    priority: int,
) -> None:
    from policies.realtime import SWITCH_INTERVAL_S
    from study.trial_process import RealtimeWallClock

    before = sys.getswitchinterval()
    out: dict[str, Any] = {}

    def loop() -> None:  # its own thread: the scheduling it gets ends with it
        clock = RealtimeWallClock(priority=priority)
        clock.wait_until(time.monotonic())
        out["obtained"], out["interval"] = clock.obtained, sys.getswitchinterval()

    try:
        t = threading.Thread(target=loop)
        t.start()
        t.join()
    finally:
        sys.setswitchinterval(before)
    if str(out["obtained"]).startswith("SCHED_FIFO"):  # as root: the loop runs first anyway
        assert out["interval"] == pytest.approx(before)
    else:  # 0 asks for none; without root it is refused
        assert out["interval"] == pytest.approx(SWITCH_INTERVAL_S) and out["interval"] < before
