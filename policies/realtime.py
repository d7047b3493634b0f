"""The real-time plan scheduler: inference off the control thread, and a virtual clock.

The control loop (a copilot's ``step``) *submits* a plan request at some frames and *polls* for
finished plans every frame; neither call ever waits for inference.

- :class:`WallClockScheduler` runs the planner on one worker thread. It holds at most one
  pending request: a request submitted while another is still waiting replaces it (the stale one
  is counted as dropped), so the worker always starts on the freshest observations. A finished
  plan becomes usable at the first poll after it finishes.
- :class:`VirtualClockScheduler` is for headless evaluation: the plan is computed at once, on the
  calling thread, but is only released at frame ``request.frame + delay`` — so results do not
  depend on machine speed and are reproducible.

Plans are indexed by the absolute frame they were requested at; the copilot decides which row
of which plan plays at each frame (:mod:`policies.copilots`).
"""

from __future__ import annotations

import gc
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from policies.short_slice import describe_slice, request_short_slice

if TYPE_CHECKING:  # annotations only: the web server imports this module (raise_priority)
    import torch  # without loading torch, which its trial processes use and it does not


class SchedulerError(RuntimeError):
    """The planner failed on the worker thread, or the scheduler was used after close()."""


@dataclass
class PlanRequest:
    """What a plan needs: the frame it was requested at and the (normalized) inputs."""

    frame: int
    global_cond: torch.Tensor
    seed: torch.Tensor
    epoch: int = 0  # the copilot's episode counter, so stale plans can be told apart
    rows: torch.Tensor | None = None  # the batch rows to plan (None: all); the rest keep the seed


@dataclass
class PlanResult:
    """A finished plan. ``ready_frame``: the first frame it may be used at."""

    frame: int
    plan: Any  # whatever the planner returned (the copilot's plan record)
    latency_ms: float
    ready_frame: int


Planner = Callable[[PlanRequest], Any]


class PlanScheduler(Protocol):
    """What a copilot needs of a scheduler."""

    def submit(self, request: PlanRequest) -> None: ...

    def poll(self, frame: int) -> PlanResult | None: ...

    def close(self) -> None: ...


class VirtualClockScheduler:
    """Plan now, release at ``request.frame + delay`` (deterministic, headless)."""

    def __init__(self, planner: Planner, delay: int) -> None:
        if delay < 0:
            raise ValueError(f"delay must be >= 0, got {delay}")
        self.planner = planner
        self.delay = int(delay)
        self._pending: list[PlanResult] = []
        self.submitted = 0
        self.completed = 0
        self.dropped = 0

    def submit(self, request: PlanRequest) -> None:
        t0 = time.perf_counter()
        plan = self.planner(request)
        latency = (time.perf_counter() - t0) * 1e3
        self.submitted += 1
        self.completed += 1
        self._pending.append(PlanResult(request.frame, plan, latency, request.frame + self.delay))

    def poll(self, frame: int) -> PlanResult | None:
        """The newest plan released by ``frame`` (older released ones are discarded)."""
        ready = [r for r in self._pending if r.ready_frame <= frame]
        if not ready:
            return None
        self._pending = [r for r in self._pending if r.ready_frame > frame]
        return max(ready, key=lambda r: r.frame)

    def close(self) -> None:
        self._pending = []


SWITCH_INTERVAL_S = 0.0005
"""How long a thread may hold the interpreter lock while another waits for it
(``sys.setswitchinterval``; Python's default is 5 ms), in the processes of a live study that
shorten it: the web server, whose threads — each session's trial thread, the event loop with
its input sockets and the proxy, the request pool — do short pieces of work between system
calls, so a thread woken by its socket should not wait long behind a busy one; and a trial
process whose loop runs at normal priority, where the frame sender or the planner may be
preempted by other programs while holding the lock the loop needs when it wakes
(docs/architecture.md, "Real-time design"). Not for a control loop on a server thread
(``--no-loop-process``), which fares worse with it (docs/history.md, "The live loop")."""


def freeze_heap() -> None:
    """Collect once, then move every object alive now (torch, MuJoCo, viser, the imports, a
    built copilot) to the collector's permanent generation: a full collection then walks only
    what is allocated later. A full collection of a warmed-up heap holds the interpreter lock
    throughout, and was the worst stall of a 10 Hz loop waiting for it (docs/history.md, "The
    live loop"). Used by the web server after start-up, by the fork server of the trial and
    viewer processes (so that children share its pages), and by a trial process once its
    copilot and simulator are built."""
    gc.collect()
    gc.freeze()


