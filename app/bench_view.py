"""What the browser's 3-D view receives, counted in the browser: :class:`ViewCounter`.

``disco bench web`` attaches it to the participant's Playwright page before the page opens:
every websocket the page (its view iframe included) opens is watched, and each binary message
received is decoded as viser's wire format (:func:`app.bench_clients.viser_messages`). A
message holding a pose of one of the scene's bodies (``SetPositionMessage`` /
``SetOrientationMessage`` of a ``/disco/…`` node) is one *scene update delivered*, counted when
the page's event reached this process (Playwright hands events over while the caller waits in a
Playwright call, so the benchmark waits with ``page.wait_for_timeout``) and kept with the time
viser sent it (the message's own stamp). Camera moves and the
depth cue's nodes are not counted.

:class:`BrowserPad` is the page's fake gamepad (``window.__discoPad``, read by the init script
the benchmark installs), set every :data:`PAD_PERIOD_S` from here: viser sends only the poses
that changed, so the view must keep moving for its updates to be counted. On the intersection
it is :class:`app.bench_clients.CreepPad` at a faster creep (:data:`CREEP_M_S`, fed by the car's
poses this page received: it moves a few millimetres per update, far more than viser's
tolerance, and stays in its lane to the time limit); on the arm's tasks the left stick turns
in a circle, the gripper circling above the table.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np

from app.bench_clients import (
    CAR_NODE,
    NORTH,
    POSE_MESSAGES,
    SPEED_WINDOW_S,
    CreepPad,
    _wrap,
    viser_payload,
    yaw_of,
)

BODY_NODES = "/disco/"  # app.viewer.scene.ROOT's children: the scene's bodies
PAD_PERIOD_S = 0.1  # how often the page's fake gamepad is set
CREEP_M_S = 0.15  # the car's creep: 5 mm per 30 Hz update, at most ~0.25 m/s x the trial
CREEP_ACCEL_M_S2 = 0.1
ARM_STICK = 0.7  # the arm pad's stick deflection, turning once per ARM_TURN_S
ARM_TURN_S = 4.0

#: The page's gamepad: whatever the benchmark last set in ``window.__discoPad`` (before that:
#: full brake, right stick down).
FAKE_GAMEPAD = """
(() => {
  navigator.getGamepads = () => {
    const s = window.__discoPad || { axes: [0, 0, 0, 1], buttons: [] };
    const buttons = Array.from({ length: 17 }, (_, i) => {
      const v = Number(s.buttons[i] || 0);
      return { pressed: v >= 1, value: v };
    });
    return [{ id: "bench pad (STANDARD GAMEPAD)", index: 0, connected: true, mapping: "standard",
              timestamp: performance.now(), axes: s.axes, buttons }];
  };
})();
"""


class ViewCounter:
    """Scene updates the browser's view received, with their arrival times."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.times: list[float] = []  # when each scene update reached this process
        self.sent: list[float] = []  # when viser sent it (its server's perf_counter)
        self.sockets = 0
        self.messages = 0  # binary messages received on any of the page's websockets
        self.decode_errors = 0
        self.car_track: list[tuple[float, float, float]] = []  # (time, x, y) of the car
        self.car_yaw: float | None = None

    def attach(self, page: Any) -> None:
        """Watch every websocket ``page`` opens from now on."""
        page.on("websocket", self._on_socket)

    def _on_socket(self, ws: Any) -> None:
        self.sockets += 1
        ws.on("framereceived", self._on_frame)

    def _on_frame(self, payload: Any) -> None:
        now = time.monotonic()
        if not isinstance(payload, bytes | bytearray):
            return  # text: the input channel's acks
        self.messages += 1
        try:
            decoded = viser_payload(bytes(payload))
        except ValueError:
            self.decode_errors += 1
            return
        messages = [m for m in decoded.get("messages", ()) if isinstance(m, dict)]
        if any(
            m.get("type") in POSE_MESSAGES and str(m.get("name", "")).startswith(BODY_NODES)
            for m in messages
        ):
            with self._lock:
                self.times.append(now)
                self.sent.append(float(decoded.get("timestampSec", float("nan"))))
        for m in messages:
            if m.get("name") != CAR_NODE:
                continue
            if m.get("type") == "SetPositionMessage":
                x, y = (float(v) for v in m["position"][:2])
                self.car_track.append((now, x, y))
                del self.car_track[: max(0, len(self.car_track) - 200)]
            elif m.get("type") == "SetOrientationMessage":
                self.car_yaw = yaw_of(m["wxyz"])

    def car_speed(self, now: float) -> float:
        """The car's speed from the positions received over the last ``SPEED_WINDOW_S``."""
        track = [p for p in self.car_track if now - p[0] <= SPEED_WINDOW_S]
        if len(track) < 2 or track[-1][0] <= track[0][0]:
            return 0.0
        (t0, x0, y0), (t1, x1, y1) = track[0], track[-1]
        return math.hypot(x1 - x0, y1 - y0) / (t1 - t0)

    def window(self, t0: float, t1: float) -> dict[str, Any]:
        """Scene updates received in ``[t0, t1]`` (monotonic seconds): ``scene_updates``, their
        rate ``scene_updates_per_s`` and the gaps between the times viser sent them
        (``scene_update_gap_p50_ms`` / ``_p95_ms`` / ``_max_ms``: how evenly the updates the
        browser got were spread; the times they reached this process come in Playwright's
        bursts)."""
        if t1 <= t0:
            raise ValueError(f"the window must end after it starts ({t0} .. {t1})")
        with self._lock:
            kept = [(t, s) for t, s in zip(self.times, self.sent, strict=True) if t0 <= t <= t1]
        sent = np.array([s for _, s in kept], dtype=np.float64)
        gaps = np.diff(sent[np.isfinite(sent)]) * 1e3

        def pct(q: float) -> float | None:
            return round(float(np.percentile(gaps, q)), 1) if len(gaps) else None

        return {
            "scene_updates": len(kept),
            "scene_updates_per_s": round(len(kept) / (t1 - t0), 2),
            "scene_update_gap_p50_ms": pct(50.0),
            "scene_update_gap_p95_ms": pct(95.0),
            "scene_update_gap_max_ms": round(float(gaps.max()), 1) if len(gaps) else None,
        }


