"""A live trial's control loop in its own process, at real-time priority where allowed.

Why: in the web server the loop thread shares one interpreter lock with uvicorn, the viser
servers and the websocket proxy, and on a small machine the participant's headless browser
competes for the cores. Measured on a small machine with the browser running: a 10 Hz
``time.sleep`` loop in a normal process (or at a negative nice) missed its period by far more
than one under ``SCHED_FIFO``, and a ``SCHED_FIFO`` thread *inside* the server still waited
for the lock (docs/history.md, "The live loop"; docs/performance.md, ``disco bench web``). So
the loop runs in a child process (its own interpreter lock) and, once the copilot's planner
thread and torch's worker pool exist at normal priority, raises its own thread to
``SCHED_FIFO`` (needs root, ``CAP_SYS_NICE`` or an rtprio limit; otherwise it stays at normal
priority with the kernel's shortest slice, :mod:`policies.short_slice`, and says so in
:attr:`TrialProcess.priority`).

The parent keeps everything else: the database, the session state machine, the input channel and
the viewer. The child gets the :class:`~study.runner.TrialPlan`, builds the copilot and the
environment, and runs :func:`study.runner.run_trial` with

* input from shared memory (:class:`InputMirror` in the parent publishes the parent's input
  source — its ``latest`` and ``connected`` — on every accepted sample and every
  :data:`PUBLISH_PERIOD_S`; :class:`MirroredInput` reads it in the child without a lock);
* each frame's ``(frame, obs, executed, info, copilot frame, tick, poses)`` sent back on a
  one-way pipe by a sender thread (just below the loop's priority), so the loop never waits on
  it; the parent calls the usual frame hook and records the tick. ``info["view_poses"]`` holds
  the frame's pose batches for the viewer (:class:`~sim.scene.ViewFrames`: the study's
  ``[view] update_hz`` per second, stamped with the time the frame was stepped);
* an abort flag the parent sets from the :class:`~study.runner.TrialControl`.

Children fork from a ``forkserver`` that has imported the simulator, torch and the copilots once,
so a trial's child does not import them again (it still loads a DiSCo checkpoint and warms
the planner up). A child that dies mid-trial is a :class:`TrialProcessError` (the trial is then
recorded as aborted with that error).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import queue
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

from policies.realtime import (
    freeze_heap,
    raise_loop_priority,
    raise_priority,
    shorten_switch_interval,
)
from sim.scene import ViewFrames, frame_poses
from study.errors import CopilotUnavailableError
from study.runner import (
    CopilotFrame,
    FrameCallback,
    InputSample,
    InputSource,
    TickRecorder,
    TickStats,
    TrialControl,
    TrialPlan,
    TrialResult,
    WallClock,
    make_copilot,
    make_live_env,
    run_trial,
)

log = logging.getLogger(__name__)

PUBLISH_PERIOD_S = 0.02  # input staleness and disconnects reach the child within this
READY_TIMEOUT_S = 60.0  # building the copilot (checkpoint load, warm-up) in the child
ABORT_GRACE_S = 3.0  # after an abort, how long the child may take to send its result
RUN_MARGIN_S = 30.0  # beyond the trial's time limit before a silent child is killed
STALE_MIRROR_S = 0.5  # a mirror not refreshed this long reads as zero input
REALTIME_PRIORITY = 10  # SCHED_FIFO priority of the loop thread (1–99; low is enough)
PRELOAD = [
    "numpy",
    "torch",
    "mujoco",
    "sim.tasks",
    "sim.panda",
    "policies.copilots",
    "study.runner",
    "study.trial_preload",  # the fused C library, loaded once for every trial process
]

_HEADER = 6  # version, seq, t, keys, connected, written at — then the action


class TrialProcessError(RuntimeError):
    """The trial's process failed: it died, or raised (the message names the error)."""


# --- input through shared memory ---------------------------------------------------------------