def shorten_switch_interval() -> None:
    """Set this process's interpreter switch interval to :data:`SWITCH_INTERVAL_S`."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)


def raise_priority(priority: int) -> str:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (threads it starts later
    begin at normal priority); returns what it got."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return "normal"
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (PermissionError, OSError):
        return "normal (no permission for SCHED_FIFO)"


def realtime_allowed(priority: int) -> bool:
    """Whether a thread of this process may run under ``SCHED_FIFO`` at ``priority``: tried on a
    short-lived thread of its own (a thread's scheduling ends with it)."""
    if priority <= 0:
        return False
    got: list[str] = []
    probe = threading.Thread(target=lambda: got.append(raise_priority(priority)), daemon=True)
    probe.start()
    probe.join()
    return bool(got) and got[0].startswith("SCHED_FIFO")


def raise_loop_priority(priority: int) -> str:
    """What a live control loop's thread asks for: ``SCHED_FIFO`` at ``priority`` where allowed
    (:func:`raise_priority`), else normal priority with the kernel's shortest slice
    (:mod:`policies.short_slice`: it still wakes on time); returns what it got."""
    got = raise_priority(priority)
    if got.startswith("SCHED_FIFO"):
        return got
    return got + describe_slice(request_short_slice())


class WallClockScheduler:
    """One worker thread; at most one pending request; finished plans picked up by poll.

    ``priority`` > 0 (settable at any time, e.g. once the control loop has raised its own) makes
    the worker put itself under ``SCHED_FIFO`` at that priority before its next plan. Why: the
    worker holds the interpreter lock (and this scheduler's lock) between its C calls, and a
    worker at normal priority preempted there by other programs — a participant's browser —
    made a real-time control loop in the same process wait for it (measured with ``disco bench
    web --copilot disco``: single periods came far later with the worker at normal priority than
    with it under ``SCHED_FIFO``; docs/history.md, "The live loop"). A plan is short work for
    one core (the fused C loop), so a real-time worker costs the other programs little.
    ``obtained`` says what it runs at.
    """

    def __init__(self, planner: Planner, priority: int = 0) -> None:
        self.planner = planner
        self.priority = int(priority)
        self.obtained = "normal"  # the worker's scheduling (raised only: never lowered again)
        self._applied = 0
        self._cond = threading.Condition()
        self._pending: PlanRequest | None = None
        self._done: PlanResult | None = None
        self._error: BaseException | None = None
        self._closed = False
        self.submitted = 0
        self.completed = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="copilot-planner", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                request, self._pending = self._pending, None
            if self.priority > 0 and self.priority != self._applied:
                self._applied = self.priority
                self.obtained = raise_priority(self.priority)
            t0 = time.perf_counter()
            try:
                plan = self.planner(request)
            except BaseException as exc:  # surfaced on the control thread by poll()
                with self._cond:
                    self._error = exc
                return
            latency = (time.perf_counter() - t0) * 1e3
            with self._cond:
                self.completed += 1
                if self._done is None or request.frame > self._done.frame:
                    self._done = PlanResult(request.frame, plan, latency, ready_frame=-1)

    def submit(self, request: PlanRequest) -> None:
        """Queue ``request`` (replacing a pending one that the worker has not started)."""
        with self._cond:
            if self._closed:
                raise SchedulerError("scheduler is closed")
            if self._pending is not None:
                self.dropped += 1
            self._pending = request
            self.submitted += 1
            self._cond.notify()

    def poll(self, frame: int) -> PlanResult | None:
        """The newest plan finished since the last poll, stamped usable from ``frame``."""
        with self._cond:
            if self._error is not None:
                raise SchedulerError(f"planner failed on the worker thread: {self._error!r}")
            done, self._done = self._done, None
        if done is not None:
            done.ready_frame = frame
        return done

    @property
    def busy(self) -> bool:
        """Whether a request is pending or being planned (for tests and telemetry)."""
        with self._cond:
            return self._pending is not None or self.completed < self.submitted - self.dropped

    def close(self, timeout: float = 5.0) -> None:
        """Stop the worker (after the plan it is computing, if any)."""
        with self._cond:
            self._closed = True
            self._pending = None
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)
