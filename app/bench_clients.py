"""Headless participants for ``disco bench web --participants N``: protocol-level clients that
do over the network what the participant page does in a browser, without rendering.

One :class:`Participant` per link, all on one asyncio loop in the benchmark's process:

* **HTTP pages**, as ``app/static/participant.js`` and the forms drive them: the link (consent
  page) and its stylesheets and scripts, ``POST consent`` (``agree=yes``), the instructions
  page, ``POST instructions``, the live page (its ``data-*`` attributes name the input
  websocket, the viewer URL, the status and begin endpoints), then ``GET api/status`` every
  :data:`POLL_S` for the whole trial, and ``POST api/begin`` (the Start button) once the 3-D
  view has its scene. State-changing requests carry the page's ``Origin``, as a browser's do.
* **The input websocket** ``/input/{token}``: one JSON frame ``{"seq", "t", "axes", "buttons",
  "device"}`` per tick of :func:`send_inputs` (100 Hz, as ``app/static/input.js``), the state
  of a scripted gamepad (:class:`CreepPad`); a frame is skipped, as the page skips it, while the
  socket's send buffer is backed up. The server's acknowledgements are read and counted.
* **The viser websocket** ``/view/{token}`` on the view origin (through the app's proxy, with
  viser's ``viser-v<version>`` subprotocol), after fetching the viewer page there as the iframe
  does. Each server message is viser's wire format — 8 + 8 bytes of sizes, a zstd-compressed
  msgpack ``{"messages": [...]}``, raw buffers — and is decoded to count its message types: a
  websocket message holding a body's pose (``SetPositionMessage`` / ``SetOrientationMessage``)
  is one *scene update delivered*; camera moves are counted apart. Once the connect replay ends
  (``ReplayDoneMessage``) the client reports its camera (``ViewerCameraMessage``) as the
  browser's viewer does, so the server's chase camera has a client to move.

Why the pad creeps instead of braking: viser sends a pose only when it changed (beyond a
relative 1e-5), so a braked, stopped car would deliver no scene updates at all.
:class:`CreepPad` brakes until the car has surely stopped, then keeps it at a few centimetres
per second by cruise control on what the view shows (a gap in the input that stops the car is
made up for), holding its heading on the lane: every control period moves the car, and it
stays in its start lane, short of the box, until the trial's time limit.
"""

from __future__ import annotations

import asyncio
import contextlib
import html
import json
import math
import re
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import httpx
import msgspec
import zstandard
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed, WebSocketException

from app.input.mapping import GAMEPAD_DEADZONE
from app.proxy import UPSTREAM_MAX_SIZE, VISER_SUBPROTOCOL
from app.viewer.scene import ROOT

INPUT_HZ = 100.0  # the page's send rate (app/static/input.js)
POLL_S = 0.25  # the page's status poll (app/static/participant.js POLL_MS)
SEND_BUFFER_LIMIT = 16384  # bytes queued on the socket above which a frame is skipped (input.js)
GAMEPAD_BUTTONS = 17  # a standard-mapping pad; 6 = LT (brake), 7 = RT (throttle)
POSE_MESSAGES = frozenset({"SetPositionMessage", "SetOrientationMessage"})
VIEWPORT = (1100, 650)  # the camera size the client reports (bench_web's browser viewport)
CAR_NODE = f"{ROOT}/car"  # the intersection's car in the viewer (app.viewer.scene)
NORTH = math.pi / 2  # the start lane's heading
MIN_CRUISE_M_S = 0.01  # viser drops a pose within rtol 1e-5 of the last (~0.5 mm here)
MAX_CRUISE_M_S = 0.02
SLOW_DOWN_AT = 1.5  # × the cruise speed: the pad decelerates above it
CRUISE_ACCEL_M_S2 = 0.01  # the pad's gentle speed changes
SPEED_WINDOW_S = 1.5  # the car's speed: its view's positions over this long
BLIND_ACCEL_S = 4.0  # the pad speeds up this long at most while the view shows no move


class ParticipantError(RuntimeError):
    """A participant could not follow the page flow (the server said no, a page was wrong)."""


# idle connections closed before the server's keep-alive timeout (uvicorn's: 5 s) can close
# them under a request in flight
_LIMITS = httpx.Limits(keepalive_expiry=2.0)

# what a status poll survives (and tries again a poll later, as the page does)
_RETRIED = (httpx.HTTPError, ValueError, OSError, ParticipantError, WebSocketException)


