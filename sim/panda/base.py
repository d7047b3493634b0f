"""The Panda environment both tasks share: action scaling, differential IK, gripper, collisions.

Control (one call to :meth:`PandaEnv.step` = one 100 ms control frame):

1. The 7-D action ``(dx, dy, dz, droll, dpitch, dyaw, dgripper)`` goes through
   :func:`sim.actions.sanitize_action` (wrong shape → ``ValueError``; NaN → 0; ±inf → ±1; clip).
2. A *target* end-effector pose is kept between frames. Translation: ``a[:3] * max_translation``
   metres in the world frame (default 1.0 → 2.5 cm per frame = 0.25 m/s). Rotation: the
   rotation vector ``a[3:6] * max_rotation`` (default 1.0 → 0.1 rad per frame) about the *world*
   x, y, z axes, applied about the end-effector point. The target is then clamped: position to a
   workspace box above the table, to at most ``max_lead`` from the measured end effector (so a
   blocked arm does not wind up), tilt from pointing straight down to ``max_tilt``, and yaw to
   ``±max_yaw`` from the home orientation (fingers closing along world y).
3. Differential IK with mink (a :class:`mink.FrameTask` on the ``end_effector`` site plus a small
   posture task, joint position and velocity limits, QP solved by daqp) moves a kinematic copy
   of the 7 arm joints towards the target (``ik_iterations`` QP solves per frame, continuing
   from the previous solution). The arm's position actuators get a ramp from the previous to the
   new joint solution over the frame plus a velocity feed-forward ``(damping / kp) · q̇`` — the
   shipped joints are heavily damped, and without it the servos would lag about 0.1 s.
4. Gripper: ``a[6]`` integrates a command ``g`` in [0, 1] (0 = open, 1 = closed) at
   ``gripper_rate`` per frame at full deflection (positive closes, negative opens, 0 holds); both
   finger position actuators get ``0.04 * (1 - g)`` metres. With an object between the fingers
   the servo squeezes it with up to ~500 N/m × the remaining travel — a real friction grasp.
5. Physics runs ``substeps`` steps of ``timestep`` (default 50 × 2 ms). With
   :attr:`PandaEnv.display_steps` = k > 1 (a live trial's view), the bodies' poses are also
   copied after each k-th share of the substeps (:meth:`PandaEnv.frame_poses`): reading them
   changes nothing in the simulation, so the trajectory is the same bit for bit.

Collisions metric: MuJoCo's contact list is read every ``contact_check_every`` substeps (default
5, i.e. at 100 Hz; a contact is any pair MuJoCo generated, i.e. closer than the geoms' margin —
1 mm for the finger pads, 0 elsewhere) for pairs of a robot geom (links, hand, fingers) and one
of the task's scenery parts (table, blocks / cabinet, drawers, objects). Excluded: a finger
touching a graspable object on the *inside* of the fingers (the contact point lies between the
two fingers along the closing axis, within 3 mm — the intended grasp), and any finger touching a
drawer handle. A part's contact *onset* is counted when it is touched during a frame after at
least ``collision_debounce_frames`` frames (default 3 = 0.3 s) without contact, so one bump
counts once however many geoms touch and however long it lasts. Robot–robot and held-object
contacts are not collisions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import mink
import mujoco
import numpy as np
from gymnasium import spaces

from sim.actions import sanitize_action
from sim.outcome import EpisodeMetrics, Outcome
from sim.panda import mjcf
from sim.scene import Body, Poses, SceneDescription, ToolPoint
from sim.tasks import UnknownGoalError

ACTION_DIM = 7
ACTION_FIELDS: tuple[str, ...] = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "dgripper")
HOME_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
"""Start orientation: gripper pointing down, fingers closing along world y (yaw 0)."""

ROBOT_OBS_FIELDS: tuple[str, ...] = (
    "ee_x",
    "ee_y",
    "ee_z",
    "ee_xaxis_x",
    "ee_xaxis_y",
    "ee_xaxis_z",
    "ee_yaxis_x",
    "ee_yaxis_y",
    "ee_yaxis_z",
    "gripper_opening",
    "gripper_command",
)
"""End-effector position (m, world), its x and y axes in the world frame (the y axis is the
fingers' closing direction; together a continuous 6-D rotation), the measured finger
separation (m, 0 – 0.08) and the integrated gripper command (0 = open … 1 = closed)."""


def pose_fields(name: str) -> tuple[str, ...]:
    """Observation field names for one rigid body: position then its x and y axes (world)."""
    return tuple(f"{name}_{c}" for c in ("x", "y", "z")) + tuple(
        f"{name}_{axis}_{c}" for axis in ("xaxis", "yaxis") for c in ("x", "y", "z")
    )


def field_bounds(name: str) -> tuple[float, float]:
    """Bounds of one observation field: axes ±1, gripper and drawer ranges, positions ±5 m."""
    if name == "gripper_command":
        return 0.0, 1.0
    if name == "gripper_opening":
        return -0.01, 0.1
    if name.endswith("_opening"):
        return -0.01, 0.5
    if "axis_" in name:
        return -1.001, 1.001
    return -5.0, 5.0


class PandaConfigError(ValueError):
    """A Panda configuration value that is out of range."""


class PandaOptionError(ValueError):
    """A ``reset`` option the Panda environments do not understand."""


class EpisodeOverError(RuntimeError):
    """``step`` was called after the episode ended; call ``reset`` first."""


@dataclass(frozen=True)
class PandaConfig:
    """Robot, control and collision-metric settings shared by both Panda tasks (SI units)."""

    timestep: float = 0.002  # physics step (s)
    substeps: int = 50  # physics steps per control frame: 50 × 2 ms = 100 ms
    max_translation: float = 0.025  # m per frame at |a| = 1 (0.25 m/s)
    max_rotation: float = 0.1  # rad per frame at |a| = 1 (1 rad/s)
    gripper_rate: float = 0.25  # gripper command change per frame at |a| = 1
    workspace_low: tuple[float, float, float] = (0.2, -0.5, 0.04)  # end-effector site (m)
    workspace_high: tuple[float, float, float] = (0.8, 0.5, 0.5)
    max_lead: float = 0.08  # target never further than this from the measured end effector (m)
    max_tilt: float = 0.7  # rad away from pointing straight down
    max_yaw: float = 1.75  # rad either side of the home yaw
    home_pos: tuple[float, float, float] = (0.4, 0.0, 0.3)
    start_jitter: tuple[float, float, float] = (0.05, 0.1, 0.04)  # ± uniform, per axis (m)
    start_yaw_jitter: float = 0.3  # ± uniform (rad)
    ik_iterations: int = 2  # mink solves per control frame
    ik_damping: float = 1e-3
    orientation_cost: float = 0.5
    posture_cost: float = 1e-3
    joint_velocity_limit: float = 2.0  # rad/s, in the IK
    contact_check_every: int = 5  # substeps between contact checks (5 → 100 Hz)
    collision_debounce_frames: int = 3  # frames out of contact before a new onset counts

    @property
    def control_dt(self) -> float:
        """Seconds per control frame."""
        return self.timestep * self.substeps

    def validate(self) -> None:
        """Raise :class:`PandaConfigError` on a value that cannot work."""
        positive = (
            "timestep",
            "max_translation",
            "max_rotation",
            "gripper_rate",
            "max_lead",
            "max_tilt",
            "max_yaw",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise PandaConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("substeps", "ik_iterations", "contact_check_every"):
            if int(getattr(self, name)) < 1:
                raise PandaConfigError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.substeps % self.contact_check_every:
            raise PandaConfigError(
                f"substeps ({self.substeps}) must be a multiple of contact_check_every "
                f"({self.contact_check_every})"
            )
        if self.collision_debounce_frames < 0:
            raise PandaConfigError("collision_debounce_frames must be >= 0")
        lo, hi = np.asarray(self.workspace_low), np.asarray(self.workspace_high)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise PandaConfigError(f"workspace_low {lo} must be below workspace_high {hi}")
        if not np.all((lo <= self.home_pos) & (np.asarray(self.home_pos) <= hi)):
            raise PandaConfigError(f"home_pos {self.home_pos} is outside the workspace")


def rot_from_vec(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (Rodrigues)."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * (kx @ kx)


def orthonormalize(r: np.ndarray) -> np.ndarray:
    """The rotation matrix nearest to ``r`` (Gram-Schmidt on its first two columns)."""
    x = r[:, 0] / np.linalg.norm(r[:, 0])
    y = r[:, 1] - x * float(x @ r[:, 1])
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def yaw_of(r: np.ndarray) -> float:
    """Heading of the rotation's x axis in the world xy plane (rad)."""
    return math.atan2(float(r[1, 0]), float(r[0, 0]))


def tilt_of(r: np.ndarray) -> float:
    """Angle between the rotation's z axis (the gripper's approach axis) and straight down."""
    return math.acos(max(-1.0, min(1.0, -float(r[2, 2]))))


def clamp_orientation(r: np.ndarray, max_tilt: float, max_yaw: float) -> np.ndarray:
    """``r`` with its tilt limited to ``max_tilt`` and its yaw to ``±max_yaw``."""
    tilt = tilt_of(r)
    if tilt > max_tilt:
        axis = np.cross(r[:, 2], np.array([0.0, 0.0, -1.0]))
        norm = float(np.linalg.norm(axis))
        axis = axis / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])
        r = rot_from_vec(axis * (tilt - max_tilt)) @ r
    yaw = yaw_of(r)
    if abs(yaw) > max_yaw:
        r = rot_from_vec(np.array([0.0, 0.0, math.copysign(max_yaw, yaw) - yaw])) @ r
    return orthonormalize(r)


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` about world z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


@dataclass
class CollisionPart:
    """One piece of scenery the collisions metric watches (e.g. the table, a block)."""

    name: str
    geoms: tuple[int, ...]
    graspable: bool = False  # inner-finger contacts with it are grasps, not collisions
    finger_exempt_geoms: tuple[int, ...] = ()  # geoms fingers may touch freely (handles)


class CollisionCounter:
    """Counts contact onsets between the robot and each scenery part (see module docstring)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        parts: list[CollisionPart],
        debounce_frames: int,
        inside_tolerance: float = 0.003,
    ):
        self.parts = parts
        self.debounce = int(debounce_frames)
        self.tol = float(inside_tolerance)
        robot_bodies = {
            b
            for b in range(model.nbody)
            if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(
                mjcf.ROBOT_PREFIX
            )
        }
        finger_ids = {
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in mjcf.FINGER_BODIES
        }
        ng = model.ngeom
        self.is_robot = np.zeros(ng, dtype=bool)
        self.is_finger = np.zeros(ng, dtype=bool)
        for g in range(ng):
            b = int(model.geom_bodyid[g])
            if b in robot_bodies and (model.geom_contype[g] or model.geom_conaffinity[g]):
                self.is_robot[g] = True
                self.is_finger[g] = b in finger_ids
        self.part_of = np.full(ng, -1, dtype=np.int64)
        self.exempt = np.zeros(ng, dtype=bool)
        self.graspable = np.array([p.graspable for p in parts], dtype=bool)
        for i, p in enumerate(parts):
            self.part_of[list(p.geoms)] = i
            self.exempt[list(p.finger_exempt_geoms)] = True
        self.site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, mjcf.EE_SITE)
        self.fingers = [
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in mjcf.FINGER_BODIES
        ]
        self.reset()

    def reset(self) -> None:
        """Forget all contacts (start of an episode)."""
        n = len(self.parts)
        self.count = 0
        self.by_part = np.zeros(n, dtype=np.int64)
        self._touched = np.zeros(n, dtype=bool)
        self._frames_apart = np.full(n, 1 << 30, dtype=np.int64)

    def check(self, data: mujoco.MjData) -> None:
        """Record which parts the robot is touching (countable contacts only) right now."""
        if data.ncon == 0:
            return
        geom = data.contact.geom
        g1, g2 = geom[:, 0], geom[:, 1]
        a = self.is_robot[g1] & (self.part_of[g2] >= 0)
        b = self.is_robot[g2] & (self.part_of[g1] >= 0)
        sel = a | b
        if not sel.any():
            return
        rg = np.where(a, g1, g2)[sel]
        eg = np.where(a, g2, g1)[sel]
        part = self.part_of[eg]
        finger = self.is_finger[rg]
        counted = ~(finger & self.exempt[eg])
        grasp = finger & self.graspable[part] & counted
        if grasp.any():
            counted[grasp] = ~self._between_fingers(data, data.contact.pos[sel][grasp])
        self._touched[part[counted]] = True

    def _between_fingers(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        axis = data.site_xmat[self.site].reshape(3, 3)[:, 1]  # finger closing direction
        origin = data.site_xpos[self.site]
        f = [float((data.xpos[b] - origin) @ axis) for b in self.fingers]
        mid, half = 0.5 * (f[0] + f[1]), 0.5 * abs(f[0] - f[1])
        along = (points - origin) @ axis
        return np.abs(along - mid) <= half + self.tol

    def end_frame(self) -> int:
        """Close a control frame: count onsets, update debounce state; returns new onsets."""
        onset = self._touched & (self._frames_apart >= self.debounce)
        new = int(onset.sum())
        self.count += new
        self.by_part += onset
        self._frames_apart = np.where(self._touched, 0, self._frames_apart + 1)
        self._touched[:] = False
        return new

    def as_dict(self) -> dict[str, int]:
        """Onsets so far per part name."""
        return {p.name: int(c) for p, c in zip(self.parts, self.by_part, strict=True)}


class ArmController:
    """Target end-effector pose → joint position targets through mink differential IK."""

    def __init__(self, config: PandaConfig):
        self.config = config
        self.model = mjcf.ik_model()
        self.configuration = mink.Configuration(self.model)
        self.frame_task = mink.FrameTask(
            mjcf.EE_SITE,
            "site",
            position_cost=1.0,
            orientation_cost=config.orientation_cost,
            lm_damping=config.ik_damping,
        )
        self.posture_task = mink.PostureTask(self.model, cost=config.posture_cost)
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, mjcf.EE_SITE)
        self.limits = [
            mink.ConfigurationLimit(self.model),
            mink.VelocityLimit(
                self.model, {j: config.joint_velocity_limit for j in mjcf.ARM_JOINTS}
            ),
        ]
        self.solve_seconds = 0.0  # wall time spent in solve(), for the benchmark
        self.home_q = self._solve_home()
        self.posture_task.set_target(self.home_q)

    def _solve_home(self) -> np.ndarray:
        seed = np.array([0.0, -0.3, 0.0, -2.4, 0.0, 0.6, 0.0])
        self.posture_task.set_target(seed)
        return self.solve(np.asarray(self.config.home_pos), HOME_ROTATION, seed, iterations=40)

    def solve(
        self,
        pos: np.ndarray,
        rot: np.ndarray,
        q_start: np.ndarray,
        iterations: int | None = None,
    ) -> np.ndarray:
        """Joint positions that move ``q_start`` towards the end-effector pose ``(pos, rot)``."""
        cfg = self.config
        t0 = time.perf_counter()
        self.configuration.update(q_start)
        target = mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), pos)
        self.frame_task.set_target(target)
        tasks = [self.frame_task, self.posture_task]
        n = cfg.ik_iterations if iterations is None else iterations
        for _ in range(n):
            try:
                v = mink.solve_ik(
                    self.configuration,
                    tasks,
                    cfg.control_dt,
                    "daqp",
                    damping=cfg.ik_damping,
                    limits=self.limits,
                )
            except mink.exceptions.NoSolutionFound:
                break
            self.configuration.integrate_inplace(v, cfg.control_dt)
        self.solve_seconds += time.perf_counter() - t0
        return self.configuration.q.copy()

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position and rotation at joint positions ``q`` (kinematic copy)."""
        self.configuration.update(q)
        sid = self._site
        data = self.configuration.data
        return data.site_xpos[sid].copy(), data.site_xmat[sid].reshape(3, 3).copy()


class PandaEnv(gym.Env[np.ndarray, np.ndarray]):
    """Base class of the Panda tasks; subclasses add their props, observation and outcome."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    TASK: ClassVar[str] = ""
    GOALS: ClassVar[tuple[str, ...]] = ()
    OBS_FIELDS: ClassVar[tuple[str, ...]] = ()

    def __init__(self, panda: PandaConfig, time_limit_s: float, model: mujoco.MjModel):
        panda.validate()
        if not time_limit_s > 0:
            raise PandaConfigError(f"time_limit_s must be > 0, got {time_limit_s}")
        self.panda = panda
        self.time_limit_s = float(time_limit_s)
        self.max_frames = int(round(self.time_limit_s / panda.control_dt))
        self.model = model
        self.data = mujoco.MjData(model)
        self.controller = ArmController(panda)
        m = model
        name2id = mujoco.mj_name2id
        self._arm_qpos = np.array(
            [m.jnt_qposadr[name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in mjcf.ARM_JOINTS]
        )
        self._arm_dof = np.array(
            [m.jnt_dofadr[name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in mjcf.ARM_JOINTS]
        )
        self._finger_qpos = np.array(
            [m.jnt_qposadr[name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in mjcf.FINGER_JOINTS]
        )
        act_joint = {int(m.actuator_trnid[a, 0]): a for a in range(m.nu)}
        self._arm_act = np.array(
            [act_joint[name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in mjcf.ARM_JOINTS]
        )
        self._finger_act = np.array(
            [act_joint[name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in mjcf.FINGER_JOINTS]
        )
        self._site = name2id(m, mujoco.mjtObj.mjOBJ_SITE, mjcf.EE_SITE)
        # Position servo: force = kp (ctrl - q) - damping q̇, so a target moving at q̇* lags by
        # (damping / kp) q̇*; feeding that forward makes the servo track the IK ramp.
        joint_ids = [name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in mjcf.ARM_JOINTS]
        kp = m.actuator_gainprm[self._arm_act, 0]
        self._servo_lag = m.dof_damping[m.jnt_dofadr[joint_ids]] / kp
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        low, high = np.array([field_bounds(f) for f in self.OBS_FIELDS], dtype=np.float32).T
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.collisions = CollisionCounter(
            m, self._collision_parts(), panda.collision_debounce_frames
        )
        self._scene: SceneDescription | None = None
        self._pose_ids: list[tuple[str, int]] = []
        self.goal: str = self.GOALS[0]
        self._frame = 0
        self._outcome = Outcome.RUNNING
        self._reached: str | None = None
        self._done = False
        self._p_target = np.asarray(panda.home_pos, dtype=np.float64)
        self._r_target = HOME_ROTATION.copy()
        self._q_ik = self.controller.home_q.copy()
        self._q_ik_prev = self._q_ik
        self._grip = 0.0
        self._lo = np.asarray(panda.workspace_low, dtype=np.float64)
        self._hi = np.asarray(panda.workspace_high, dtype=np.float64)
        self.display_steps = 1
        """Pose batches per control frame for a viewer (:meth:`frame_poses`); 1: only the
        frame's end."""
        self._frame_poses: list[Poses] = []

    # ----------------------------------------------------------------- subclass hooks
    def _collision_parts(self) -> list[CollisionPart]:
        raise NotImplementedError

    def _configure_model(self, rng: np.random.Generator) -> None:
        """Per-episode edits of the (private) model, e.g. moving static scenery."""

    def _sample_layout(self, rng: np.random.Generator) -> None:
        """Place the props for a new episode (qpos / model body positions)."""
        raise NotImplementedError

    def _task_obs(self) -> np.ndarray:
        raise NotImplementedError

    def _detect(self) -> tuple[Outcome, str | None]:
        """Outcome after this frame and which goal's condition was met (if any)."""
        raise NotImplementedError

    def _extra_metrics(self) -> dict[str, Any]:
        return {}

    def _reset_task_state(self) -> None:
        """Reset per-episode detector state (called after the layout is placed)."""

    # ------------------------------------------------------------------- gym interface
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """New episode: goal from ``options["goal"]`` or drawn from the seed; seeded layout."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"goal"}
        if unknown:
            raise PandaOptionError(f"unknown reset options {sorted(unknown)}; expected 'goal'")
        rng = self.np_random
        drawn = self.GOALS[int(rng.integers(len(self.GOALS)))]  # always drawn: same layout
        goal = options.get("goal", drawn)
        if goal is None:
            goal = drawn
        if goal not in self.GOALS:
            raise UnknownGoalError(
                f"unknown goal {goal!r} for task {self.TASK}; expected one of {list(self.GOALS)}"
            )
        self.goal = str(goal)
        # Model edits (e.g. moving the cabinet) come before mj_resetData: with sleeping enabled,
        # MuJoCo places static bodies when the data is reset, not on every forward pass.
        self._configure_model(rng)
        mujoco.mj_resetData(self.model, self.data)
        self._sample_layout(rng)
        self._reset_robot(rng)
        mujoco.mj_forward(self.model, self.data)
        self.collisions.reset()
        self._frame_poses = []
        self._frame = 0
        self._outcome = Outcome.RUNNING
        self._reached = None
        self._done = False
        self._reset_task_state()
        return self._obs(), self._info()

    def _reset_robot(self, rng: np.random.Generator) -> None:
        cfg = self.panda
        jitter = rng.uniform(-1.0, 1.0, 3) * np.asarray(cfg.start_jitter)
        yaw = float(rng.uniform(-1.0, 1.0)) * cfg.start_yaw_jitter
        pos = np.clip(np.asarray(cfg.home_pos) + jitter, self._lo, self._hi)
        rot = rot_from_vec(np.array([0.0, 0.0, yaw])) @ HOME_ROTATION
        q = self.controller.solve(pos, rot, self.controller.home_q, iterations=30)
        p_ik, r_ik = self.controller.forward(q)
        self._q_ik = q
        self._q_ik_prev = q
        self._p_target = p_ik
        self._r_target = orthonormalize(r_ik)
        self._grip = 0.0
        d = self.data
        d.qpos[self._arm_qpos] = q
        d.qvel[self._arm_dof] = 0.0
        d.qpos[self._finger_qpos] = mjcf.FINGER_OPEN
        d.ctrl[self._arm_act] = q
        d.ctrl[self._finger_act] = mjcf.FINGER_OPEN

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one 100 ms control frame."""
        if self._done:
            raise EpisodeOverError("the episode has ended; call reset() before step()")
        a = sanitize_action(action, ACTION_DIM)
        self._apply_action(a)
        cfg = self.panda
        chunks = cfg.substeps // cfg.contact_check_every
        q0, dq = self._q_ik_prev, self._q_ik - self._q_ik_prev
        feed = self._servo_lag * dq / cfg.control_dt  # velocity feed-forward of the ramp
        marks = self._display_marks()
        done = 0  # substeps run so far in this frame
        for c in range(chunks):
            self.data.ctrl[self._arm_act] = q0 + dq * ((c + 1) / chunks) + feed
            end = done + cfg.contact_check_every
            while marks and marks[0] <= end:  # a display pose inside this chunk
                mark = marks.pop(0)
                if mark > done:
                    mujoco.mj_step(self.model, self.data, mark - done)
                    done = mark
                self._frame_poses.append(self._pose_copy())
            if end > done:
                mujoco.mj_step(self.model, self.data, end - done)
                done = end
            self.collisions.check(self.data)
        self.collisions.end_frame()
        self._frame += 1
        outcome, reached = self._detect()
        truncated = False
        if outcome == Outcome.RUNNING and self._frame >= self.max_frames:
            outcome, truncated = Outcome.TIMEOUT, True
        terminated = outcome in (Outcome.SUCCESS, Outcome.WRONG)
        self._outcome, self._reached = outcome, reached
        self._done = terminated or truncated
        reward = 1.0 if outcome == Outcome.SUCCESS else 0.0
        return self._obs(), reward, terminated, truncated, self._info()

    def _apply_action(self, a: np.ndarray) -> None:
        cfg = self.panda
        ee = self.data.site_xpos[self._site]
        p = self._p_target + a[:3] * cfg.max_translation
        p = np.clip(p, self._lo, self._hi)
        lead = p - ee
        dist = float(np.linalg.norm(lead))
        if dist > cfg.max_lead:
            p = np.clip(ee + lead * (cfg.max_lead / dist), self._lo, self._hi)
        r = rot_from_vec(a[3:6] * cfg.max_rotation) @ self._r_target
        self._r_target = clamp_orientation(r, cfg.max_tilt, cfg.max_yaw)
        self._p_target = p
        self._q_ik_prev = self._q_ik
        self._q_ik = self.controller.solve(p, self._r_target, self._q_ik)
        self._grip = float(np.clip(self._grip + a[6] * cfg.gripper_rate, 0.0, 1.0))
        self.data.ctrl[self._finger_act] = mjcf.FINGER_OPEN * (1.0 - self._grip)

    # --------------------------------------------------------------- observations etc.
    def _robot_obs(self) -> np.ndarray:
        d = self.data
        r = d.site_xmat[self._site].reshape(3, 3)
        opening = float(d.qpos[self._finger_qpos].sum())
        return np.concatenate([d.site_xpos[self._site], r[:, 0], r[:, 1], [opening, self._grip]])

    def _body_pose_obs(self, body_id: int) -> np.ndarray:
        r = self.data.xmat[body_id].reshape(3, 3)
        return np.concatenate([self.data.xpos[body_id], r[:, 0], r[:, 1]])

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._robot_obs(), self._task_obs()]).astype(np.float32)

    def metrics(self) -> EpisodeMetrics:
        """The episode's metrics so far (final once the episode has ended)."""
        return EpisodeMetrics(
            outcome=self._outcome.label,
            time_s=round(self._frame * self.panda.control_dt, 6),
            collisions=int(self.collisions.count),
            reached_goal=self._reached,
            **self._extra_metrics(),
        )

    def _info(self) -> dict[str, Any]:
        return {
            "outcome": self._outcome.label,
            "goal": self.goal,
            "metrics": self.metrics().as_dict(),
            "frame": self._frame,
            "collisions_by_part": self.collisions.as_dict(),
        }

    @property
    def outcome(self) -> Outcome:
        """How the current episode stands."""
        return self._outcome

    @property
    def frame(self) -> int:
        """Control frames stepped in this episode."""
        return self._frame

    def tracked_position(self) -> np.ndarray:
        """The end-effector position (for trajectory plots)."""
        return self.data.site_xpos[self._site].copy()

    # ---------------------------------------------------------------------- contacts
    def _touching(self, geoms_a: np.ndarray, geoms_b: np.ndarray) -> bool:
        """Whether any current contact joins a geom of mask ``geoms_a`` to one of ``geoms_b``."""
        d = self.data
        if d.ncon == 0:
            return False
        g = d.contact.geom
        return bool(
            np.any((geoms_a[g[:, 0]] & geoms_b[g[:, 1]]) | (geoms_a[g[:, 1]] & geoms_b[g[:, 0]]))
        )

    def _geom_mask(self, body_ids: list[int]) -> np.ndarray:
        """Boolean mask over geoms belonging to any of ``body_ids``."""
        return np.isin(self.model.geom_bodyid, body_ids)

    def _body_geoms(self, body_id: int) -> tuple[int, ...]:
        m = self.model
        return tuple(
            int(g)
            for g in np.nonzero(m.geom_bodyid == body_id)[0]
            if m.geom_contype[g] or m.geom_conaffinity[g]
        )

    def asleep(self, body_id: int) -> bool:
        """Whether MuJoCo has put this body to sleep (at rest, touched by nothing awake)."""
        return int(self.data.body_awake[body_id]) == 0

    def _body_id(self, name: str) -> int:
        return int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name))

    # ------------------------------------------------------------------------ viewer
    _moving_static_bodies: ClassVar[tuple[str, ...]] = ()  # welded but moved between episodes

    def scene(self) -> SceneDescription:
        """Bodies with their geoms (robot visual meshes, primitives for the rest), and camera."""
        if self._scene is None:
            m = self.model
            visual = mjcf.robot_visual_geoms()
            bodies: list[Body] = []
            for b in range(m.nbody):
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "world"
                if name in visual:
                    geoms = list(visual[name])
                else:
                    geoms = mjcf.primitive_geoms(m, b)
                if not geoms:
                    continue
                static = int(m.body_weldid[b]) == 0 and name not in self._moving_static_bodies
                bodies.append(Body(name=name, geoms=geoms, static=static))
            site_body = int(m.site_bodyid[self._site])
            tool = ToolPoint(
                body=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, site_body) or "world",
                offset=tuple(float(x) for x in m.site_pos[self._site]),  # type: ignore[arg-type]
            )
            self._scene = SceneDescription(
                task=self.TASK, bodies=bodies, camera=self._camera(), tool=tool
            )
            self._pose_ids = [
                (body.name, 0 if body.name == "world" else self._body_id(body.name))
                for body in bodies
            ]
        return self._scene

    def _camera(self) -> dict[str, Any]:
        return {
            "mode": "fixed",
            "position": (-0.55, 0.0, 0.85),
            "look_at": (0.5, 0.0, 0.05),
            "up": (0.0, 0.0, 1.0),
            "fov_deg": 55.0,
        }

    def poses(self) -> Poses:
        """World pose (position, quaternion wxyz) of every body :meth:`scene` lists."""
        self.scene()
        return self._pose_copy()

    def _pose_copy(self) -> Poses:
        d = self.data
        return {name: (d.xpos[b].copy(), d.xquat[b].copy()) for name, b in self._pose_ids}

    def _display_marks(self) -> list[int]:
        """The substeps after which this frame's display poses are copied (none for k = 1);
        starts the frame's list. ``mj_step(m, d, n)`` is n single steps, so splitting a chunk
        there runs the same arithmetic."""
        self._frame_poses = []
        k = int(self.display_steps)
        if k <= 1:
            return []
        self.scene()  # the pose ids
        n = self.panda.substeps
        return sorted({max(1, round(n * i / k)) for i in range(1, k + 1)})

    def frame_poses(self) -> list[Poses]:
        """The last frame's pose batches, oldest first, the frame's end last: the
        :attr:`display_steps` copies taken during :meth:`step` (as many as there are distinct
        substep marks), or the current poses alone."""
        if int(self.display_steps) > 1 and self._frame_poses:
            return list(self._frame_poses)
        return [self.poses()]


@dataclass
class FreeBody:
    """Ids of a free-floating prop: body, qpos address and dof address of its free joint."""

    name: str
    body: int
    qpos: int
    dof: int
    geoms: tuple[int, ...] = field(default_factory=tuple)

    @classmethod
    def of(cls, model: mujoco.MjModel, name: str) -> FreeBody:
        """Look up the prop ``name`` (its body has exactly one free joint)."""
        b = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name))
        if b < 0:
            raise KeyError(name)
        j = int(model.body_jntadr[b])
        geoms = tuple(int(g) for g in np.nonzero(model.geom_bodyid == b)[0])
        return cls(name, b, int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j]), geoms)

    def set_pose(self, data: mujoco.MjData, pos: np.ndarray, quat: np.ndarray) -> None:
        """Place the body at rest."""
        data.qpos[self.qpos : self.qpos + 3] = pos
        data.qpos[self.qpos + 3 : self.qpos + 7] = quat
        data.qvel[self.dof : self.dof + 6] = 0.0

    def speed(self, data: mujoco.MjData) -> tuple[float, float]:
        """Linear (m/s) and angular (rad/s) speed."""
        v = data.qvel[self.dof : self.dof + 6]
        return float(np.linalg.norm(v[:3])), float(np.linalg.norm(v[3:]))
