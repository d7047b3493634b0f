"""A session's viewer in its own process: :class:`ViewerProcess`.

Why: every viser server runs its own thread and event loop, and in the web server those threads
take turns at one interpreter lock with the event loop that carries every participant's input,
the proxy and the status polls, and with each session's trial thread. Under many live sessions
the server process fell behind — poses reached participants late, status polls slowed — while
CPU was left idle (docs/performance.md, ``disco bench web --participants N``). So with the
control loops in their own processes (``disco serve --loop-process``, the default), each
session's :class:`~app.viewer.server.LiveViewer` runs in a process of its own too, forked from
the trial processes' fork server (:func:`study.trial_process.context`, which has imported viser
and the simulators once).

What crosses between the server and the viewer process:

* **poses**, the frequent part, never block the server: the newest batch is pickled into a
  shared-memory block under a seqlock (one writer: this side, serialised by a thread lock) and a
  one-byte *doorbell* is written to a non-blocking pipe. A viewer that is behind finds the bell
  rung already (a full pipe is fine) and applies only the newest batch, as viser itself sends
  only the newest pose of a body. A control frame's batches (:class:`~sim.scene.ViewFrames`)
  are handed over together and shown here at their times, spread over the period
  (:class:`~app.viewer.pacing.PosePacer`: the view moves at the study's ``[view] update_hz``);
* **commands** (the goal marker, stop) and the start-up answer (the port, whether the scene has
  goal markers, the view heading) on a small pipe;
* **counters** the viewer process writes into shared memory (batches applied, browsers
  connected, commands or batches that failed and were skipped), which the admin's live list
  reads without asking.

The viewer's websockets need the server process's secret (:mod:`app.viewer.server`): it is given
to the child. A viewer process exits when its command pipe closes (the server stopped or died).
"""

from __future__ import annotations

import logging
import os
import pickle
import signal
import threading
import time
from multiprocessing.connection import wait
from typing import Any

from app.viewer.pacing import PosePacer
from app.viewer.server import LiveViewer, viewer_secret
from sim.scene import Poses, SceneDescription, ViewFrames
from study import trial_process

log = logging.getLogger(__name__)

POSES_BYTES = 1 << 16  # room for one pickled pose batch (a task's scene needs a few KiB)
READY_TIMEOUT_S = 30.0  # starting viser and building the scene in the child
STOP_GRACE_S = 3.0  # after "stop", before the child is killed
COUNTER_PERIOD_S = 0.2  # how often the child refreshes its counters when nothing else happens
RETRY_S = 0.005  # a batch read while a write was in progress is read again after this

trial_process.preload("app.viewer.server")  # viser, imported once by the fork server


class ViewerProcessError(RuntimeError):
    """The viewer process did not start (the message says why)."""


class _PoseSlot:
    """The newest pose batch in shared memory: ``header = [version, length]`` (an odd version
    while a write is in progress), then the pickled batch in ``data``."""

    def __init__(self, ctx: Any, size: int = POSES_BYTES) -> None:
        self.header = ctx.RawArray("q", 2)
        self.data = ctx.RawArray("B", size)
        self.size = size

    def write(self, blob: bytes) -> None:
        """One writer at a time (the caller's lock)."""
        if len(blob) > self.size:
            raise ValueError(f"a pose batch of {len(blob)} bytes exceeds {self.size}")
        h = self.header
        v = h[0] + (h[0] % 2)  # a writer that died mid-write left it odd
        h[0] = v + 1
        memoryview(self.data).cast("B")[: len(blob)] = blob
        h[1] = len(blob)
        h[0] = v + 2

    @staticmethod
    def writing(header: Any) -> bool:
        """Whether a write is in progress (or its writer stopped half-way)."""
        return bool(header[0] % 2)

    @staticmethod
    def read(header: Any, data: Any, after: int) -> tuple[int, bytes | None]:
        """``(version, blob)``: the batch if its version is newer than ``after`` (else
        ``None``); retries a while if a write is in progress (then ``None``: the caller reads
        again later). The version check is all the consistency there is (x86's store order
        keeps it sound; elsewhere a torn batch fails to unpickle and is skipped)."""
        view = memoryview(data).cast("B")
        for _ in range(1000):
            v = header[0]
            if v % 2:
                time.sleep(0)
                continue
            if v <= after:
                return after, None
            blob = bytes(view[: header[1]])
            if header[0] == v:
                return v, blob
        return after, None