# ----------------------------------------------------------------------------- the device
@dataclass(frozen=True)
class CreepPad:
    """A scripted standard gamepad for the intersection (see the module docstring).

    Full brake (right stick down) until ``brake_s`` into the trial — the fastest start speed
    has come to rest by then — then cruise control on the right trigger: ``hold_throttle``
    exactly cancels the rolling drag, and ``nudge`` more (less) accelerates (decelerates)
    gently while the car's speed, as its view shows it, is under ``cruise_m_s`` (over
    ``SLOW_DOWN_AT`` × ``cruise_m_s``). A car the view shows still — its pose not sent since
    it stopped, after a gap in the input for instance — speeds up again. Once the car has
    stopped, the left stick holds its heading on the lane (north) from the heading its view
    last showed, so the creep stays in the lane for as long as the trial runs.
    """

    brake_s: float
    cruise_m_s: float
    hold_throttle: float
    nudge: float
    heading_gain: float = 10.0  # steering command per radian of heading error

    @classmethod
    def for_trial(cls, time_limit_s: float, room_m: float = 30.0) -> CreepPad:
        """The pad for a trial of ``time_limit_s``: a cruise speed at which the car covers at
        most ``room_m`` of its start lane (it starts farther than that before the box) and
        moves enough every period for viser to send its pose (:data:`MIN_CRUISE_M_S`)."""
        from sim.intersection.world import IntersectionConfig

        cfg = IntersectionConfig()
        v = cfg.vehicle
        brake_s = cfg.start.speed_max / (v.max_brake + v.drag) + 1.0
        cruise = min(MAX_CRUISE_M_S, room_m / (SLOW_DOWN_AT * max(1e-9, time_limit_s)))
        if cruise < MIN_CRUISE_M_S:
            raise ValueError(
                f"a trial of {time_limit_s:g} s is too long for the scripted pad: its car "
                f"would leave its lane or move too little for viser to send its pose"
            )
        return cls(
            brake_s=brake_s,
            cruise_m_s=cruise,
            hold_throttle=v.drag / v.max_accel,
            nudge=CRUISE_ACCEL_M_S2 / v.max_accel,
        )

    @property
    def settle_s(self) -> float:
        """Seconds into the trial by which the car cruises (braked, then sped up)."""
        return self.brake_s + self.cruise_m_s / CRUISE_ACCEL_M_S2 + SPEED_WINDOW_S

    def state(
        self,
        elapsed_s: float | None,
        heading_error: float | None = None,
        speed_m_s: float = 0.0,
        unseen_s: float = 0.0,
    ) -> tuple[list[float], list[bool | float]]:
        """``(axes, buttons)`` at ``elapsed_s`` into the trial (``None``: not running yet);
        ``heading_error``: the car's heading minus north, radians (positive: turned left);
        ``speed_m_s``: the car's speed as its view shows it; ``unseen_s``: how long the view has
        shown no move (blind, the pad speeds up for :data:`BLIND_ACCEL_S` at most: a view that
        stopped arriving must not run the car off the road)."""
        buttons: list[bool | float] = [False] * GAMEPAD_BUTTONS
        if elapsed_s is None or elapsed_s < self.brake_s:
            return [0.0, 0.0, 0.0, 1.0], buttons  # no steering at speed: the view lags
        steer = 0.0
        if heading_error is not None:
            u = max(-1.0, min(1.0, self.heading_gain * heading_error))  # right turn: u > 0
            if u:  # through the page's deadzone: the mapping rescales it back to u
                steer = math.copysign(GAMEPAD_DEADZONE + (1.0 - GAMEPAD_DEADZONE) * abs(u), u)
        throttle = self.hold_throttle
        if speed_m_s < self.cruise_m_s:
            throttle += self.nudge if unseen_s < BLIND_ACCEL_S else 0.0
        elif speed_m_s > SLOW_DOWN_AT * self.cruise_m_s:
            throttle -= self.nudge
        buttons[7] = throttle
        return [steer, 0.0, 0.0, 0.0], buttons


# ----------------------------------------------------------------------------- viser's wire
_zstd = zstandard.ZstdDecompressor()


def viser_messages(data: bytes) -> list[dict[str, Any]]:
    """The messages (dicts with their ``type``) of one server → client websocket message of
    viser (see the module docstring); ``ValueError`` on a malformed one."""
    messages = viser_payload(data).get("messages", ())
    return [m for m in messages if isinstance(m, dict)]


