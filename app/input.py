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
the missing numbers as gaps) — and counts each drop by reason; it never raises. The control
loop calls :meth:`InputChannel.latest` (no lock: it reads one reference).

Action maps (all results go through :func:`sim.actions.sanitize_action`):

Car ``(steer, throttle)``, positive steer = left:
  gamepad: left stick x → steer (right = negative), right stick y (up) and triggers
  (RT − LT) → throttle / brake; SpaceMouse: push right/left → steer, push forward/back →
  throttle / brake; keyboard: W / ↑ throttle, S / ↓ brake, A / ← left, D / → right.

Arm ``(dx, dy, dz, droll, dpitch, dyaw, dgripper)``: each device gives motion in the view's frame
(forward = away from you, left, up; roll about the forward axis, tip about the left axis;
dgripper > 0 closes), turned about +z into the world frame by the fixed camera's heading
(``heading_deg``: 0 when the camera looks along +x; the Panda view looks along +y, so forward is
+y and left is −x):
  gamepad: left stick → x / y, right stick y → z, right stick x → yaw, D-pad ←/→ roll, D-pad ↑/↓
  tip the gripper forward / back, RT close, LT open (also A close, B open);
  SpaceMouse: translate the cap → x / y / z, tilt / twist → roll / pitch / yaw, left button
  close, right button open;
  keyboard: W / S forward / back, A / D left / right, R / F up / down, Q / E yaw left / right,
  ← / → roll, ↑ / ↓ tip forward / back, Space close, Shift open.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, WebSocket
from fastapi.responses import PlainTextResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.websockets import WebSocketState

from sim.actions import sanitize_action

log = logging.getLogger(__name__)

