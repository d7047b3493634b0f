"""Network quality of one input channel, measured by the server: ping/pong round trips, the
browser's clock offset, input messages per second and late input frames.

The server pings; the browser only echoes (``app/static/input.js``). Every
:data:`PING_INTERVAL_S` the websocket task sends ``{"type": "ping", "n": N}`` on a connection
(piggybacked on the frames it receives: a page that sends input gets pinged), and the page
answers at once with ``{"pong": N, "t": <its clock, ms>}``. The server keeps when it sent each
ping (its own record: an echoed time is never trusted), so

* round trip ``rtt = receive − send`` (server monotonic clock, ms);
* clock offset ``offset = t − (send + rtt / 2)`` (ms, the browser's clock minus the server's
  wall clock; positive: the browser's clock is ahead), taken from the ping with the smallest
  round trip of the last :data:`OFFSET_SAMPLES` (the NTP rule: the least delayed exchange
  bounds the error best);
* a pong for a ping never sent, already answered, or older than :data:`PING_TIMEOUT_S` is
  dropped (and counted by the channel as ``validation``).

A *late frame* is an accepted input frame whose one-way delay — the server's receive time minus
the frame's stamp ``t`` moved onto the server's clock by the offset — exceeds ``late_after_ms``
(for a trial: one control period). Such input reached the server after the control period it was
sampled for had ended, so the loop acted on it at least one period late. Frames that arrive
before the first pong of the channel are not classified (the offset is not known yet).

A *window* (:meth:`NetworkMeter.begin_window` … :meth:`NetworkMeter.end_window`) collects one
trial's statistics; :meth:`NetworkMeter.recent` summarises the last seconds (the pre-study
check).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from analysis.columns import NETWORK_COLUMNS

PING_INTERVAL_S = 0.5
"""How often a connection is pinged (2 Hz: a 20 s trial gets about 40 round trips)."""
PING_TIMEOUT_S = 10.0
"""A pong later than this is dropped (and the ping forgotten)."""
MAX_OUTSTANDING = 8
"""Pings awaiting their pong per connection; the oldest is forgotten beyond this."""
OFFSET_SAMPLES = 16
"""The clock offset comes from the smallest round trip among this many latest pongs."""
MAX_WINDOW_SAMPLES = 20_000
"""Round trips one window keeps (at 2 Hz: over two and a half hours)."""
RECENT_SAMPLES = 256


class PongMessage(BaseModel):
    """The page's answer to a ping (strict: no coercion, no extra fields, finite)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)

    pong: int = Field(ge=0, le=2**53)
    t: float


@dataclass
class PingState:
    """One connection's pings: the next number, when it is due, and those awaiting a pong
    (number → server monotonic send time)."""

    next_n: int = 0
    due: float = 0.0
    pending: dict[int, float] = field(default_factory=dict)


@dataclass(frozen=True)
class RttSample:
    """One answered ping: when (server monotonic s), its round trip and the offset it gives."""

    at: float
    rtt_ms: float
    offset_ms: float


@dataclass(frozen=True)
class NetworkStats:
    """A summary over a window or the last seconds (``None``: no data)."""

    rtt_p50_ms: float | None
    rtt_p95_ms: float | None
    rtt_samples: int
    clock_offset_ms: float | None
    input_frames: int  # accepted input frames (pongs not included)
    seconds: float
    msgs_per_s: float | None
    late_frames: int
    late_after_ms: float | None

    def columns(self) -> dict[str, Any]:
        """The per-trial columns stored in ``trial`` and exported after the fixed columns."""
        values = (self.rtt_p50_ms, self.rtt_p95_ms, self.msgs_per_s, self.late_frames)
        return dict(zip(NETWORK_COLUMNS, values, strict=True))

    def as_dict(self) -> dict[str, Any]:
        """Every field (JSON-ready)."""
        return {
            "rtt_p50_ms": self.rtt_p50_ms,
            "rtt_p95_ms": self.rtt_p95_ms,
            "rtt_samples": self.rtt_samples,
            "clock_offset_ms": self.clock_offset_ms,
            "input_frames": self.input_frames,
            "seconds": self.seconds,
            "msgs_per_s": self.msgs_per_s,
            "late_frames": self.late_frames,
            "late_after_ms": self.late_after_ms,
        }


@dataclass
class _Window:
    start: float
    late_after_ms: float
    rtts: list[float] = field(default_factory=list)
    frames: int = 0
    late: int = 0


def _round(x: float | None, nd: int = 1) -> float | None:
    return None if x is None else round(float(x), nd)