def viser_payload(data: bytes) -> dict[str, Any]:
    """The decoded payload of one server → client websocket message of viser: its
    ``messages`` and ``timestampSec`` (the server's ``time.perf_counter()`` when it was sent);
    ``ValueError`` on a malformed one."""
    if len(data) < 16:
        raise ValueError(f"a viser message has a 16-byte header, got {len(data)} bytes")
    size = int.from_bytes(data[0:8], "little")
    packed = int.from_bytes(data[8:16], "little")
    if 16 + packed > len(data):
        raise ValueError("a viser message shorter than its header says")
    try:
        inner = _zstd.decompress(data[16 : 16 + packed], max_output_size=size)
        payload = msgspec.msgpack.decode(inner)
    except (zstandard.ZstdError, msgspec.DecodeError) as exc:
        raise ValueError(f"undecodable viser message: {exc}") from exc
    return payload if isinstance(payload, dict) else {}


def yaw_of(wxyz: Any) -> float:
    """The heading (rotation about +z, radians) of a ``(w, x, y, z)`` quaternion."""
    w, x, y, z = (float(v) for v in wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def camera_message(position: list[float], look_at: list[float]) -> bytes:
    """The ``ViewerCameraMessage`` a browser's viewer sends (msgpack, no compression): its
    camera at ``position`` looking at ``look_at`` with +z up (OpenCV axes: +z forward, -y up)."""
    px, py, pz = (float(v) for v in position)
    lx, ly, lz = (float(v) for v in look_at)
    z = _unit((lx - px, ly - py, lz - pz)) or (0.0, 1.0, 0.0)
    # y: minus the world's up (+z) without its part along the view direction
    y = _unit((z[2] * z[0], z[2] * z[1], z[2] * z[2] - 1.0)) or (0.0, -1.0, 0.0)
    x = (y[1] * z[2] - y[2] * z[1], y[2] * z[0] - y[0] * z[2], y[0] * z[1] - y[1] * z[0])
    width, height = VIEWPORT
    return msgspec.msgpack.encode(
        {
            "type": "ViewerCameraMessage",
            "wxyz": list(_quat_of_columns(x, y, z)),
            "position": [px, py, pz],
            "fov": math.radians(50.0),
            "near": 0.01,
            "far": 1000.0,
            "image_height": height,
            "image_width": width,
            "look_at": [lx, ly, lz],
            "up_direction": [0.0, 0.0, 1.0],
        }
    )


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float] | None:
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return None if n < 1e-9 else (v[0] / n, v[1] / n, v[2] / n)


def _quat_of_columns(x: Any, y: Any, z: Any) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of the rotation matrix with columns ``x, y, z``."""
    m00, m01, m02 = x[0], y[0], z[0]
    m10, m11, m12 = x[1], y[1], z[1]
    m20, m21, m22 = x[2], y[2], z[2]
    trace = m00 + m11 + m22
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


# ----------------------------------------------------------------------------- a participant
@dataclass
class Counts:
    """What one participant's clients saw (monotonic counters; read them twice for rates)."""

    inputs_sent: int = 0
    inputs_skipped: int = 0  # backed-up socket (as the page skips)
    acks: int = 0
    polls: int = 0
    poll_errors: int = 0
    view_messages: int = 0
    view_bytes: int = 0
    scene_updates: int = 0  # view messages with a body's pose
    camera_updates: int = 0
    camera_reports: int = 0  # ViewerCameraMessage sent
    decode_errors: int = 0
    message_types: Counter[str] = field(default_factory=Counter)
    update_times: list[float] = field(default_factory=list)  # monotonic arrival, pose messages
    poll_latencies: list[tuple[float, float]] = field(default_factory=list)  # (answered, s)


_DATA_ATTR = re.compile(r'data-([a-z-]+)="([^"]*)"')
_FORM = re.compile(r'<form[^>]*action="([^"]+)"', re.I)
_ASSETS = re.compile(r'(?:src|href)="(/static/[^"]+)"')


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _origin(url: str) -> str:
    u = urlsplit(url)
    return f"{u.scheme}://{u.netloc}"