class InputMirror:
    """The parent's side: copies an input source's newest sample into shared memory.

    A seqlock (an even/odd version around each write) lets the child read without a lock that
    the parent could hold while descheduled. Writers are serialised by a thread lock (the source
    is read inside it, so an older sample never overwrites a newer one); each write stamps the
    time, so the child can tell a mirror the parent stopped refreshing.
    """

    def __init__(self, ctx: Any, dim: int) -> None:
        self.dim = int(dim)
        self.array = ctx.Array("d", _HEADER + self.dim, lock=False)
        self._lock = threading.Lock()
        self._version = 0

    def publish(self, source: InputSource) -> None:
        """Write ``source.latest`` and ``source.connected`` (never raises)."""
        with self._lock:
            try:
                sample = source.latest(np.zeros(0))
                connected = bool(source.connected())
                action = np.zeros(self.dim)
                given = np.asarray(sample.action, dtype=np.float64).reshape(-1)[: self.dim]
                action[: given.size] = given
            except Exception:
                log.exception("input mirror: reading the source failed")
                return
            a = self.array
            self._version += 1
            a[0] = self._version * 2 - 1  # odd: writing
            a[1], a[2], a[3] = float(sample.seq), float(sample.t), float(sample.keys)
            a[4], a[5] = float(connected), time.monotonic()
            a[_HEADER : _HEADER + self.dim] = action.tolist()
            a[0] = self._version * 2


class MirroredInput:
    """The child's side: an :class:`~study.runner.InputSource` over an :class:`InputMirror`.

    A mirror not refreshed for ``max_age_s`` (the parent stalled) reads as zero input.
    """

    def __init__(self, array: Any, dim: int, max_age_s: float = STALE_MIRROR_S) -> None:
        self.array = array
        self.dim = int(dim)
        self.max_age_s = float(max_age_s)
        self._last = (InputSample(action=np.zeros(self.dim)), True, 0.0)

    def _read(self) -> tuple[InputSample, bool, float]:
        a = self.array
        for _ in range(1000):
            v0 = a[0]
            if v0 % 2 == 1:
                continue
            values = a[:]
            if a[0] == v0:
                if v0 == 0:  # nothing published yet
                    return self._last
                sample = InputSample(
                    action=np.asarray(values[_HEADER:], dtype=np.float64),
                    seq=int(values[1]),
                    t=float(values[2]),
                    keys=int(values[3]),
                )
                self._last = (sample, bool(values[4]), float(values[5]))
                return self._last
        return self._last  # a writer kept the block busy: the previous sample stands

    def begin(self, plan: TrialPlan, obs: np.ndarray) -> None:
        """The parent began its source before starting the child."""

    def latest(self, obs: np.ndarray) -> InputSample:
        sample, _, stamp = self._read()
        if stamp and time.monotonic() - stamp > self.max_age_s:
            return InputSample(action=np.zeros(self.dim), seq=sample.seq, t=sample.t)
        return sample

    def connected(self) -> bool:
        return self._read()[1]


# --- the child -------------------------------------------------------------------------------


class _ForwardTicks:
    """Keeps the last tick for the frame message (the parent records it in its TickStats)."""

    def __init__(self) -> None:
        self.last: tuple[float, float] | None = None

    def record(self, scheduled: float, actual: float) -> None:
        self.last = (scheduled, actual)


class RealtimeWallClock(WallClock):
    """A wall clock whose first wait raises the calling thread to ``SCHED_FIFO`` (if allowed;
    else a short slice at normal priority: :func:`~policies.realtime.raise_loop_priority`, and
    the process's switch interval shortened: :func:`~policies.realtime.shorten_switch_interval`).

    The first wait comes after the copilot's reset, so the planner thread and torch's pool
    were started at normal priority; threads started later get normal priority too
    (``SCHED_RESET_ON_FORK``).
    """

    def __init__(
        self, ticks: TickRecorder | None = None, priority: int = REALTIME_PRIORITY
    ) -> None:
        super().__init__(ticks)
        self.priority = priority
        self.obtained: str | None = None

    def wait_until(self, t: float) -> None:
        if self.obtained is None:
            self.obtained = raise_loop_priority(self.priority)
            if not self.obtained.startswith("SCHED_FIFO"):
                # at normal priority, the sender or the planner holding the interpreter lock
                # when the loop wakes may have been preempted by other programs: have them
                # hand it over sooner (docs/architecture.md, "Real-time design")
                shorten_switch_interval()
        super().wait_until(t)