class NetworkMeter:
    """The measurements of one channel (thread-safe: the event loop writes, request and trial
    threads read). ``clock``: monotonic seconds; ``wall_clock``: Unix seconds, read once to
    place the monotonic clock on the wall (so a step of the server's clock mid-run changes
    nothing)."""

    def __init__(
        self,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        interval_s: float = PING_INTERVAL_S,
    ) -> None:
        self.clock = clock
        self.interval_s = float(interval_s)
        self._wall_base = wall_clock() - clock()
        self._lock = threading.Lock()
        self._recent: deque[RttSample] = deque(maxlen=RECENT_SAMPLES)
        self._offset_ms: float | None = None
        self._window: _Window | None = None

    def server_ms(self, mono: float) -> float:
        """The server's wall clock (Unix ms) at monotonic time ``mono``."""
        return (mono + self._wall_base) * 1000.0

    # --- the websocket task's side
    def ping(self, state: PingState) -> str | None:
        """The ping to send on a connection now, if one is due (recorded as sent)."""
        now = self.clock()
        if now < state.due:
            return None
        state.due = now + self.interval_s
        n = state.next_n
        state.next_n += 1
        state.pending[n] = now
        while len(state.pending) > MAX_OUTSTANDING:
            state.pending.pop(next(iter(state.pending)))
        return json.dumps({"type": "ping", "n": n})

    def pong(self, state: PingState, msg: PongMessage, now: float) -> str | None:
        """Record an answer; returns why it was refused, or ``None``."""
        sent = state.pending.pop(msg.pong, None)
        if sent is None:
            return f"pong {msg.pong} answers no ping awaiting one"
        rtt_ms = (now - sent) * 1000.0
        if now - sent > PING_TIMEOUT_S:
            return f"pong {msg.pong} after {rtt_ms:.0f} ms"
        offset_ms = msg.t - (self.server_ms(sent) + rtt_ms / 2.0)
        sample = RttSample(now, rtt_ms, offset_ms)
        with self._lock:
            self._recent.append(sample)
            latest = list(self._recent)[-OFFSET_SAMPLES:]
            self._offset_ms = min(latest, key=lambda s: s.rtt_ms).offset_ms
            w = self._window
            if w is not None and len(w.rtts) < MAX_WINDOW_SAMPLES:
                w.rtts.append(rtt_ms)
        return None

    def frame(self, t_client_ms: float, now: float) -> None:
        """An accepted input frame stamped ``t_client_ms`` by the page, received at ``now``."""
        w = self._window
        if w is None:
            return
        offset = self._offset_ms
        with self._lock:
            w.frames += 1
            if offset is not None:
                delay_ms = self.server_ms(now) - (t_client_ms - offset)
                w.late += delay_ms > w.late_after_ms

    # --- windows and summaries
    def begin_window(self, late_after_ms: float) -> None:
        """Start collecting one trial's statistics (replaces an open window)."""
        if not (late_after_ms > 0 and math.isfinite(late_after_ms)):
            raise ValueError(f"late_after_ms must be > 0, got {late_after_ms}")
        with self._lock:
            self._window = _Window(self.clock(), float(late_after_ms))

    def window(self) -> NetworkStats | None:
        """The open window so far (``None`` when none is open)."""
        with self._lock:
            w = self._window
            return None if w is None else self._summary(w)

    def end_window(self) -> NetworkStats | None:
        """Close the window and return its statistics (``None`` when none was open)."""
        with self._lock:
            w, self._window = self._window, None
            return None if w is None else self._summary(w)

    def recent(self, seconds: float) -> NetworkStats:
        """Round trips and offset of the last ``seconds`` (no input counts: see windows)."""
        now = self.clock()
        with self._lock:
            rtts = [s.rtt_ms for s in self._recent if s.at >= now - seconds]
            offset = self._offset_ms
        p50, p95 = _percentiles(rtts)
        return NetworkStats(p50, p95, len(rtts), _round(offset), 0, seconds, None, 0, None)

    def _summary(self, w: _Window) -> NetworkStats:
        seconds = max(0.0, self.clock() - w.start)
        p50, p95 = _percentiles(w.rtts)
        rate = w.frames / seconds if seconds > 0 else None
        return NetworkStats(
            rtt_p50_ms=p50,
            rtt_p95_ms=p95,
            rtt_samples=len(w.rtts),
            clock_offset_ms=_round(self._offset_ms),
            input_frames=w.frames,
            seconds=round(seconds, 3),
            msgs_per_s=_round(rate),
            late_frames=w.late,
            late_after_ms=w.late_after_ms,
        )


def _percentiles(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    arr = np.asarray(values, dtype=np.float64)
    return _round(float(np.percentile(arr, 50.0)), 2), _round(float(np.percentile(arr, 95.0)), 2)