class Participant:
    """One headless participant following ``link`` (see the module docstring)."""

    def __init__(self, code: str, link: str, pad: CreepPad) -> None:
        self.code = code
        self.link = link
        self.pad = pad
        self.origin = _origin(link)
        self.path = urlsplit(link).path
        self.page: dict[str, str] = {}  # the live page's data-* attributes
        self.counts = Counts()
        self.status: dict[str, Any] = {}
        self.status_at = 0.0
        self.error: str | None = None
        self.scene_ready = asyncio.Event()
        self.car_yaw: float | None = None  # from the view's last car orientation
        self._car_track: deque[tuple[float, float, float]] = deque(maxlen=64)  # t, x, y
        self._car_speed = 0.0
        self.view_closed: str | None = None  # the view socket's close code and reason
        self._http: httpx.AsyncClient | None = None
        self._input: ClientConnection | None = None
        self._view: ClientConnection | None = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._seq = 0
        self._assets: set[str] = set()

    # --- pages
    async def _get_page(self, path: str) -> str:
        assert self._http is not None
        r = await self._http.get(path)
        if r.status_code != 200:
            raise ParticipantError(f"GET {path}: {r.status_code} {r.text[:200]}")
        for asset in _ASSETS.findall(r.text):  # a browser fetches these once, then caches
            if asset not in self._assets:
                self._assets.add(asset)
                await self._http.get(asset)
        return r.text

    async def _post(self, path: str, data: dict[str, str] | None = None) -> httpx.Response:
        assert self._http is not None
        r = await self._http.post(
            path, data=data, headers={"Origin": self.origin, "Accept": "application/json"}
        )
        if r.status_code not in (200, 303):
            raise ParticipantError(f"POST {path}: {r.status_code} {r.text[:200]}")
        return r

    async def open(self) -> None:
        """Consent, instructions, the live page: as far as the page with the Start button."""
        self._http = httpx.AsyncClient(base_url=self.origin, timeout=60.0, limits=_LIMITS)
        for _ in range(8):
            text = await self._get_page(self.path)
            attrs = dict(_DATA_ATTR.findall(text[: text.find(">", text.find("<body")) + 1]))
            forms = [html.unescape(a) for a in _FORM.findall(text)]
            if attrs.get("step") == "trial":
                self.page = {k: html.unescape(v) for k, v in attrs.items()}
                return
            if any(f.endswith("/consent") for f in forms):
                await self._post(f"{self.path}/consent", {"agree": "yes"})
            elif any(f.endswith("/instructions") for f in forms):
                await self._post(f"{self.path}/instructions")
            else:
                raise ParticipantError(f"unexpected page for {self.code}: forms {forms}, {attrs}")
        raise ParticipantError(f"{self.code} never reached the live page")

    # --- sockets
    async def connect(self) -> None:
        """Open the input websocket and start polling the status and watching the view."""
        ws_url = "ws" + self.origin[4:] + self.page["input"]
        self._input = await ws_connect(ws_url, origin=self.origin)  # type: ignore[arg-type]
        self._tasks = [
            asyncio.create_task(self._read_acks()),
            asyncio.create_task(self._poll()),
        ]

    async def _read_acks(self) -> None:
        assert self._input is not None
        with contextlib.suppress(ConnectionClosed):
            async for msg in self._input:
                try:
                    if json.loads(msg).get("type") == "stats":
                        self.counts.acks += 1
                except (ValueError, AttributeError):
                    pass

    async def _poll(self) -> None:
        assert self._http is not None
        while True:
            try:
                asked = time.monotonic()
                r = await self._http.get(
                    self.page["status"], headers={"Accept": "application/json"}
                )
                if r.status_code == 200:
                    self.status, self.status_at = r.json(), time.monotonic()
                    self.counts.polls += 1
                    self.counts.poll_latencies.append((self.status_at, self.status_at - asked))
                    if self.status.get("viewer") and self._view is None:
                        self._view = await self._open_view()
                        self._tasks.append(asyncio.create_task(self._watch_view()))
                else:
                    self.counts.poll_errors += 1
            except _RETRIED as exc:
                self.counts.poll_errors += 1  # the page retries; so does this
                self.error = f"status poll: {exc!r}"
            await asyncio.sleep(POLL_S)

    async def _open_view(self) -> ClientConnection:
        view_url = self.page["view"]
        if view_url.startswith("/"):
            view_url = self.origin + view_url
        view_origin = _origin(view_url)
        async with httpx.AsyncClient(timeout=60.0, limits=_LIMITS) as http:  # the iframe's
            r = await http.get(view_url)
            if r.status_code != 200:
                raise ParticipantError(f"GET {view_url}: {r.status_code}")
        ws_url = "ws" + view_url[4:].rstrip("/")
        return await ws_connect(
            ws_url,
            origin=view_origin,  # type: ignore[arg-type]
            subprotocols=[VISER_SUBPROTOCOL],  # type: ignore[list-item]
            max_size=UPSTREAM_MAX_SIZE,
        )

    async def _watch_view(self) -> None:
        ws = self._view
        assert ws is not None
        try:
            await self._read_view(ws)
        except ConnectionClosed:
            pass
        except Exception as exc:  # reported in the session's object, never silently lost
            self.error = f"view: {exc!r}"
            raise
        finally:
            self.view_closed = f"{ws.close_code} {ws.close_reason or ''}".strip()

    async def _read_view(self, ws: ClientConnection) -> None:
        """Count what the view receives; report the camera as a browser's viewer does."""
        c = self.counts
        pos: Any = None
        look: Any = None
        async for msg in ws:
            now = time.monotonic()
            if not isinstance(msg, bytes):
                continue
            c.view_messages += 1
            c.view_bytes += len(msg)
            try:
                messages = viser_messages(msg)
            except ValueError:
                c.decode_errors += 1
                continue
            types = [m.get("type", "?") for m in messages]
            c.message_types.update(types)
            if POSE_MESSAGES.intersection(types):
                c.scene_updates += 1
                c.update_times.append(now)
            moved = False
            for m in messages:
                kind = m.get("type")
                if kind == "SetOrientationMessage" and m.get("name") == CAR_NODE:
                    self.car_yaw = yaw_of(m["wxyz"])
                elif kind == "SetPositionMessage" and m.get("name") == CAR_NODE:
                    x, y = (float(v) for v in m["position"][:2])
                    self._car_track.append((now, x, y))
                    self._car_speed = self._speed_over_track(now)
                elif kind == "SetCameraPositionMessage":
                    pos, moved = m["position"], True
                elif kind == "SetCameraLookAtMessage":
                    look, moved = m["look_at"], True
            c.camera_updates += moved
            done = "ReplayDoneMessage" in types
            if done or (moved and self.scene_ready.is_set()):
                await ws.send(camera_message(pos or [0, -10, 5], look or [0, 0, 0]))
                c.camera_reports += 1
            if done:
                self.scene_ready.set()

    async def begin(self) -> None:
        """The Start button: ``POST api/begin``."""
        await self._post(self.page["begin"])

    # --- input
    def car_speed(self, now: float) -> float:
        """The car's speed from its view's positions over the last :data:`SPEED_WINDOW_S`
        (0 when the view sent fewer than two: stopped, or too slow to be sent)."""
        if not self._car_track or now - self._car_track[-1][0] > SPEED_WINDOW_S:
            return 0.0
        return self._car_speed

    def _speed_over_track(self, now: float) -> float:
        track = [p for p in self._car_track if now - p[0] <= SPEED_WINDOW_S]
        if len(track) < 2 or track[-1][0] <= track[0][0]:
            return 0.0
        (t0, x0, y0), (t1, x1, y1) = track[0], track[-1]
        return math.hypot(x1 - x0, y1 - y0) / (t1 - t0)

    def elapsed_s(self) -> float | None:
        """Seconds into the running trial, from the last status poll (None: not running)."""
        run = self.status.get("run") or {}
        if run.get("phase") != "running" or run.get("elapsed_s") is None:
            return None
        return float(run["elapsed_s"]) + (time.monotonic() - self.status_at)

    async def send_input(self) -> None:
        """One input frame of the pad's current state (skipped while the socket is backed up)."""
        ws = self._input
        if ws is None:
            return
        transport = ws.transport
        if transport is not None and transport.get_write_buffer_size() > SEND_BUFFER_LIMIT:
            self.counts.inputs_skipped += 1
            return
        error = None if self.car_yaw is None else _wrap(self.car_yaw - NORTH)
        now = time.monotonic()
        unseen = now - self._car_track[-1][0] if self._car_track else 0.0
        axes, buttons = self.pad.state(self.elapsed_s(), error, self.car_speed(now), unseen)
        frame = {
            "seq": self._seq,
            "t": time.time() * 1e3,
            "axes": axes,
            "buttons": buttons,
            "device": "gamepad",
        }
        try:
            await ws.send(json.dumps(frame))
        except ConnectionClosed:
            return
        self._seq += 1
        self.counts.inputs_sent += 1

    async def close(self) -> None:
        """Close the sockets and the HTTP client; stop the tasks."""
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        for ws in (self._input, self._view):
            if ws is not None:
                with contextlib.suppress(Exception):
                    await ws.close()
        if self._http is not None:
            await self._http.aclose()


async def send_inputs(participants: list[Participant], stop: asyncio.Event) -> int:
    """Every participant's input at :data:`INPUT_HZ` from one ticker until ``stop``; returns how
    many ticks came late by more than a period (the ticker then skips ahead, as a page's timer
    does)."""
    period = 1.0 / INPUT_HZ
    late = 0
    next_t = time.monotonic()
    while not stop.is_set():
        for p in participants:
            await p.send_input()
        next_t += period
        delay = next_t - time.monotonic()
        if delay < -period:
            late += 1
            next_t = time.monotonic()
        else:
            await asyncio.sleep(max(0.0, delay))
    return late
