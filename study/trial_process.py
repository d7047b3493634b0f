"""A live trial's control loop in its own process, at real-time priority where allowed.

Why: in the web server the loop thread shares one interpreter lock with uvicorn, the viser
servers and the websocket proxy, and on a small machine the participant's headless browser
competes for the cores. Measured on our 2-core machine with the browser running, a 10 Hz
``time.sleep`` loop missed its period by up to 98 ms at p99 in a normal process, 74 ms at nice
-10 and 0.08 ms under ``SCHED_FIFO``; a ``SCHED_FIFO`` thread *inside* the server still waited up
to 22 ms for the lock. So the loop runs in a child process (its own interpreter lock) and, once
the copilot's planner thread and torch's worker pool exist at normal priority, raises its own
thread to ``SCHED_FIFO`` (needs root or ``CAP_SYS_NICE``; otherwise it stays at normal
priority and says so in :attr:`TrialProcess.priority`).

The parent keeps everything else: the database, the session state machine, the input channel and
the viewer. The child gets the :class:`~study.runner.TrialPlan`, builds the copilot and the
environment, and runs :func:`study.runner.run_trial` with

* input from shared memory (:class:`InputMirror` in the parent publishes the parent's input
  source — its ``latest`` and ``connected`` — on every accepted sample and every
  :data:`PUBLISH_PERIOD_S`; :class:`MirroredInput` reads it in the child without a lock);
* each frame's ``(frame, obs, executed, info, copilot frame, tick, poses)`` sent back on a queue
  that never blocks the loop, where the parent calls the usual frame hook and records the tick;
* an abort flag the parent sets from the :class:`~study.runner.TrialControl`.

Children fork from a ``forkserver`` that has imported the simulator, torch and the copilots once,
so a trial starts in well under a second. A child that dies mid-trial is a
:class:`TrialProcessError` (the trial is then recorded as aborted with that error).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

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
    make_trial_env,
    run_trial,
)

log = logging.getLogger(__name__)

PUBLISH_PERIOD_S = 0.02  # input staleness and disconnects reach the child within this
READY_TIMEOUT_S = 60.0  # building the copilot (checkpoint load, warm-up) in the child
REALTIME_PRIORITY = 10  # SCHED_FIFO priority of the loop thread (1–99; low is enough)
PRELOAD = ["numpy", "torch", "mujoco", "sim.tasks", "policies.copilots", "study.runner"]

_HEADER = 5  # version, seq, t, keys, connected — then the action


class TrialProcessError(RuntimeError):
    """The trial's process failed: it died, or raised (the message names the error)."""


# --- input through shared memory ---------------------------------------------------------------


class InputMirror:
    """The parent's side: copies an input source's newest sample into shared memory.

    A seqlock (an even/odd version around each write) lets the child read without a lock that
    the parent could hold while descheduled. Writers are serialised by a thread lock.
    """

    def __init__(self, ctx: Any, dim: int) -> None:
        self.dim = int(dim)
        self.array = ctx.Array("d", _HEADER + self.dim, lock=False)
        self._lock = threading.Lock()
        self._version = 0

    def publish(self, source: InputSource) -> None:
        """Write ``source.latest`` and ``source.connected`` (never raises)."""
        try:
            sample = source.latest(np.zeros(0))
            connected = bool(source.connected())
            action = np.asarray(sample.action, dtype=np.float64).reshape(-1)[: self.dim]
        except Exception:
            log.exception("input mirror: reading the source failed")
            return
        with self._lock:
            a = self.array
            self._version += 1
            a[0] = self._version * 2 - 1  # odd: writing
            a[1], a[2], a[3] = float(sample.seq), float(sample.t), float(sample.keys)
            a[4] = float(connected)
            a[_HEADER : _HEADER + action.size] = action.tolist()
            a[0] = self._version * 2


class MirroredInput:
    """The child's side: an :class:`~study.runner.InputSource` over an :class:`InputMirror`."""

    def __init__(self, array: Any, dim: int) -> None:
        self.array = array
        self.dim = int(dim)
        self._last = (InputSample(action=np.zeros(self.dim)), True)

    def _read(self) -> tuple[InputSample, bool]:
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
                self._last = (sample, bool(values[4]))
                return self._last
        return self._last  # a writer kept the block busy: the previous sample stands

    def begin(self, plan: TrialPlan, obs: np.ndarray) -> None:
        """The parent began its source before starting the child."""

    def latest(self, obs: np.ndarray) -> InputSample:
        return self._read()[0]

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
    """A wall clock whose first wait raises the calling thread to ``SCHED_FIFO`` (if allowed).

    The first wait comes after the copilot's reset, so the planner thread and torch's pool
    were started at normal priority and do not inherit the real-time policy.
    """

    def __init__(
        self, ticks: TickRecorder | None = None, priority: int = REALTIME_PRIORITY
    ) -> None:
        super().__init__(ticks)
        self.priority = priority
        self.obtained: str | None = None

    def wait_until(self, t: float) -> None:
        if self.obtained is None:
            self.obtained = raise_priority(self.priority)
        super().wait_until(t)


def raise_priority(priority: int) -> str:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority``; returns what it got."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return "normal"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (PermissionError, OSError):
        return "normal (no permission for SCHED_FIFO)"


