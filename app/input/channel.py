"""The participant's input channel: validated websocket frames in, the newest sample out.

Wire format (one JSON object per websocket frame, sent by ``app/static/input.js``)::

    {"seq": 17, "t": 123456.7, "axes": [0.1, -0.5], "buttons": [false, 0.3], "device": "gamepad"}

``seq`` counts up from 0 per connection; ``t`` is the page's ``performance.now()`` in ms (plus
its time origin, so it is comparable between reloads); ``axes`` ≤ 16 numbers in [-1, 1];
``buttons`` ≤ 32 booleans or numbers in [0, 1]; ``device`` is ``gamepad`` (W3C "standard"
mapping), ``spacemouse`` (axes ``tx ty tz rx ry rz`` in the device's HID frame — x right,
y toward the user, z down — scaled to [-1, 1]; buttons left, right) or ``keyboard`` (no axes;
``buttons[i]`` is whether ``KEYBOARD_KEYS[i]`` is held). Unknown fields, non-finite numbers and
wrong types are rejected.

:class:`InputChannel` checks every frame in order — size (> ``max_bytes`` dropped unparsed), rate
(a token bucket per connection, default 240 frames/s sustained, burst 240), JSON, schema, then
sequence (a ``seq`` not above the connection's last is dropped as out of order; a jump counts
the missing numbers as gaps) — and counts each drop by reason; it never raises. A frame
``{"pong": N, "t": ms}`` is the page's answer to the server's ping (:mod:`app.input.network`:
round trips, clock offset, late frames); it passes the same size, rate and JSON checks, then
its own schema, and is counted in ``pongs``, never as input. The control
loop calls :meth:`InputChannel.latest` (no lock: it reads one reference). The websocket that
feeds it is :mod:`app.input.websocket`; what a sample means for a task is
:mod:`app.input.mapping`.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from app.input.network import NetworkMeter, PingState, PongMessage
from core.kinds import InputDevice

log = logging.getLogger(__name__)

MAX_FRAME_BYTES = 4096
MAX_AXES = 16
MAX_BUTTONS = 32
Device = InputDevice
DropReason = Literal["oversize", "invalid_json", "validation", "rate_limit", "out_of_order"]
DROP_REASONS: tuple[DropReason, ...] = (
    "oversize",
    "invalid_json",
    "validation",
    "rate_limit",
    "out_of_order",
)

# Keyboard: the page sends buttons[i] = "KEYBOARD_KEYS[i] is held" (KeyboardEvent.code values).
# app/static/input.js holds the same list; tests/test_web_input.py checks they agree.
KEYBOARD_KEYS: tuple[str, ...] = (
    "KeyW",
    "KeyA",
    "KeyS",
    "KeyD",
    "KeyQ",
    "KeyE",
    "KeyR",
    "KeyF",
    "ArrowUp",
    "ArrowDown",
    "ArrowLeft",
    "ArrowRight",
    "Space",
    "ShiftLeft",
    "ShiftRight",
)

Axis = Annotated[float, Field(ge=-1.0, le=1.0)]
ButtonValue = bool | Annotated[float, Field(ge=0.0, le=1.0)]


def keyboard_buttons(held: Sequence[str]) -> list[bool]:
    """The ``buttons`` list the page sends for the held key codes (for tests and bots)."""
    unknown = [k for k in held if k not in KEYBOARD_KEYS]
    if unknown:
        raise ValueError(f"unknown key codes {unknown}; known: {list(KEYBOARD_KEYS)}")
    return [k in held for k in KEYBOARD_KEYS]


class InputMessage(BaseModel):
    """One input frame as the page sends it (strict: no coercion, no extra fields, finite)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)

    seq: int = Field(ge=0, le=2**53)
    t: float
    axes: list[Axis] = Field(default_factory=list, max_length=MAX_AXES)
    buttons: list[ButtonValue] = Field(default_factory=list, max_length=MAX_BUTTONS)
    device: Device


@dataclass(frozen=True, slots=True)
class InputSample:
    """A validated frame as the control loop sees it; ``t_recv`` is the server's monotonic s."""

    seq: int
    t: float
    axes: tuple[float, ...]
    buttons: tuple[float, ...]
    device: Device
    t_recv: float

    def axis(self, i: int) -> float:
        """Axis ``i`` or 0 when the device has fewer."""
        return self.axes[i] if i < len(self.axes) else 0.0

    def button(self, i: int) -> float:
        """Button ``i`` in [0, 1] or 0 when the device has fewer."""
        return self.buttons[i] if i < len(self.buttons) else 0.0

    def key(self, code: str) -> bool:
        """Whether keyboard key ``code`` (a ``KEYBOARD_KEYS`` entry) is held."""
        if self.device != "keyboard":
            return False
        try:
            return self.button(KEYBOARD_KEYS.index(code)) > 0.5
        except ValueError:
            raise ValueError(f"unknown key {code!r}; known: {list(KEYBOARD_KEYS)}") from None


