"""Show a control frame's pose batches at their times: :class:`PosePacer`.

A live trial steps its world once per 100 ms control period, in a small part of it, and sends
the frame's pose batches together (:class:`~sim.scene.ViewFrames`: the arm's intermediate
physics states, the car's interpolated poses). Applied at once, they would reach the browser as
one burst and the view would still move at 10 Hz. The pacer holds them and hands out each at
``t0 + i · spacing_s``; a viewer that is behind gets only the newest batch whose time has come
(the older ones are skipped, as viser itself sends only a body's newest pose), and a new frame
replaces what is left of the previous one.

The pacer keeps no clock of its own: callers pass ``now`` (``time.monotonic()``), so a test can
drive it through any sequence of times.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from sim.scene import Poses, ViewFrames, frame_poses


class PosePacer:
    """The pending batches of the newest frame (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._due: list[tuple[float, Poses, float]] = []  # (time, poses, share of a period)
        self.skipped = 0  # batches never shown: a newer one was due, or a new frame came

    def push(self, frames: ViewFrames) -> None:
        """Schedule ``frames``' batches, dropping what is left of the previous frame."""
        n = len(frames.poses)
        with self._lock:
            self.skipped += len(self._due)
            self._due = [
                (frames.t0 + i * frames.spacing_s, poses, 1.0 / n)
                for i, poses in enumerate(frames.poses)
            ]

    def clear(self) -> None:
        """Drop what is left of the last frame (a pose shown at once replaces it)."""
        with self._lock:
            self.skipped += len(self._due)
            self._due = []

    def next_due(self) -> float | None:
        """When the next batch is due (None: nothing pending)."""
        with self._lock:
            return self._due[0][0] if self._due else None

    def take(self, now: float) -> tuple[Poses, float] | None:
        """The newest batch due at ``now`` and the share of a control period it moves the view
        on by (the skipped ones' shares included), or None when none is due."""
        with self._lock:
            due = [d for d in self._due if d[0] <= now]
            if not due:
                return None
            self._due = self._due[len(due) :]
            self.skipped += len(due) - 1
            return due[-1][1], sum(d[2] for d in due)


def frame_view(info: dict[str, Any], env: Any, control_dt: float) -> ViewFrames:
    """A frame hook's :class:`~sim.scene.ViewFrames`: the trial process's
    (``info["view_poses"]``), or, for a loop on a thread of this process, made now from
    ``env``'s batches of the frame just stepped."""
    view = info.get("view_poses")
    if isinstance(view, ViewFrames):
        return view
    batches = frame_poses(env)
    return ViewFrames(time.monotonic(), control_dt / len(batches), batches)