class _Outbox:
    """The child's sending side: a local queue and a sender thread, so a frame never waits on
    the pipe; a parent that is gone makes the send fail (the child holds no read end)."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.broken = False
        self.priority = 0  # set before the go: the sender raises itself to it at its next send
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._send, name="trial-outbox", daemon=True)
        self._thread.start()

    def _send(self) -> None:
        raised = False
        while True:
            msg = self._queue.get()
            if msg is None:
                return
            if self.priority > 0 and not raised:
                # Just below the loop: a sender preempted by other programs while it holds
                # the interpreter lock would make the loop wait for it.
                raise_priority(self.priority)
                raised = True
            if self.broken:
                continue
            try:
                self.conn.send(msg)
            except (OSError, ValueError):  # the parent is gone
                self.broken = True

    def put(self, msg: Any) -> None:
        self._queue.put(msg)

    def close(self, timeout: float = 10.0) -> None:
        """Send what is queued (at most ``timeout`` s), then close the pipe."""
        self._queue.put(None)
        self._thread.join(timeout)
        self.conn.close()


class _Stop:
    """SIGTERM in the child: end the trial at the next period (the result is still sent)."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum: int, frame: Any) -> None:
        self.requested = True


def _child(plan: TrialPlan, array: Any, dim: int, conn: Any, go: Any, abort: Any) -> None:
    """Build the copilot and environment, say ready, wait for the go, run, send the result."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the server's to handle
    stop = _Stop()
    signal.signal(signal.SIGTERM, stop)
    out = _Outbox(conn)
    try:
        try:
            copilot = make_copilot(
                plan.condition, plan.task, plan.seeds.copilot, "wall", plan.checkpoint_roots
            )
        except CopilotUnavailableError as exc:
            out.put(("unavailable", str(exc)))
            return
        env = make_live_env(plan)
        has_poses = hasattr(env, "poses")
        if has_poses:
            env.poses()  # builds and caches the scene now, not at frame 0
        # what the build made (the copilot's network, the simulator) is never garbage: keep a
        # full collection during the trial from walking it while holding the lock the loop needs
        freeze_heap()
        out.put(("ready", None))
        message = go.recv()
        if message is None:  # the parent called it off
            env.close()
            copilot_close = getattr(copilot, "close", None)
            if copilot_close is not None:
                copilot_close()
            return
        started, priority = message
        out.priority = max(priority - 1, 0)
        # the planner just below the sender: at normal priority, a planner preempted while it
        # held the interpreter lock made the loop wait (policies.realtime.WallClockScheduler)
        copilot.planner_priority = max(priority - 2, 0)
        ticks = _ForwardTicks()
        clock = RealtimeWallClock(ticks, priority)
        control = _FlagControl(abort, go, stop)

        def on_frame(
            frame: int, obs: Any, executed: Any, info: dict[str, Any], cframe: CopilotFrame
        ) -> None:
            poses = None
            if has_poses:
                batches = frame_poses(env)
                poses = batches[-1]
                view = ViewFrames(time.monotonic(), plan.control_dt / len(batches), batches)
                info = {**info, "view_poses": view}
            planner = copilot.planner_obtained
            msg = ("frame", frame, obs, executed, info, cframe, ticks.last, poses, clock.obtained)
            msg += (planner,)
            out.put(msg)

        source = MirroredInput(array, dim)
        result = run_trial(started, source, clock, copilot, control, lambda _t: env, on_frame)
        out.put(("result", result))
    except (EOFError, OSError) as exc:  # the parent went away before the go
        log.info("trial process: parent gone (%s)", exc)
    except BaseException as exc:
        out.put(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
    finally:
        out.close()


class _FlagControl(TrialControl):
    """The child's abort switch: the parent's flag (the reason stays with the parent), a
    SIGTERM, or the parent gone — it sends nothing after the go, so a readable go pipe means
    its end closed."""

    def __init__(self, flag: Any, go: Any, stop: _Stop) -> None:
        super().__init__()
        self._flag = flag
        self._go = go
        self._stop = stop

    @property
    def aborted(self) -> bool:
        if self._flag.is_set() or self._stop.requested:
            return True
        try:
            return bool(self._go.poll())
        except (OSError, EOFError):
            return True


# --- the parent ------------------------------------------------------------------------------

_ctx_lock = threading.Lock()
_ctx: Any = None


def available() -> bool:
    """Whether this platform can run trial processes (a ``forkserver``: Linux, macOS)."""
    return "forkserver" in mp.get_all_start_methods()


_extra_preload: list[str] = []


def _preload_list() -> list[str]:
    # last: freeze what the imports made, so that children share it (study.fork_freeze)
    return [*PRELOAD, *_extra_preload, "study.fork_freeze"]


def preload(*modules: str) -> None:
    """Have the fork server import ``modules`` too (for other processes forked from it, e.g.
    the app's viewer processes); effective only before the fork server starts."""
    with _ctx_lock:
        _extra_preload.extend(m for m in modules if m not in _extra_preload)
        if _ctx is not None:
            _ctx.set_forkserver_preload(_preload_list())


def context() -> Any:
    """The ``forkserver`` context, its server preloaded with the heavy imports (made once)."""
    global _ctx
    with _ctx_lock:
        if _ctx is None:
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(_preload_list())
            _ctx = ctx
        return _ctx


def warm_up() -> None:
    """Start the fork server now (a few seconds of imports) rather than at the first trial."""
    proc = context().Process(target=int, daemon=True)
    proc.start()
    proc.join(30)


@dataclass
class FrameHookStats:
    """What the parent saw of the child's frames."""

    frames: int = 0
    hook_errors: int = 0


class TrialProcess:
    """One trial in a child process: construct it, :meth:`wait_ready`, then :meth:`run` (or
    :meth:`cancel`).

    ``source`` stays in the parent (its ``begin`` is called here); ``publish`` is what the
    parent's input channel should call on every accepted sample (between calls, :meth:`run`
    republishes every :data:`PUBLISH_PERIOD_S` so staleness and disconnects get through).
    ``realtime_priority`` (set before :meth:`run`) is the ``SCHED_FIFO`` priority the loop
    thread asks for; 0 keeps normal scheduling. Messages come on a one-way pipe whose only
    writer is the child, so a child that dies, even mid-message, is an end of file here.
    """

    def __init__(self, plan: TrialPlan, source: InputSource, dim: int) -> None:
        ctx = context()
        self.plan = plan
        self.source = source
        self.mirror = InputMirror(ctx, dim)
        self.priority = "not started"  # what the loop thread got (reported by the child)
        # what the copilot's planner thread got: "none" without one (no DiSCo), else as above
        self.planner = "none"
        self.realtime_priority = REALTIME_PRIORITY  # what it asks for (0: normal scheduling)
        self.stats = FrameHookStats()
        self._in, child_out = ctx.Pipe(duplex=False)
        child_go, self._go = ctx.Pipe(duplex=False)
        self._abort = ctx.Event()
        self._proc = ctx.Process(
            target=_child,
            args=(plan, self.mirror.array, dim, child_out, child_go, self._abort),
            name=f"trial-{plan.trial_id or 'next'}",
            daemon=True,
        )
        self._proc.start()
        self._pid = self._proc.pid  # kept: the process object is closed after the trial
        child_out.close()  # the child is the only writer: its death is EOF here
        child_go.close()
        self._started = False
        self._closed = False

    @property
    def pid(self) -> int | None:
        return self._pid

    def publish(self) -> None:
        """Copy the source's newest sample to the child (cheap; any thread)."""
        self.mirror.publish(self.source)

    def _get(self, timeout: float) -> Any:
        """The child's next message, None after ``timeout``; its death raises."""
        try:
            if not self._in.poll(timeout):
                return None
            return self._in.recv()
        except (EOFError, OSError):
            self._proc.join(2)
            code = self._proc.exitcode
            raise TrialProcessError(f"the trial process exited with code {code}") from None

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> None:
        """Block until the child has its copilot and environment; raises
        :class:`CopilotUnavailableError` (nothing was started) or :class:`TrialProcessError`."""
        deadline = time.monotonic() + timeout
        try:
            while time.monotonic() < deadline:
                msg = self._get(0.2)
                if msg is None:
                    continue
                if msg[0] == "ready":
                    return
                if msg[0] == "unavailable":
                    raise CopilotUnavailableError(msg[1])
                self._child_error(msg)
            raise TrialProcessError(f"the trial process was not ready within {timeout:g} s")
        except BaseException:
            self.cancel()
            raise

    def _child_error(self, msg: tuple) -> None:
        if len(msg) > 2:
            log.error("trial process of trial %s failed:\n%s", self.plan.trial_id, msg[2])
        raise TrialProcessError(msg[1])

    def cancel(self) -> None:
        """Call the trial off before :meth:`run` (the child exits); idempotent."""
        if not self._started:
            try:
                self._go.send(None)
            except (OSError, ValueError):
                pass
        self._abort.set()
        self._end(5.0)

    def _end(self, grace_s: float) -> None:
        """Wait for the child to exit (kill it after ``grace_s``), then free the pipes."""
        if self._closed:
            return
        self._proc.join(grace_s)
        if self._proc.is_alive():
            log.warning("trial process %s did not exit; killing it", self._proc.pid)
            self._proc.kill()
            self._proc.join(5)
        for conn in (self._in, self._go):
            conn.close()
        self._proc.close()
        self._closed = True

    def run(
        self,
        plan: TrialPlan,
        control: TrialControl,
        on_frame: FrameCallback | None = None,
        ticks: TickStats | None = None,
    ) -> TrialResult:
        """Run ``plan`` (the started one, with its trial id) to its end; returns the result.

        Frames reach ``on_frame`` with ``info["poses"]`` set to the environment's poses (when it
        has them) and ``info["view_poses"]`` to the frame's :class:`~sim.scene.ViewFrames`; a
        hook that raises is counted and does not stop the trial. A child that sends nothing for
        :data:`ABORT_GRACE_S` after an abort, or runs :data:`RUN_MARGIN_S` past the trial's time
        limit, is killed (:class:`TrialProcessError`).
        """
        try:
            self.source.begin(plan, np.zeros(0))
            self.publish()
            self._started = True
            self._go.send((plan, int(self.realtime_priority)))
            deadline = time.monotonic() + plan.time_limit_s + RUN_MARGIN_S
            aborted_at: float | None = None
            while True:
                now = time.monotonic()
                if control.aborted and aborted_at is None:
                    self._abort.set()
                    aborted_at = now
                if now > deadline or (aborted_at is not None and now - aborted_at > ABORT_GRACE_S):
                    why = "after the abort" if aborted_at is not None else "past its time limit"
                    raise TrialProcessError(f"the trial process did not finish {why}")
                msg = self._get(PUBLISH_PERIOD_S)
                self.publish()
                if msg is None:
                    continue
                kind = msg[0]
                if kind == "frame":
                    self._frame(msg, on_frame, ticks)
                    if aborted_at is not None:
                        aborted_at = time.monotonic()  # still alive and sending
                elif kind == "result":
                    result: TrialResult = msg[1]
                    if result.status == "aborted" and result.abort_reason == "aborted":
                        result.abort_reason = control.reason or "aborted"
                    return result
                else:
                    self._child_error(msg)
        finally:
            self._abort.set()  # a child still running (the parent failed) stops at once
            self._end(5.0)

    def _frame(self, msg: tuple, on_frame: FrameCallback | None, ticks: TickStats | None) -> None:
        _, frame, obs, executed, info, cframe, tick, poses, priority, planner = msg
        self.priority = priority or self.priority
        self.planner = planner or self.planner
        self.stats.frames += 1
        if ticks is not None and tick is not None:
            ticks.record(*tick)
        if on_frame is None:
            return
        if poses is not None:
            info = {**info, "poses": poses}
        try:
            on_frame(frame, obs, executed, info, cframe)
        except Exception:
            self.stats.hook_errors += 1
            if self.stats.hook_errors == 1:
                log.exception("frame hook failed (trial %s)", self.plan.trial_id)