class BrowserPad:
    """The page's fake gamepad, driven from here (see the module docstring)."""

    def __init__(self, task: str, view: ViewCounter, started: float) -> None:
        from sim.intersection.world import IntersectionConfig

        self.task = task
        self.view = view
        self.started = started  # monotonic time of the trial's first control period
        self.creep: CreepPad | None = None
        if task == "intersection":
            cfg = IntersectionConfig()
            v = cfg.vehicle
            self.creep = CreepPad(
                brake_s=cfg.start.speed_max / (v.max_brake + v.drag) + 1.0,
                cruise_m_s=CREEP_M_S,
                hold_throttle=v.drag / v.max_accel,
                nudge=CREEP_ACCEL_M_S2 / v.max_accel,
            )

    @property
    def settle_s(self) -> float:
        """Seconds into the trial by which the view moves steadily."""
        if self.creep is None:
            return 0.0
        return self.creep.brake_s + CREEP_M_S / CREEP_ACCEL_M_S2 + SPEED_WINDOW_S

    def state(self, now: float) -> dict[str, Any]:
        """The gamepad at ``now``: ``{"axes": [...], "buttons": [...]}``."""
        elapsed = now - self.started
        if self.creep is None:
            w = 2.0 * math.pi * elapsed / ARM_TURN_S
            return {"axes": [ARM_STICK * math.sin(w), ARM_STICK * math.cos(w), 0, 0], "buttons": []}
        yaw = self.view.car_yaw
        error = None if yaw is None else _wrap(yaw - NORTH)
        track = self.view.car_track
        unseen = now - track[-1][0] if track else 0.0
        axes, buttons = self.creep.state(elapsed, error, self.view.car_speed(now), unseen)
        return {"axes": axes, "buttons": [float(b) for b in buttons]}

    def drive(self, page: Any, until: float) -> None:
        """Set the page's gamepad every :data:`PAD_PERIOD_S` until ``until`` (monotonic);
        waiting in Playwright, so the page's websocket events reach the counter meanwhile."""
        while True:
            now = time.monotonic()
            if now >= until:
                return
            page.evaluate("s => { window.__discoPad = s; }", self.state(now))
            page.wait_for_timeout(1e3 * min(PAD_PERIOD_S, max(0.0, until - time.monotonic())))