@dataclass
class InputStats:
    """Counters of one channel (a snapshot: :meth:`InputChannel.stats`)."""

    frames: int = 0  # every frame seen, accepted or not
    received: int = 0  # accepted
    dropped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DROP_REASONS, 0))
    gaps: int = 0  # sequence numbers skipped (missing frames)
    gap_events: int = 0
    rate_hz: float = 0.0  # accepted frames per second over the last window (or since the first)
    connections: int = 0  # open now
    last_seq: int | None = None
    last_error: str = ""
    pongs: int = 0  # accepted answers to the server's pings (not input)


@dataclass
class Connection:
    """Per-connection state: the token bucket and the last accepted ``seq``."""

    id: int
    tokens: float
    t_tokens: float
    last_seq: int | None = None
    pings: PingState = field(default_factory=PingState)


class InputChannel:
    """Validate frames (:meth:`submit`) and hand the newest sample to the loop (:meth:`latest`).

    Args:
        rate_hz: sustained frames per second allowed per connection (token bucket refill).
        burst: bucket size (frames allowed back to back). Frames are timed when the server reads
            them, so a server-side stall of S seconds makes a 100 Hz page look like a burst of
            100·S frames: the default (1 s of the sustained rate) keeps stalls under ~2 s free.
        max_bytes: frames longer than this are dropped before parsing.
        rate_window_s: window of :attr:`InputStats.rate_hz`.
        history: how many accepted samples :meth:`recent` keeps.
        clock: monotonic seconds (injectable for tests).
        wall_clock: Unix seconds (read once: :class:`~app.input.network.NetworkMeter`).
    """

    def __init__(
        self,
        *,
        rate_hz: float = 240.0,
        burst: int = 240,
        max_bytes: int = MAX_FRAME_BYTES,
        rate_window_s: float = 1.0,
        history: int = 512,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if burst < 1:
            raise ValueError(f"burst must be >= 1, got {burst}")
        if max_bytes < 64:
            raise ValueError(f"max_bytes must be >= 64, got {max_bytes}")
        if not rate_window_s > 0:
            raise ValueError(f"rate_window_s must be > 0, got {rate_window_s}")
        self.rate_hz = float(rate_hz)
        self.burst = int(burst)
        self.max_bytes = int(max_bytes)
        self.rate_window_s = float(rate_window_s)
        self.clock = clock
        self._latest: InputSample | None = None
        self._stats = InputStats()
        self._times: deque[float] = deque()
        self._history: deque[InputSample] = deque(maxlen=max(1, int(history)))
        self._t_first: float | None = None
        self._lock = threading.Lock()  # guards the counters against a concurrent stats() read
        self._next_id = 0
        self._open: set[int] = set()
        self.last_disconnect: float | None = None
        self.on_sample: Callable[[], None] | None = None  # called after each accepted sample
        self.network = NetworkMeter(clock, wall_clock)

    # --- connections
    def connect(self) -> Connection:
        """Register a new connection (its ``seq`` starts afresh)."""
        with self._lock:
            self._next_id += 1
            self._open.add(self._next_id)
            self._stats.connections = len(self._open)
        return Connection(self._next_id, float(self.burst), self.clock())

    def disconnect(self, conn: Connection) -> None:
        """Forget ``conn`` (idempotent)."""
        with self._lock:
            self._open.discard(conn.id)
            self._stats.connections = len(self._open)
            self.last_disconnect = self.clock()

    @property
    def connections(self) -> int:
        """Connections open now."""
        return len(self._open)

    # --- frames
    def submit(self, data: str | bytes | None, conn: Connection | None = None) -> DropReason | None:
        """Check one frame; returns the drop reason or ``None`` if accepted. Never raises."""
        try:
            return self._submit(data, conn)
        except Exception as exc:  # defensive: a bug here must not kill the socket or the loop
            log.exception("input frame handling failed")
            return self._drop("validation", f"internal error: {exc!r}")

    def _submit(self, data: str | bytes | None, conn: Connection | None) -> DropReason | None:
        now = self.clock()
        with self._lock:
            self._stats.frames += 1
        if data is None:
            return self._drop("invalid_json", "empty frame")
        if len(data) > self.max_bytes or (
            isinstance(data, str) and len(data.encode("utf-8")) > self.max_bytes
        ):
            return self._drop("oversize", f"frame over {self.max_bytes} bytes")
        if conn is not None:
            conn.tokens = min(self.burst, conn.tokens + (now - conn.t_tokens) * self.rate_hz)
            conn.t_tokens = now
            if conn.tokens < 1.0:
                return self._drop("rate_limit", f"over {self.rate_hz:g} frames/s")
            conn.tokens -= 1.0
        try:
            obj = json.loads(data)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            return self._drop("invalid_json", f"invalid JSON: {exc}")
        if not isinstance(obj, dict):
            return self._drop("validation", f"expected a JSON object, got {type(obj).__name__}")
        if "pong" in obj:
            return self._pong(obj, conn, now)
        try:
            msg = InputMessage.model_validate(obj)
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(x) for x in first.get("loc", ())) or "<root>"
            return self._drop("validation", f"{loc}: {first.get('msg', 'invalid')}")
        last = conn.last_seq if conn is not None else self._stats.last_seq
        if last is not None and msg.seq <= last:
            return self._drop("out_of_order", f"seq {msg.seq} after {last}")
        sample = InputSample(
            seq=msg.seq,
            t=msg.t,
            axes=tuple(float(a) for a in msg.axes),
            buttons=tuple(float(b) for b in msg.buttons),
            device=msg.device,
            t_recv=now,
        )
        with self._lock:
            if last is not None and msg.seq > last + 1:
                self._stats.gaps += msg.seq - last - 1
                self._stats.gap_events += 1
            if conn is not None:
                conn.last_seq = msg.seq
            self._stats.last_seq = msg.seq
            self._stats.received += 1
            self._times.append(now)
            if self._t_first is None:
                self._t_first = now
            self._trim(now)
            self._history.append(sample)
        self._latest = sample  # one reference store: what latest() reads without a lock
        self.network.frame(msg.t, now)
        hook = self.on_sample
        if hook is not None:
            hook()  # (an exception is caught by submit and counted)
        return None

    def _pong(self, obj: dict, conn: Connection | None, now: float) -> DropReason | None:
        try:
            msg = PongMessage.model_validate(obj)
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(x) for x in first.get("loc", ())) or "<root>"
            return self._drop("validation", f"pong {loc}: {first.get('msg', 'invalid')}")
        if conn is None:
            return self._drop("validation", "a pong outside a connection")
        why = self.network.pong(conn.pings, msg, now)
        if why is not None:
            return self._drop("validation", why)
        with self._lock:
            self._stats.pongs += 1
        return None

    def ping(self, conn: Connection) -> str | None:
        """The ping frame to send on ``conn`` now, if one is due (the websocket task asks after
        every frame it receives; see :mod:`app.input.network`)."""
        return self.network.ping(conn.pings)

    def _drop(self, reason: DropReason, why: str) -> DropReason:
        with self._lock:
            self._stats.dropped[reason] += 1
            self._stats.last_error = f"{reason}: {why}"[:200]
        return reason

    def _trim(self, now: float) -> None:
        cutoff = now - self.rate_window_s
        while self._times and self._times[0] <= cutoff:
            self._times.popleft()

    # --- the loop's side
    def latest(self, max_age_s: float | None = None) -> InputSample | None:
        """The newest accepted sample (``None`` if none, or older than ``max_age_s``)."""
        s = self._latest
        if s is None or max_age_s is None:
            return s
        return s if self.clock() - s.t_recv <= max_age_s else None

    def recent(self) -> list[InputSample]:
        """The last accepted samples, oldest first (at most ``history``)."""
        with self._lock:
            return list(self._history)

    def stats(self) -> InputStats:
        """A consistent snapshot of the counters, with the current receive rate."""
        with self._lock:
            self._trim(self.clock())
            snap = InputStats(**{**asdict(self._stats), "dropped": dict(self._stats.dropped)})
            span = self.rate_window_s
            if self._t_first is not None:  # the first second: divide by the time so far
                span = min(span, self.clock() - self._t_first)
            snap.rate_hz = len(self._times) / span if span > 0 else 0.0
        return snap

    def clear(self) -> None:
        """Forget the latest sample (e.g. between trials); counters stay."""
        self._latest = None
