"""N cars on the intersection, stepped together: kinematic bicycle + outcome detectors.

Vehicle model (kinematic bicycle about the centre of mass, as in MetaDrive's dimensions):
``l_f`` = 1.05 m, ``l_r`` = 1.42 m, slip angle ``β = atan(l_r / (l_f + l_r) · tan δ)``,
``ẋ = v cos(ψ + β)``, ``ẏ = v sin(ψ + β)``, ``ψ̇ = v sin β / l_r``, integrated each ``dt`` = 0.1 s
with the mean of the old and new speed. Action ``u = (steer, throttle)`` in [-1, 1]², after
:func:`sim.actions.sanitize_action`: the commanded steering angle is ``steer · 40°`` (positive
turns left) and, as in MetaDrive, the wheels take it at once (``steer_rate_deg_s`` can set a
rate limit; the default None has none); ``throttle > 0`` accelerates at up to 3.5 m/s²,
``throttle < 0`` brakes at up to 7 m/s², with a 0.3 m/s² rolling/air drag; speed stays in
[0, 80 km/h] (no reversing).

The step runs in numpy, or in C kernels (:mod:`sim.intersection.kernels`: the bicycle step,
and footprint, exit and range sensor in one pass) that compute the same floats and are used
only where checked bit-identical on this machine; both give the same trajectories.

Outcomes, checked after every step, in this precedence: **crash** (the car's footprint rectangle
touches off-road space, a kerb or a solid line: road edges and the centre lines outside the box) >
**success** (the centre of mass is in the goal's exit region) / **wrong** (in another goal's) >
**timeout** (``time_limit_s`` elapsed, default 30 s). A car
that has finished is frozen: state, outcome and time no longer change and its actions are ignored.

Observation (goal-free, fixed order, :data:`OBS_FIELDS`): centre-of-mass position ``x``, ``y``
(m, intersection frame: x east, y north, origin at the centre of the box), ``cos_yaw``,
``sin_yaw`` (heading, 0 = east), ``speed`` (m/s, >= 0) and ``steer`` (the current wheel angle as
a fraction of the 40° limit, in [-1, 1]: the steering last applied, as in MetaDrive's state
observation; with a rate limit it is the lagging wheel angle), then a range sensor like
MetaDrive's side detector: ``range_r90 … range_l90``, the distance (m, capped at
``RANGE_MAX_M`` = 20 m) from the centre of mass along rays at
-90° … +90° from the heading to the nearest solid line (road edge, kerb or solid centre line).
Why: positions span ±60 m, so after min/max normalization a 0.3 m drift in a 3.5 m lane is
0.5 % of the range and a learned policy hardly sees it. (The policy trained without the
ranges drifted off the road in every autonomous episode, but it also had a lower learning
rate and fewer steps; the sensor's own share of the fix was not isolated.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from sim.actions import ActionShapeError, sanitize_action
from sim.outcome import EpisodeMetrics, Outcome
from sim.scene import Body, Geom, Poses, SceneDescription

from .geometry import (
    GOALS,
    RANGE_ANGLES_DEG,
    IntersectionConfigError,
    IntersectionError,
    IntersectionGeometry,
    RoadConfig,
    goal_indices,
)
from .kernels import load_library


def _range_field(angle: float) -> str:
    side = "r" if angle < 0 else "l" if angle > 0 else ""
    return f"range_{side}{abs(int(angle))}"


CAR_FIELDS: tuple[str, ...] = ("x", "y", "cos_yaw", "sin_yaw", "speed", "steer")
RANGE_FIELDS: tuple[str, ...] = tuple(_range_field(a) for a in RANGE_ANGLES_DEG)
OBS_FIELDS: tuple[str, ...] = CAR_FIELDS + RANGE_FIELDS
ACTION_FIELDS: tuple[str, ...] = ("steer", "throttle")
OBS_DIM = len(OBS_FIELDS)
ACTION_DIM = len(ACTION_FIELDS)
_RUNNING, _TIMEOUT, _SUCCESS, _WRONG, _CRASH = (
    np.int8(o)
    for o in (Outcome.RUNNING, Outcome.TIMEOUT, Outcome.SUCCESS, Outcome.WRONG, Outcome.CRASH)
)


@dataclass(frozen=True)
class VehicleConfig:
    """Kinematic bicycle and footprint (dimensions of MetaDrive's default car)."""

    l_f: float = 1.05  # centre of mass to front axle
    l_r: float = 1.42  # centre of mass to rear axle
    length: float = 4.5  # footprint (equal overhangs front and rear)
    width: float = 1.85
    height: float = 1.2  # drawing only
    max_steer_deg: float = 40.0
    steer_rate_deg_s: float | None = None  # None: the wheels take the command at once
    max_speed_kmh: float = 80.0
    max_accel: float = 3.5  # m/s² at full throttle
    max_brake: float = 7.0  # m/s² at full brake
    drag: float = 0.3  # m/s² of deceleration when coasting

    def __post_init__(self) -> None:
        for name in ("l_f", "l_r", "width", "height", "max_steer_deg", "max_speed_kmh"):
            if not getattr(self, name) > 0:
                raise IntersectionConfigError(
                    f"vehicle.{name} must be > 0, got {getattr(self, name)}"
                )
        for name in ("max_accel", "max_brake", "drag"):
            if not getattr(self, name) >= 0:
                raise IntersectionConfigError(
                    f"vehicle.{name} must be >= 0, got {getattr(self, name)}"
                )
        if self.length < self.l_f + self.l_r:
            raise IntersectionConfigError("vehicle.length must be at least the wheelbase")
        if not 0 < self.max_steer_deg < 90:
            raise IntersectionConfigError("vehicle.max_steer_deg must be in (0, 90)")
        if self.steer_rate_deg_s is not None and not self.steer_rate_deg_s > 0:
            raise IntersectionConfigError("vehicle.steer_rate_deg_s must be > 0 or None")

    @property
    def max_steer(self) -> float:
        return math.radians(self.max_steer_deg)

    @property
    def max_speed(self) -> float:
        return self.max_speed_kmh / 3.6

    @property
    def wheelbase(self) -> float:
        return self.l_f + self.l_r

    @property
    def box_offset(self) -> float:
        """Footprint centre ahead of the centre of mass (negative: behind)."""
        return 0.5 * (self.l_f - self.l_r)

    @property
    def min_turn_radius(self) -> float:
        """Radius the centre of mass runs on at full lock."""
        beta = math.atan(self.l_r / self.wheelbase * math.tan(self.max_steer))
        return self.l_r / math.sin(beta)


@dataclass(frozen=True)
class StartConfig:
    """Where a car starts: south road, right lane, heading north, with seeded uniform jitter."""

    distance_to_box: float = 45.0  # of the centre of mass, before jitter
    longitudinal_jitter: float = 2.0  # ± m
    lateral_jitter: float = 0.3  # ± m within the lane
    heading_jitter_deg: float = 3.0  # ± degrees
    speed_min: float = 3.0  # m/s
    speed_max: float = 8.0

    def __post_init__(self) -> None:
        for name in ("longitudinal_jitter", "lateral_jitter", "heading_jitter_deg", "speed_min"):
            if not getattr(self, name) >= 0:
                raise IntersectionConfigError(
                    f"start.{name} must be >= 0, got {getattr(self, name)}"
                )
        if self.speed_max < self.speed_min:
            raise IntersectionConfigError("start.speed_max must be >= start.speed_min")
        if self.distance_to_box - self.longitudinal_jitter <= 0:
            raise IntersectionConfigError("start: the car must start before the box")


@dataclass(frozen=True)
class IntersectionConfig:
    """Everything that defines the intersection task."""

    road: RoadConfig = field(default_factory=RoadConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    start: StartConfig = field(default_factory=StartConfig)
    dt: float = 0.1
    time_limit_s: float = 30.0

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise IntersectionConfigError(f"dt must be > 0, got {self.dt}")
        if not self.time_limit_s >= self.dt:
            raise IntersectionConfigError(
                f"time_limit_s must be >= dt ({self.dt}), got {self.time_limit_s}"
            )

    @property
    def max_steps(self) -> int:
        return int(round(self.time_limit_s / self.dt))


class WorldStep(NamedTuple):
    """What :meth:`IntersectionWorld.step` returns."""

    obs: np.ndarray  # (N, OBS_DIM)
    outcomes: np.ndarray  # (N,) int8 Outcome values
    finished: np.ndarray  # (N,) bool: cars whose episode ended on this step


class IntersectionWorld:
    """``n`` independent cars, each with its own goal, outcome and clock, stepped in one call."""

    def __init__(self, n: int, config: IntersectionConfig | None = None):
        if not isinstance(n, int | np.integer) or n < 1:
            raise IntersectionError(f"need at least one car, got n={n!r}")
        self.n = int(n)
        self.config = config or IntersectionConfig()
        self.geometry = IntersectionGeometry.build(self.config.road)
        v = self.config.vehicle
        self._half_len = 0.5 * v.length
        self._half_wid = 0.5 * v.width
        self._check_start()
        self.x = np.zeros(self.n)
        self.y = np.zeros(self.n)
        self.yaw = np.zeros(self.n)
        self.speed = np.zeros(self.n)
        self.steer = np.zeros(self.n)  # wheel angle, rad
        self.goal_idx = np.zeros(self.n, dtype=np.int64)
        self.outcome = np.zeros(self.n, dtype=np.int8)
        self.steps = np.zeros(self.n, dtype=np.int64)
        self.reached = np.full(self.n, -1, dtype=np.int64)  # exit region reached, GOALS index
        self._ready = False

    # ------------------------------------------------------------------ set-up
    def _start_pose(self, u: np.ndarray) -> tuple[np.ndarray, ...]:
        s = self.config.start
        g = self.geometry
        lane = g.lanes[g.start_lane]
        x0, y_box = lane[1]
        lon = s.distance_to_box + s.longitudinal_jitter * (2 * u[:, 0] - 1)
        lat = s.lateral_jitter * (2 * u[:, 1] - 1)
        yaw = math.pi / 2 + math.radians(s.heading_jitter_deg) * (2 * u[:, 2] - 1)
        speed = s.speed_min + (s.speed_max - s.speed_min) * u[:, 3]
        return x0 + lat, y_box - lon, yaw, speed

    def _check_start(self) -> None:
        corners = np.array(np.meshgrid([0.0, 1.0], [0.0, 1.0], [0.0, 1.0])).reshape(3, -1).T
        u = np.concatenate([corners, np.zeros((len(corners), 1))], axis=1)
        x, y, yaw, _ = self._start_pose(u)
        if self._hits(x, y, np.cos(yaw), np.sin(yaw)).any():
            raise IntersectionConfigError(
                "start jitter can put the car on a line or off the road; reduce it"
            )

    def reset(
        self, goals: str | Sequence[str] | np.ndarray, seed: int | Sequence[int] | None = None
    ) -> np.ndarray:
        """Start every car again towards ``goals`` (one name per car, or one for all).

        ``seed``: an int (or None) seeds one generator for the whole batch; a sequence of ``n``
        ints gives car ``i`` its own generator ``default_rng(seed[i])``, exactly as
        :class:`~sim.intersection.IntersectionEnv` does with ``reset(seed=seed[i])``.
        """
        self.goal_idx = goal_indices(goals, self.n)
        if seed is None or isinstance(seed, int | np.integer):
            u = np.random.default_rng(seed).random((self.n, 4))
        else:
            seeds = list(seed)
            if len(seeds) != self.n:
                raise IntersectionError(f"expected {self.n} seeds, got {len(seeds)}")
            u = np.stack([np.random.default_rng(int(s)).random(4) for s in seeds])
        self.x, self.y, self.yaw, self.speed = self._start_pose(u)
        self.steer = np.zeros(self.n)
        self.outcome = np.zeros(self.n, dtype=np.int8)
        self.steps = np.zeros(self.n, dtype=np.int64)
        self.reached = np.full(self.n, -1, dtype=np.int64)
        self._ready = True
        return self.observation()

    def place(
        self, i: int, x: float, y: float, yaw: float, speed: float = 0.0, steer: float = 0.0
    ) -> None:
        """Put car ``i`` at a given state (scripted scenarios, replays, detector checks).

        ``steer`` is a fraction of the steering limit, as in the observation. The car counts as
        running again (its clock keeps going); outcomes are evaluated at the next :meth:`step`.
        """
        if not self._ready:
            raise RuntimeError("IntersectionWorld.place called before reset")
        if not 0 <= i < self.n:
            raise IntersectionError(f"car index {i} out of range for {self.n} cars")
        values = np.array([x, y, yaw, speed, steer], dtype=np.float64)
        if not np.isfinite(values).all():
            raise IntersectionError(f"non-finite state {values.tolist()}")
        if speed < 0 or abs(steer) > 1:
            raise IntersectionError("speed must be >= 0 and steer in [-1, 1]")
        self.x[i], self.y[i], self.speed[i] = x, y, speed
        self.yaw[i] = (yaw + math.pi) % (2 * math.pi) - math.pi
        self.steer[i] = steer * self.config.vehicle.max_steer
        self.outcome[i] = Outcome.RUNNING
        self.reached[i] = -1

    # ------------------------------------------------------------------ dynamics
    def _hits(self, x: np.ndarray, y: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
        off = self.config.vehicle.box_offset
        return self.geometry.rectangle_hits(
            x + off * c, y + off * s, c, s, self._half_len, self._half_wid
        )

    def step(self, actions: np.ndarray) -> WorldStep:
        """Advance every running car by ``dt`` with its row of ``actions`` ``(n, 2)``."""
        if not self._ready:
            raise RuntimeError("IntersectionWorld.step called before reset")
        a = sanitize_action(actions, ACTION_DIM, batch=True)
        if a.shape[0] != self.n:
            raise ActionShapeError(f"action has shape {a.shape}, expected ({self.n}, 2)")
        running = self.outcome == Outcome.RUNNING
        bicycle = _bicycle_c if _c_bicycle_is_numpys() else _bicycle_numpy
        state = (self.x, self.y, self.yaw, self.speed, self.steer)
        new = bicycle(self.config, a, running, state)
        self.x, self.y, self.yaw, self.speed, self.steer, c, s = new
        self.steps += running
        off = self.config.vehicle.box_offset
        crash, reached, ranges = self.geometry.observe(
            self.x, self.y, c, s, off, self._half_len, self._half_wid
        )
        arrived = reached >= 0
        # precedence: crash > success / wrong > timeout > running
        timeout = np.where(self.steps >= self.config.max_steps, _TIMEOUT, _RUNNING)
        exited = np.where(reached == self.goal_idx, _SUCCESS, _WRONG)
        outcome = np.where(crash, _CRASH, np.where(arrived, exited, timeout))
        finished = running & (outcome != _RUNNING)
        np.copyto(self.outcome, outcome, where=finished)
        np.copyto(self.reached, reached, where=finished & arrived & ~crash)
        return WorldStep(self._obs(c, s, ranges), self.outcome.copy(), finished)

    # ------------------------------------------------------------------ views
    def _obs(self, c: np.ndarray, s: np.ndarray, ranges: np.ndarray | None = None) -> np.ndarray:
        car = np.stack(
            [self.x, self.y, c, s, self.speed, self.steer / self.config.vehicle.max_steer], axis=1
        )
        if ranges is None:
            ranges = self.geometry.ranges(self.x, self.y, c, s)
        return np.concatenate([car, ranges], axis=1)

    def observation(self) -> np.ndarray:
        """Current ``(n, OBS_DIM)`` observations, fields in :data:`OBS_FIELDS` order."""
        return self._obs(np.cos(self.yaw), np.sin(self.yaw))

    @property
    def time_s(self) -> np.ndarray:
        """Per-car time in the episode, seconds (stops when the car's episode ends)."""
        return self.steps * self.config.dt

    @property
    def goals(self) -> list[str]:
        return [GOALS[i] for i in self.goal_idx]

    @property
    def done(self) -> np.ndarray:
        return self.outcome != Outcome.RUNNING

    def crashed_now(self) -> np.ndarray:
        """Whether each car's current footprint touches off-road space or a solid line."""
        return self._hits(self.x, self.y, np.cos(self.yaw), np.sin(self.yaw))

    def metrics(self, i: int) -> EpisodeMetrics:
        """Metrics of car ``i`` (so far, or final once its episode ended)."""
        r = int(self.reached[i])
        return EpisodeMetrics(
            outcome=Outcome(int(self.outcome[i])).label,
            time_s=round(float(self.steps[i]) * self.config.dt, 6),
            collisions=None,
            reached_goal=GOALS[r] if r >= 0 else None,
        )

    def poses(self, i: int = 0) -> Poses:
        """World poses of the scene's bodies for car ``i``."""
        return car_poses(float(self.x[i]), float(self.y[i]), float(self.yaw[i]))

    def scene(self) -> SceneDescription:
        """The static road and one car, for a renderer (see :func:`build_scene`)."""
        return build_scene(self.geometry, self.config.vehicle)


# ---------------------------------------------------------------------- dynamics
Arrays = tuple[np.ndarray, ...]


def _bicycle_numpy(
    config: IntersectionConfig, a: np.ndarray, running: np.ndarray, state: Arrays
) -> Arrays:
    """One bicycle step of the running cars (the others keep their state): new ``x``, ``y``,
    ``yaw``, ``speed``, ``steer`` and the cosine and sine of the new heading."""
    x0, y0, yaw0, speed0, steer0 = state
    v = config.vehicle
    dt = config.dt
    target = a[:, 0] * v.max_steer
    if v.steer_rate_deg_s is None:
        steer = target
    else:
        lim = math.radians(v.steer_rate_deg_s) * dt
        steer = steer0 + np.clip(target - steer0, -lim, lim)
    thr = a[:, 1]
    acc = np.where(thr >= 0, thr * v.max_accel, thr * v.max_brake) - v.drag
    speed = np.clip(speed0 + acc * dt, 0.0, v.max_speed)
    mean_v = 0.5 * (speed0 + speed)
    beta = np.arctan(v.l_r / v.wheelbase * np.tan(steer))
    heading = yaw0 + beta
    x = x0 + mean_v * np.cos(heading) * dt
    y = y0 + mean_v * np.sin(heading) * dt
    yaw = yaw0 + mean_v * np.sin(beta) * (dt / v.l_r)
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    if not running.all():
        old = (x0, y0, yaw0, speed0, steer0)
        x, y, yaw, speed, steer = (
            np.where(running, n, o) for n, o in zip((x, y, yaw, speed, steer), old, strict=True)
        )
    return x, y, yaw, speed, steer, np.cos(yaw), np.sin(yaw)


def _bicycle_c(
    config: IntersectionConfig, a: np.ndarray, running: np.ndarray, state: Arrays
) -> Arrays:
    """:func:`_bicycle_numpy` in one C call (:mod:`sim.intersection.kernels`; same results)."""
    lib = load_library()
    assert lib is not None
    v = config.vehicle
    dt = config.dt
    n = len(running)
    a = np.ascontiguousarray(a, np.float64)
    run = np.ascontiguousarray(running, np.bool_)
    state = tuple(np.ascontiguousarray(q, np.float64) for q in state)
    out = np.empty((7, n))  # one block: one address to look up instead of seven
    rate = -1.0 if v.steer_rate_deg_s is None else math.radians(v.steer_rate_deg_s) * dt
    lib.disco_bicycle(
        n, a.ctypes.data, run.ctypes.data, *(q.ctypes.data for q in state),
        v.max_steer, rate, v.max_accel, v.max_brake, v.drag, dt, v.max_speed,
        v.l_r / v.wheelbase, dt / v.l_r, out.ctypes.data,
    )  # fmt: skip
    return tuple(out)


_CHECKED: dict[str, bool] = {}


def _c_bicycle_is_numpys() -> bool:
    """Whether the C bicycle step gives :func:`_bicycle_numpy`'s results bit for bit on a
    sample of states and actions, with and without a steering rate limit (its ``tan``,
    ``atan``, ``cos`` and ``sin`` are the C library's; numpy may use its own). Checked once."""
    if "ok" not in _CHECKED:
        ok = load_library() is not None
        rng = np.random.default_rng(0)
        n = 4096
        for rate in (None, 120.0):
            if not ok:
                break
            cfg = IntersectionConfig(vehicle=VehicleConfig(steer_rate_deg_s=rate))
            a = rng.uniform(-1.2, 1.2, (n, 2)).clip(-1, 1)
            running = rng.uniform(size=n) < 0.9
            state = (
                rng.uniform(-60, 60, n),
                rng.uniform(-60, 60, n),
                rng.uniform(-math.pi, math.pi, n),
                np.where(rng.uniform(size=n) < 0.1, 0.0, rng.uniform(0, 23, n)),
                rng.uniform(-0.7, 0.7, n),
            )
            want = _bicycle_numpy(cfg, a, running, state)
            got = _bicycle_c(cfg, a, running, state)
            ok = all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
        _CHECKED["ok"] = ok
    return _CHECKED["ok"]


# ---------------------------------------------------------------------- scene
ROAD_RGBA = (0.22, 0.22, 0.24, 1.0)
EDGE_RGBA = (0.95, 0.95, 0.95, 1.0)
CENTRE_RGBA = (0.95, 0.75, 0.1, 1.0)
EXIT_RGBA = (0.1, 0.75, 0.3, 0.45)
CAR_RGBA = (0.85, 0.15, 0.12, 1.0)


def _lift(points: np.ndarray, z: float) -> np.ndarray:
    return np.concatenate([points, np.full((len(points), 1), z)], axis=1)


def _dashes(line: np.ndarray, dash: float = 3.0, gap: float = 3.0) -> list[np.ndarray]:
    a, b = line[0], line[-1]
    length = float(np.linalg.norm(b - a))
    d = (b - a) / length
    out = []
    t = 0.0
    while t < length:
        out.append(np.stack([a + t * d, a + min(t + dash, length) * d]))
        t += dash + gap
    return out


def build_scene(geometry: IntersectionGeometry, vehicle: VehicleConfig) -> SceneDescription:
    """Renderer-neutral scene: static body ``road`` and moving body ``car``.

    ``road``: the drivable surface as ``polygon`` geoms (non-overlapping; each piece is convex or
    star-shaped from its first vertex, so a triangle fan from vertex 0 fills it) at z = 0; solid
    lines (white edges, yellow centre lines) and dashed lane dividers as ``polyline`` geoms at
    z = 0.02; one translucent ``polygon`` per goal's exit region (clipped to the road) at
    z = 0.03, named ``exit:<goal>``. ``car``: a box in the body frame (x forward, origin at the
    centre of mass) and a dark box marking its front. Camera: chase the car.
    """
    geoms: list[Geom] = []
    for k, piece in enumerate(geometry.surface_pieces):
        geoms.append(Geom("polygon", ROAD_RGBA, vertices=_lift(piece, 0.0), name=f"surface:{k}"))
    for name, line in geometry.solid_lines.items():
        rgba = CENTRE_RGBA if name.startswith("centre") else EDGE_RGBA
        geoms.append(Geom("polyline", rgba, vertices=_lift(line, 0.02), name=f"line:{name}"))
    for name, line in geometry.lane_dividers.items():
        for k, dash in enumerate(_dashes(line)):
            geoms.append(
                Geom("polyline", EDGE_RGBA, vertices=_lift(dash, 0.02), name=f"dash:{name}:{k}")
            )
    reach = {r: geometry.box_half + length for r, length in geometry.road_lengths.items()}
    for goal, region in geometry.exits.items():
        # drawn only where there is road: the region runs past the end of the shorter roads
        x0, x1, y0, y1 = region.bounds
        lim = reach[region.road]
        x0, x1, y0, y1 = max(x0, -lim), min(x1, lim), max(y0, -lim), min(y1, lim)
        marker = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        geoms.append(Geom("polygon", EXIT_RGBA, vertices=_lift(marker, 0.03), name=f"exit:{goal}"))
    half = (0.5 * vehicle.length, 0.5 * vehicle.width, 0.5 * vehicle.height)
    front_x = vehicle.box_offset + 0.5 * vehicle.length - 0.6
    car = Body(
        "car",
        [
            Geom("box", CAR_RGBA, size=half, pos=(vehicle.box_offset, 0.0, half[2]), name="body"),
            Geom(
                "box",
                (0.1, 0.1, 0.12, 1.0),
                size=(0.3, 0.45 * vehicle.width, 0.05),
                pos=(front_x, 0.0, vehicle.height + 0.05),
                name="front",
            ),
        ],
    )
    return SceneDescription(
        task="intersection",
        bodies=[Body("road", geoms, static=True), car],
        camera={"mode": "chase", "body": "car"},
    )


def car_poses(x: float, y: float, yaw: float) -> Poses:
    """Poses of ``road`` (identity) and ``car`` at ``(x, y)`` heading ``yaw``; quaternions wxyz."""
    quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    return {
        "road": (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])),
        "car": (np.array([x, y, 0.0]), quat),
    }