MAX_FRAME_BYTES = 4096
MAX_AXES = 16
MAX_BUTTONS = 32
Device = Literal["gamepad", "spacemouse", "keyboard"]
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
    connections_total: int = 0
    last_seq: int | None = None
    last_error: str = ""

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-ready)."""
        return asdict(self)


@dataclass
class Connection:
    """Per-connection state: the token bucket and the last accepted ``seq``."""

    id: int
    tokens: float
    t_tokens: float
    last_seq: int | None = None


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

    # --- connections
    def connect(self) -> Connection:
        """Register a new connection (its ``seq`` starts afresh)."""
        with self._lock:
            self._next_id += 1
            self._open.add(self._next_id)
            self._stats.connections = len(self._open)
            self._stats.connections_total += 1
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
        hook = self.on_sample
        if hook is not None:
            hook()  # (an exception is caught by submit and counted)
        return None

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


# ----------------------------------------------------------------------------- websocket
async def _deny(websocket: WebSocket, reason: str) -> None:
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(PlainTextResponse(reason, status_code=403))
    else:
        await websocket.close(code=1008, reason=reason)


def input_websocket_endpoint(
    resolve: Callable[[str], InputChannel | None], *, ack_interval_s: float = 0.25
) -> Callable[[WebSocket, str], Awaitable[None]]:
    """A FastAPI websocket endpoint ``(websocket, token)`` feeding ``resolve(token)``'s channel.

    ``None`` from ``resolve`` refuses the handshake (403). Every ``ack_interval_s`` (on an
    accepted frame) the page gets ``{"type": "stats", ...}`` back (for the device check).
    """

    async def endpoint(websocket: WebSocket, token: str) -> None:
        try:
            channel = resolve(token)
        except Exception:
            log.exception("input resolve(%r) failed", token)
            channel = None
        if channel is None:
            await _deny(websocket, "unknown or expired session")
            return
        await websocket.accept()
        conn = channel.connect()
        last_ack = 0.0
        try:
            while True:
                msg = await websocket.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                data = msg.get("text")
                if data is None:
                    data = msg.get("bytes")
                dropped = channel.submit(data, conn)
                now = time.monotonic()
                if dropped is None and now - last_ack >= ack_interval_s:
                    last_ack = now
                    s = channel.stats()
                    ack = {
                        "type": "stats",
                        "seq": conn.last_seq,
                        "received": s.received,
                        "rate_hz": s.rate_hz,
                        "dropped": s.dropped,
                        "gaps": s.gaps,
                    }
                    await websocket.send_text(json.dumps(ack))
        except (asyncio.CancelledError, KeyboardInterrupt):
            raise
        except Exception as exc:  # disconnect mid-send, transport errors: end this socket only
            log.debug("input socket ended: %r", exc)
        finally:
            channel.disconnect(conn)
            if websocket.client_state == WebSocketState.CONNECTED:
                with contextlib.suppress(Exception):
                    await websocket.close()

    return endpoint


def input_router(
    resolve: Callable[[str], InputChannel | None], *, path: str = "/input/{token}"
) -> APIRouter:
    """A router with the input websocket at ``path`` (must contain ``{token}``)."""
    if "{token}" not in path:
        raise ValueError(f"path must contain '{{token}}', got {path!r}")
    router = APIRouter()
    router.add_api_websocket_route(path, input_websocket_endpoint(resolve))
    return router


# ----------------------------------------------------------------------------- action maps
GAMEPAD_DEADZONE = 0.12
SPACEMOUSE_DEADZONE = 0.05


def _dz(x: float, dead: float) -> float:
    """Deadzone with rescaling, so the output still spans [-1, 1]."""
    if abs(x) <= dead:
        return 0.0
    return math.copysign((abs(x) - dead) / (1.0 - dead), x)


def _keys(sample: InputSample, *codes: str) -> float:
    return 1.0 if any(sample.key(c) for c in codes) else 0.0


def car_action(sample: InputSample | None) -> np.ndarray:
    """``(steer, throttle)`` from any device (zeros for ``None``); see the module docstring."""
    if sample is None:
        return np.zeros(2)
    s = sample
    if s.device == "gamepad":
        steer = -_dz(s.axis(0), GAMEPAD_DEADZONE)
        throttle = -_dz(s.axis(3), GAMEPAD_DEADZONE) + s.button(7) - s.button(6)
    elif s.device == "spacemouse":
        steer = -_dz(s.axis(0), SPACEMOUSE_DEADZONE)
        throttle = -_dz(s.axis(1), SPACEMOUSE_DEADZONE)
    else:
        steer = _keys(s, "KeyA", "ArrowLeft") - _keys(s, "KeyD", "ArrowRight")
        throttle = _keys(s, "KeyW", "ArrowUp") - _keys(s, "KeyS", "ArrowDown")
    return sanitize_action([steer, throttle], 2)


def arm_action(sample: InputSample | None, heading_deg: float = 0.0) -> np.ndarray:
    """``(dx, dy, dz, droll, dpitch, dyaw, dgripper)`` in the world frame (zeros for ``None``)
    for a view heading ``heading_deg``; see the module docstring."""
    if sample is None:
        return np.zeros(7)
    a = sanitize_action(_arm_view_action(sample), 7)
    return view_to_world(a, heading_deg) if heading_deg else a


def view_to_world(action: np.ndarray, heading_deg: float) -> np.ndarray:
    """An arm action in the view's frame turned about +z by ``heading_deg`` into the world
    frame: (dx, dy) and (droll, dpitch) rotate, the rest is unchanged."""
    h = math.radians(float(heading_deg))
    c, s = round(math.cos(h), 12), round(math.sin(h), 12)  # exact at multiples of 90°
    out = np.array(action, dtype=np.float64)
    for i, j in ((0, 1), (3, 4)):
        x, y = out[i], out[j]
        out[i], out[j] = c * x - s * y, s * x + c * y
    return sanitize_action(out, 7)


def _arm_view_action(s: InputSample) -> list[float]:
    """The arm action in the view's frame (module docstring)."""
    if s.device == "gamepad":
        d = GAMEPAD_DEADZONE
        a = [
            -_dz(s.axis(1), d),
            -_dz(s.axis(0), d),
            -_dz(s.axis(3), d),
            s.button(15) - s.button(14),
            s.button(13) - s.button(12),
            -_dz(s.axis(2), d),
            s.button(7) - s.button(6) + s.button(0) - s.button(1),
        ]
    elif s.device == "spacemouse":
        d = SPACEMOUSE_DEADZONE
        tx, ty, tz, rx, ry, rz = (_dz(s.axis(i), d) for i in range(6))
        a = [-ty, -tx, -tz, -ry, -rx, -rz, s.button(0) - s.button(1)]
    else:
        k = _keys
        a = [
            k(s, "KeyW") - k(s, "KeyS"),
            k(s, "KeyA") - k(s, "KeyD"),
            k(s, "KeyR") - k(s, "KeyF"),
            k(s, "ArrowRight") - k(s, "ArrowLeft"),
            k(s, "ArrowDown") - k(s, "ArrowUp"),
            k(s, "KeyQ") - k(s, "KeyE"),
            k(s, "Space") - k(s, "ShiftLeft", "ShiftRight"),
        ]
    return a