# --- the child --------------------------------------------------------------------------------


def _child(
    scene: SceneDescription,
    options: dict[str, Any],
    secret: str,
    conn: Any,
    bell: Any,
    header: Any,
    data: Any,
    counters: Any,
) -> None:
    """Start the viewer, answer ``ready``, then apply poses and commands until told to stop
    or the server's end of a pipe closes. A command or a batch that fails is logged and
    skipped: the viewer keeps running."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the server's to handle
    try:
        viewer = LiveViewer.start(scene, secret=secret, **options)
    except BaseException as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    pacer = PosePacer()

    def receive(blob: bytes) -> None:
        batch = pickle.loads(blob)
        if isinstance(batch, ViewFrames):
            pacer.push(batch)  # shown at their times, below
        else:  # a pose to show now (a trial's start): nothing older may follow it
            pacer.clear()
            viewer.update(batch)

    try:
        conn.send(("ready", viewer.port, viewer.has_markers, viewer.heading_deg()))
        seen, pending = 0, False
        while True:
            timeout = RETRY_S if pending else COUNTER_PERIOD_S
            due = pacer.next_due()
            if due is not None:
                timeout = min(timeout, max(0.0, due - time.monotonic()))
            ready = wait([conn, bell], timeout=timeout)
            if conn in ready:
                msg = conn.recv()  # EOFError: the server is gone
                if msg[0] == "stop":
                    return
                _apply(viewer.set_goal, msg[1], counters)
            if bell in ready and not os.read(bell.fileno(), 4096):
                return  # the server's end closed
            if bell in ready or pending:
                seen, blob = _PoseSlot.read(header, data, seen)
                pending = blob is None and _PoseSlot.writing(header)
                if blob is not None:
                    _apply(receive, blob, counters)
            paced = pacer.take(time.monotonic())
            if paced is not None:
                _apply(lambda b: viewer.update(*b), paced, counters)
            counters[0] = viewer.updates
            counters[1] = viewer.clients
            counters[3] = pacer.skipped
    except (EOFError, OSError):
        pass
    finally:
        viewer.stop()


def _apply(fn: Any, arg: Any, counters: Any) -> None:
    try:
        fn(arg)
    except Exception:
        counters[2] += 1
        if counters[2] == 1:
            log.exception("viewer process: a command or pose batch failed")


# --- the server's side ------------------------------------------------------------------------


class ViewerProcess:
    """One session's viewer in a child process; the same surface as
    :class:`~app.viewer.server.LiveViewer` for the live manager. Use :meth:`start`."""

    def __init__(self, proc: Any, conn: Any, bell: Any, slot: _PoseSlot, counters: Any) -> None:
        self._proc = proc
        self._conn = conn
        self._bell = bell
        self._slot = slot
        self._counters = counters
        self._lock = threading.Lock()
        self._stopped = False
        self._freed = False
        self.port = 0
        self.has_markers = False
        self._heading = 0.0
        self.pid: int | None = proc.pid

    @classmethod
    def start(
        cls, scene: SceneDescription, *, timeout_s: float = READY_TIMEOUT_S, **options: Any
    ) -> ViewerProcess:
        """Fork the viewer process, build ``scene`` in it (``options`` as for
        :meth:`LiveViewer.start`) and wait for its port; :class:`ViewerProcessError` if it
        fails or takes longer than ``timeout_s``."""
        ctx = trial_process.context()
        conn, child_conn = ctx.Pipe(duplex=True)
        bell_r, bell_w = ctx.Pipe(duplex=False)
        slot = _PoseSlot(ctx)
        # batches applied, browsers connected, failures, batches the pacer skipped
        counters = ctx.RawArray("d", 4)
        proc = ctx.Process(
            target=_child,
            args=(
                scene,
                options,
                viewer_secret(),
                child_conn,
                bell_r,
                slot.header,
                slot.data,
                counters,
            ),
            name="viewer",
            daemon=True,
        )
        try:
            proc.start()
        except BaseException:
            for end in (conn, child_conn, bell_r, bell_w):
                end.close()
            raise
        child_conn.close()  # the child's ends: its exit is an end of file here
        bell_r.close()
        os.set_blocking(bell_w.fileno(), False)
        viewer = cls(proc, conn, bell_w, slot, counters)
        try:
            if not conn.poll(timeout_s):
                raise ViewerProcessError(f"the viewer process was not ready within {timeout_s:g} s")
            msg = conn.recv()
        except (EOFError, OSError):
            proc.join(2)
            code = proc.exitcode
            viewer.stop()
            raise ViewerProcessError(f"the viewer process exited with code {code}") from None
        except BaseException:
            viewer.stop()
            raise
        if msg[0] != "ready":
            viewer.stop()
            raise ViewerProcessError(f"the viewer could not start: {msg[1]}")
        _, viewer.port, viewer.has_markers, viewer._heading = msg
        return viewer

    @property
    def running(self) -> bool:
        """False once stopped or once the child died."""
        try:
            return not self._stopped and self._proc.is_alive()
        except ValueError:  # closed by a concurrent stop()
            return False

    def request_stop(self) -> None:
        """Tell the child to stop, without waiting (:meth:`stop` then waits and frees)."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            try:
                self._conn.send(("stop",))
            except (OSError, ValueError):
                pass

    def update(self, poses: Poses | ViewFrames) -> None:
        """Hand ``poses`` to the viewer; never blocks on it (a viewer behind gets the newest).
        A control frame's :class:`~sim.scene.ViewFrames` are shown at their times, spread over
        the period (:class:`~app.viewer.pacing.PosePacer`, in the viewer process)."""
        blob = pickle.dumps(poses, protocol=pickle.HIGHEST_PROTOCOL)
        with self._lock:
            if self._stopped:
                return
            self._slot.write(blob)
            try:
                os.write(self._bell.fileno(), b"\0")
            except BlockingIOError:
                pass  # rung already and not yet answered: it will read the newest batch
            except OSError as exc:  # the viewer died: the caller counts it and starts another
                raise ViewerProcessError(f"the viewer process is gone ({exc})") from None

    def update_frames(self, frames: ViewFrames) -> None:
        """Hand a control frame's batches to the viewer (see :meth:`update`)."""
        self.update(frames)

    def set_goal(self, goal: str | None) -> None:
        """Mark ``goal`` (see :meth:`~app.viewer.scene.SceneView.set_goal`)."""
        with self._lock:
            if not self._stopped:
                try:
                    self._conn.send(("goal", goal))
                except OSError as exc:
                    raise ViewerProcessError(f"the viewer process is gone ({exc})") from None

    def heading_deg(self) -> float:
        """The view heading the arm's input map follows (fixed for the scene's camera)."""
        return self._heading

    @property
    def updates(self) -> int:
        """Pose batches the viewer applied (its counter, refreshed within
        :data:`COUNTER_PERIOD_S`)."""
        return int(self._counters[0])

    @property
    def clients(self) -> int:
        """Browsers connected to the viewer (as of its last counter refresh)."""
        return int(self._counters[1])

    @property
    def skipped(self) -> int:
        """Pose batches of control frames never shown: a newer one was already due (the
        viewer was behind) or the next frame came first."""
        return int(self._counters[3])

    @property
    def failures(self) -> int:
        """Commands and pose batches the viewer skipped because they failed (the first is
        logged by the viewer process)."""
        return int(self._counters[2])

    def stop(self) -> None:
        """Stop the viewer and its process and free the pipes (idempotent)."""
        self.request_stop()
        with self._lock:
            if self._freed:
                return
            self._freed = True
        self._proc.join(STOP_GRACE_S)
        if self._proc.is_alive():
            log.warning("viewer process %s did not exit; killing it", self._proc.pid)
            self._proc.kill()
            self._proc.join(5)
        self._conn.close()
        self._bell.close()
        if self._proc.exitcode is not None:
            self._proc.close()

    def __enter__(self) -> ViewerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