def _child(
    plan: TrialPlan,
    array: Any,
    dim: int,
    out: Any,
    go: Any,
    abort: Any,
) -> None:
    """Build the copilot and environment, say ready, wait for the go, run, send the result."""
    try:
        try:
            copilot = make_copilot(plan.condition, plan.task, plan.seeds.copilot, "wall")
        except CopilotUnavailableError as exc:
            out.put(("unavailable", str(exc)))
            return
        env = make_trial_env(plan.task, plan.time_limit_s)
        out.put(("ready", None))
        message = go.recv()
        if message is None:  # the parent called it off
            env.close()
            copilot_close = getattr(copilot, "close", None)
            if copilot_close is not None:
                copilot_close()
            return
        started, priority = message
        ticks = _ForwardTicks()
        clock = RealtimeWallClock(ticks, priority)
        control = _FlagControl(abort, go)
        has_poses = hasattr(env, "poses")

        def on_frame(
            frame: int, obs: Any, executed: Any, info: dict[str, Any], cframe: CopilotFrame
        ) -> None:
            poses = env.poses() if has_poses else None
            msg = ("frame", frame, obs, executed, info, cframe, ticks.last, poses, clock.obtained)
            out.put(msg)

        source = MirroredInput(array, dim)
        result = run_trial(started, source, clock, copilot, control, lambda _t: env, on_frame)
        out.put(("result", result))
    except BaseException as exc:
        out.put(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
    finally:
        out.close()
        out.join_thread()


class _FlagControl(TrialControl):
    """The child's abort switch: the parent's flag (the reason stays with the parent), or the
    parent gone — it sends nothing after the go, so a readable go pipe means its end closed."""

    def __init__(self, flag: Any, go: Any) -> None:
        super().__init__()
        self._flag = flag
        self._go = go

    @property
    def aborted(self) -> bool:
        if self._flag.is_set():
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


def context() -> Any:
    """The ``forkserver`` context, its server preloaded with the heavy imports (made once)."""
    global _ctx
    with _ctx_lock:
        if _ctx is None:
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(PRELOAD)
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
    """One trial in a child process: :meth:`start` it, :meth:`wait_ready`, then :meth:`run`.

    ``source`` stays in the parent (its ``begin`` is called here); ``publish`` is what the
    parent's input channel should call on every accepted sample (between calls, :meth:`run`
    republishes every :data:`PUBLISH_PERIOD_S` so staleness and disconnects get through).
    ``realtime_priority`` (set before :meth:`run`) is the ``SCHED_FIFO`` priority the loop
    thread asks for; 0 keeps normal scheduling.
    """

    def __init__(self, plan: TrialPlan, source: InputSource, dim: int) -> None:
        ctx = context()
        self.plan = plan
        self.source = source
        self.mirror = InputMirror(ctx, dim)
        self.priority = "not started"  # what the loop thread got (reported by the child)
        self.realtime_priority = REALTIME_PRIORITY  # what it asks for (0: normal scheduling)
        self.stats = FrameHookStats()
        self._out = ctx.Queue()
        self._go_recv, self._go = ctx.Pipe(duplex=False)
        self._abort = ctx.Event()
        self._proc = ctx.Process(
            target=_child,
            args=(plan, self.mirror.array, dim, self._out, self._go_recv, self._abort),
            name=f"trial-{plan.trial_id or 'next'}",
            daemon=True,
        )
        self._proc.start()
        self._go_recv.close()
        self._started = False

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def publish(self) -> None:
        """Copy the source's newest sample to the child (cheap; any thread)."""
        self.mirror.publish(self.source)

    def _get(self, timeout: float) -> Any:
        try:
            return self._out.get(timeout=timeout)
        except queue.Empty:
            if not self._proc.is_alive():
                try:  # the last message may have arrived just before the exit
                    return self._out.get(timeout=0.5)
                except queue.Empty:
                    raise TrialProcessError(
                        f"the trial process exited with code {self._proc.exitcode}"
                    ) from None
            return None

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> None:
        """Block until the child has its copilot and environment; raises
        :class:`CopilotUnavailableError` (nothing was started) or :class:`TrialProcessError`."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self._get(0.2)
            if msg is None:
                continue
            if msg[0] == "ready":
                return
            self.cancel()
            if msg[0] == "unavailable":
                raise CopilotUnavailableError(msg[1])
            raise TrialProcessError(msg[1])
        self.cancel()
        raise TrialProcessError(f"the trial process was not ready within {timeout:g} s")

    def cancel(self) -> None:
        """Call the trial off before :meth:`run` (the child exits)."""
        if not self._started:
            try:
                self._go.send(None)
            except (OSError, ValueError):
                pass
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)

    def run(
        self,
        plan: TrialPlan,
        control: TrialControl,
        on_frame: FrameCallback | None = None,
        ticks: TickStats | None = None,
    ) -> TrialResult:
        """Run ``plan`` (the started one, with its trial id) to its end; returns the result.

        Frames reach ``on_frame`` with ``info["poses"]`` set to the environment's poses (when it
        has them); a hook that raises is counted and does not stop the trial.
        """
        self.source.begin(plan, np.zeros(0))
        self.publish()
        self._started = True
        self._go.send((plan, int(self.realtime_priority)))
        try:
            while True:
                if control.aborted and not self._abort.is_set():
                    self._abort.set()
                msg = self._get(PUBLISH_PERIOD_S)
                self.publish()
                if msg is None:
                    continue
                kind = msg[0]
                if kind == "frame":
                    self._frame(msg, on_frame, ticks)
                elif kind == "result":
                    result: TrialResult = msg[1]
                    if result.status == "aborted" and result.abort_reason == "aborted":
                        result.abort_reason = control.reason or "aborted"
                    return result
                else:
                    raise TrialProcessError(msg[1])
        finally:
            self._proc.join(5)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(5)

    def _frame(self, msg: tuple, on_frame: FrameCallback | None, ticks: TickStats | None) -> None:
        _, frame, obs, executed, info, cframe, tick, poses, priority = msg
        self.priority = priority or self.priority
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
