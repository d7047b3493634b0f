"""Device → action: what an :class:`~app.input.channel.InputSample` asks of the task.

All results go through :func:`sim.actions.sanitize_action`.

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

:class:`BrowserInput` is the study runner's input source over a session's channel.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from app.input.channel import InputChannel, InputSample
from sim.actions import sanitize_action

if TYPE_CHECKING:  # study.runner loads the simulators: only its types here
    from study.runner import InputSample as RunnerSample
    from study.runner import TrialPlan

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


def _undz(a: float, dead: float) -> float:
    """The stick position that :func:`_dz` maps to ``a`` (0 for 0)."""
    if a == 0.0:
        return 0.0
    return math.copysign(dead + abs(a) * (1.0 - dead), a)


def gamepad_state_for(
    action: np.ndarray, heading_deg: float = 0.0
) -> tuple[list[float], list[float]]:
    """The standard-gamepad ``(axes, buttons)`` whose action (:func:`action_for`, with the
    view heading ``heading_deg`` for the arm) is ``action``: the inverse of the gamepad map,
    with analogue values on the D-pad and trigger buttons. What a scripted expert's fake
    gamepad sends to record demonstrations through the browser (``disco bench demos``)."""
    a = sanitize_action(action, len(np.atleast_1d(action)))
    d = GAMEPAD_DEADZONE
    axes = [0.0, 0.0, 0.0, 0.0]
    buttons = [0.0] * 17
    if len(a) == 2:
        axes[0] = -_undz(float(a[0]), d)
        axes[3] = -_undz(float(a[1]), d)
        return axes, buttons
    if len(a) != 7:
        raise ValueError(f"no gamepad map for a {len(a)}-D action (known: 2 car, 7 arm)")
    v = view_to_world(a, -heading_deg) if heading_deg else a
    axes[1] = -_undz(float(v[0]), d)
    axes[0] = -_undz(float(v[1]), d)
    axes[3] = -_undz(float(v[2]), d)
    axes[2] = -_undz(float(v[5]), d)
    buttons[15], buttons[14] = max(float(v[3]), 0.0), max(-float(v[3]), 0.0)
    buttons[13], buttons[12] = max(float(v[4]), 0.0), max(-float(v[4]), 0.0)
    buttons[7], buttons[6] = max(float(v[6]), 0.0), max(-float(v[6]), 0.0)
    return axes, buttons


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

    def begin(self, plan: TrialPlan, obs: np.ndarray) -> None:
        """A trial starts: stale input from before it is ignored."""
        self.channel.clear()
        self._t_begin = self.channel.clock()

    def latest(self, obs: np.ndarray) -> RunnerSample:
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