def action_for(action_dim: int, sample: InputSample | None, heading_deg: float = 0.0) -> np.ndarray:
    """The task action for ``sample``: 2 → :func:`car_action`, 7 → :func:`arm_action` (with
    the view heading ``heading_deg``)."""
    if action_dim == 2:
        return car_action(sample)
    if action_dim == 7:
        return arm_action(sample, heading_deg)
    raise ValueError(f"no input map for a {action_dim}-D action (known: 2 car, 7 arm)")


def held_bits(sample: InputSample | None) -> int:
    """Buttons held (value > 0.5) as a bit mask: bit i = button i."""
    if sample is None:
        return 0
    return sum(1 << i for i, b in enumerate(sample.buttons) if b > 0.5)


class BrowserInput:
    """The study runner's input source (``study.runner.InputSource``) over an
    :class:`InputChannel`: the newest sample mapped to the task action (the arm's for the view
    heading ``heading_deg``); zeros when the input is older than ``max_age_s``; disconnected
    once no socket has been open for ``grace_s``."""

    def __init__(
        self,
        channel: InputChannel,
        action_dim: int,
        *,
        max_age_s: float = 0.5,
        grace_s: float = 3.0,
        heading_deg: float = 0.0,
    ) -> None:
        from study.runner import InputSample as RunnerSample

        action_for(action_dim, None)  # validates action_dim
        self.channel = channel
        self.action_dim = action_dim
        self.max_age_s = max_age_s
        self.grace_s = grace_s
        self.heading_deg = float(heading_deg)
        self._sample_cls = RunnerSample
        self._t_begin = channel.clock()

    def begin(self, plan: Any, obs: np.ndarray) -> None:
        """A trial starts: stale input from before it is ignored."""
        self.channel.clear()
        self._t_begin = self.channel.clock()

    def latest(self, obs: np.ndarray) -> Any:
        """The runner's ``InputSample`` for now."""
        s = self.channel.latest(self.max_age_s)
        return self._sample_cls(
            action=action_for(self.action_dim, s, self.heading_deg),
            seq=s.seq if s else 0,
            t=s.t if s else 0.0,
            keys=held_bits(s),
        )

    def connected(self) -> bool:
        """False once no input socket has been open for ``grace_s`` (counted from the last
        disconnect, or from the start of the trial if none was ever open)."""
        if self.channel.connections > 0:
            return True
        last = self.channel.last_disconnect
        since = self._t_begin if last is None else max(last, self._t_begin)
        return self.channel.clock() - since < self.grace_s


def keyboard_buttons(held: Sequence[str]) -> list[bool]:
    """The ``buttons`` list the page sends for the held key codes (for tests and bots)."""
    unknown = [k for k in held if k not in KEYBOARD_KEYS]
    if unknown:
        raise ValueError(f"unknown key codes {unknown}; known: {list(KEYBOARD_KEYS)}")
    return [k in held for k in KEYBOARD_KEYS]
