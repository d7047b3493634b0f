"""The task registry: one place that knows which tasks exist and how to build their parts.

Everything above ``sim`` (copilots, the study, the CLI) names tasks by these strings and asks
this module for environments, experts and facts, so adding a task is a change here only.

Every per-task setting lives in the task's :class:`TaskSpec` too, and nowhere else: the copilot
presets (:class:`DiscoPreset`, the State-Based Copilot's γ) that a study condition, ``disco
evaluate`` and ``disco compare`` fall back to, the DiSCo conditions ``disco compare`` runs, the
demo defaults of ``disco demos``, the surrogate pilots' gain, the simulated evaluation's batch
size and measures, the trajectory plots' layout, and the training recipe of the shipped
checkpoints (:class:`TrainingRecipe`: what ``scripts/make_checkpoints.sh`` runs and what a
training job starts from).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

from core.kinds import SEEDINGS, Seeding
from sim.expert import Expert

TASK_NAMES: tuple[str, ...] = ("intersection", "block-choice", "drawers")


class UnknownTaskError(ValueError):
    """A task name that is not in the registry."""


class UnknownGoalError(ValueError):
    """A goal name that the task does not have."""


@dataclass(frozen=True)
class DiscoPreset:
    """DiSCo's setting on a task unless told otherwise.

    ``gamma``: diffusion ratio γ = k_sw / K; ``rho``: inpainting ratio ρ = k_ip / k_sw;
    ``beta``: blending ratio β (1 = the user's action); ``seeding``: ``user`` (user-centric
    anchoring) or ``hybrid``. The real-time settings (inference delay, replan interval) are the
    same on every task: ``policies.copilots.REAL_TIME_PRESET``.
    """

    gamma: float
    rho: float
    beta: float
    seeding: Seeding = "user"

    def __post_init__(self) -> None:
        for name in ("gamma", "rho", "beta"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.seeding not in SEEDINGS:
            raise ValueError(f"seeding must be one of {list(SEEDINGS)}, got {self.seeding!r}")

    def as_dict(self) -> dict[str, Any]:
        """``{"gamma", "rho", "beta", "seeding"}``."""
        return asdict(self)


#: DiSCo on the arm tasks (Block Choice, Drawers): the paper's setting there, γ = 0.3, ρ = 1,
#: β = 0.3, user-centric seeding. β = 0.3 blends the user's current action into every executed
#: one, so the arm answers what the user does now while a plan catches up.
ARM_DISCO = DiscoPreset(gamma=0.3, rho=1.0, beta=0.3, seeding="user")

#: DiSCo on the intersection: the paper's intersection (MetaDrive) setting, γ = 0.3, ρ = 0.5,
#: β = 0, user-centric seeding. The paper sets β = 0 there because the simulated car has no
#: responsiveness problem (it answers the executed action at once), so nothing of the corrupted
#: input needs blending back in; ``disco compare`` measures exactly this preset.
INTERSECTION_DISCO = DiscoPreset(gamma=0.3, rho=0.5, beta=0.0, seeding="user")

#: The State-Based Copilot's γ on every task, as the paper ran the baseline.
STATE_BASED_GAMMA = 0.3


#: Optimizer steps of every task's State-Based network in the shipped recipe.
STATE_BASED_STEPS = 4000


@dataclass(frozen=True)
class TrainingRecipe:
    """How a task's shipped checkpoints are made, and what a training job of the task starts
    from (``scripts/make_checkpoints.sh`` evaluates :func:`recipe_shell`, so the two cannot
    drift apart; a test checks the shipped checkpoints' provenance against it).

    ``episodes`` / ``noise``: the expert demos (``disco demos --episodes --noise --seed 0``);
    ``diffusion_steps`` / ``diffusion_overrides``: the DiSCo network's optimizer steps and the
    config fields (:class:`policies.diffusion.DiffusionConfig`) it changes from the defaults;
    ``state_based_steps``: the State-Based network's steps (no overrides); ``epsilon_episodes`` /
    ``epsilon_steps``: the arm tasks' ε alternatives (``policies/checkpoints/epsilon/``), None
    where a task has none. Every shipped network is trained with seed 0 on one thread.
    """

    episodes: int
    noise: float
    diffusion_steps: int
    diffusion_overrides: tuple[tuple[str, Any], ...] = ()
    state_based_steps: int = STATE_BASED_STEPS
    epsilon_episodes: int | None = None
    epsilon_steps: int | None = None

    def steps(self, policy: str) -> int:
        """The shipped optimizer steps of ``policy`` (``diffusion`` or ``state-based``)."""
        return self.state_based_steps if policy == "state-based" else self.diffusion_steps

    def overrides(self, policy: str) -> dict[str, Any]:
        """The config fields the shipped ``policy`` network changes from the defaults."""
        return {} if policy == "state-based" else dict(self.diffusion_overrides)


# Executed-action noise of the demos (DART-style state diversity; labels stay the expert's):
# 0.25 on the intersection and Block Choice, where the corrupted pilot drives far from the
# expert's path (with 0.1, DiSCo at beta = 0 often crashed in corrupted intersection episodes and
# stalled on Block Choice; figures in docs/results.md and docs/history.md).
# The arm tasks' diffusion networks predict the clean window x0 instead of the noise: with the
# epsilon target their autonomous policies stayed far below the bars; with x0, six / three times
# the demos and (Block Choice) 40,000 steps they meet them (figures in docs/results.md). The
# intersection keeps the paper's epsilon. The arm tasks' epsilon alternatives are the diffusion
# checkpoints shipped before x0, on fewer demos: DiSCo repairs a corrupted pilot more with them
# and their autonomous policies miss the bars (docs/copilots.md, "The ε alternatives").
_X0 = (("prediction_type", "sample"),)
INTERSECTION_RECIPE = TrainingRecipe(episodes=400, noise=0.25, diffusion_steps=8000)
BLOCK_CHOICE_RECIPE = TrainingRecipe(
    episodes=4800,
    noise=0.25,
    diffusion_steps=40000,
    diffusion_overrides=_X0,
    epsilon_episodes=800,
    epsilon_steps=20000,
)
DRAWERS_RECIPE = TrainingRecipe(
    episodes=960,
    noise=0.1,
    diffusion_steps=10000,
    diffusion_overrides=_X0,
    epsilon_episodes=320,
    epsilon_steps=10000,
)


@dataclass(frozen=True)
class PlotDefaults:
    """How ``disco plot-trajectories`` draws a task.

    ``goal``: the goal of every episode (None: the goals cycle); ``columns``: panels per row at
    most; ``panel_in``: the side of one panel in inches.
    """

    goal: str | None
    columns: int
    panel_in: float


@dataclass(frozen=True)
class TaskSpec:
    """Static facts about a task, and every per-task default.

    ``disco`` / ``state_based_gamma``: the copilot presets (a study condition or ``disco
    evaluate`` that leaves a parameter out gets these); ``compare``: the DiSCo conditions of
    ``disco compare`` (one of them is ``disco``); ``demo_episodes`` / ``demo_noise``: ``disco
    demos`` without ``--episodes`` / ``--noise``; ``pilot_gain``: how hard the imperfect
    surrogate pilot pushes the motion axes relative to the expert; ``eval_batch``: episodes the
    simulated evaluation steps together at most; ``measures``: the per-repeat measures it
    reports (keys of ``study.evaluation.ConditionResult.rates()``); ``plot``: the trajectory
    plots' layout; ``robot_type``: what a LeRobot dataset of the task names its robot
    (``meta/info.json``'s ``robot_type``); ``recipe``: how its shipped checkpoints are trained
    (:class:`TrainingRecipe`). ``goal_parts(goal)``: the goal's (object, place) — what is to be
    picked and where to go or put it, None where the task has no such choice — so a surrogate
    pilot can mistake one of them (:mod:`study.pilots`); ``depth_axis``: the participant's line
    of sight as weights on observation fields (the gripper's position along the arm's view
    direction), along which a surrogate pilot misjudges depth.
    """

    name: str
    goals: tuple[str, ...]
    obs_fields: tuple[str, ...]
    action_fields: tuple[str, ...]
    time_limit_s: float
    control_dt: float
    make_env: Callable[..., gym.Env]
    make_expert: Callable[[], Expert]
    disco: DiscoPreset
    compare: tuple[DiscoPreset, ...]
    demo_episodes: int
    pilot_gain: float
    eval_batch: int
    measures: tuple[str, ...]
    plot: PlotDefaults
    robot_type: str
    recipe: TrainingRecipe
    goal_parts: Callable[[str], tuple[str | None, str | None]]
    depth_axis: tuple[tuple[str, float], ...] = ()
    state_based_gamma: float = STATE_BASED_GAMMA
    demo_noise: float = 0.0

    def goal_with(self, goal: str, obj: str | None, place: str | None) -> str:
        """The goal of this task whose parts are ``goal``'s with ``obj`` / ``place`` (None:
        keep) replaced; ``goal`` itself if no goal has those parts."""
        o, p = self.goal_parts(goal)
        want = (o if obj is None else obj, p if place is None else place)
        return next((g for g in self.goals if self.goal_parts(g) == want), goal)

    @property
    def compared_seedings(self) -> tuple[str, ...]:
        """The seedings the ``compare`` conditions use, in order (a sweep's default)."""
        return tuple(dict.fromkeys(p.seeding for p in self.compare))

    @property
    def obs_dim(self) -> int:
        return len(self.obs_fields)

    @property
    def action_dim(self) -> int:
        return len(self.action_fields)

    @property
    def motion_mask(self) -> np.ndarray:
        """Which action elements move the robot (all but the gripper, which is a button)."""
        return np.array([f != "dgripper" for f in self.action_fields])

    @property
    def max_frames(self) -> int:
        return int(round(self.time_limit_s / self.control_dt))

    def check_goal(self, goal: str) -> str:
        if goal not in self.goals:
            raise UnknownGoalError(
                f"unknown goal {goal!r} for task {self.name}; expected one of {list(self.goals)}"
            )
        return goal


def _intersection() -> TaskSpec:
    from sim import intersection as m

    return TaskSpec(
        name="intersection",
        goals=tuple(m.GOALS),
        obs_fields=tuple(m.OBS_FIELDS),
        action_fields=("steer", "throttle"),
        time_limit_s=float(m.IntersectionConfig().time_limit_s),
        control_dt=float(m.IntersectionConfig().dt),
        make_env=m.IntersectionEnv,
        make_expert=m.IntersectionExpert,
        disco=INTERSECTION_DISCO,
        # the paper's Table 1: ρ = 0 (no inpainting), the preset, and γ = 1 (a plan from noise)
        compare=(
            replace(INTERSECTION_DISCO, rho=0.0),
            INTERSECTION_DISCO,
            replace(INTERSECTION_DISCO, gamma=1.0, rho=0.9),
        ),
        demo_episodes=400,
        pilot_gain=1.0,
        eval_batch=500,
        measures=("success_rate", "crash_rate", "wrong_rate", "timeout_rate", "mean_time_s"),
        plot=PlotDefaults(goal="left", columns=3, panel_in=4.2),  # the paper's Fig. 3b: left
        robot_type="kinematic_bicycle",
        recipe=INTERSECTION_RECIPE,
        goal_parts=_place_goal,
    )


_PANDA_ACTIONS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "dgripper")
_ARM_COMPARE = (ARM_DISCO, replace(ARM_DISCO, seeding="hybrid"))
_ARM_MEASURES = ("success_rate", "wrong_rate", "timeout_rate", "mean_time_s", "mean_collisions")
#: The arm tasks' imperfect surrogate pilot pushes at 40 % of the expert (people drive a laggy
#: robot gently).
_ARM_PILOT_GAIN = 0.4
# The arm tasks hold one MuJoCo model per episode, so they batch one repeat at a time.
_ARM_EVAL_BATCH = 50
_ARM_PLOT = PlotDefaults(goal=None, columns=4, panel_in=3.6)
_ARM_ROBOT = "franka_panda"
#: The arm tasks' view: the table camera (``app.viewer.cameras.TableCamera``) heads this way
#: from +x about +z, from the robot's right side, and looks down this much below the horizontal.
ARM_VIEW_AZIMUTH_DEG = 90.0
ARM_VIEW_ELEVATION_DEG = 40.0


def view_direction(azimuth_deg: float, elevation_deg: float) -> tuple[float, float, float]:
    """The unit direction of a camera heading ``azimuth_deg`` and looking ``elevation_deg`` down."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return (math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), -math.sin(e))


_ARM_DEPTH_AXIS = tuple(
    zip(
        ("ee_x", "ee_y", "ee_z"),
        view_direction(ARM_VIEW_AZIMUTH_DEG, ARM_VIEW_ELEVATION_DEG),
        strict=True,
    )
)


def _place_goal(goal: str) -> tuple[str | None, str | None]:
    return None, goal


def _object_goal(goal: str) -> tuple[str | None, str | None]:
    return goal, None


def _drawers_goal(goal: str) -> tuple[str | None, str | None]:
    from sim.panda.drawers import parse_goal

    return parse_goal(goal)


def _block_choice() -> TaskSpec:
    from sim import panda as m

    return TaskSpec(
        name="block-choice",
        goals=tuple(m.BLOCK_CHOICE_GOALS),
        obs_fields=tuple(m.BLOCK_CHOICE_OBS_FIELDS),
        action_fields=_PANDA_ACTIONS,
        time_limit_s=float(m.BlockChoiceConfig().time_limit_s),
        control_dt=0.1,
        make_env=m.BlockChoiceEnv,
        make_expert=m.BlockChoiceExpert,
        disco=ARM_DISCO,
        compare=_ARM_COMPARE,
        demo_episodes=200,
        pilot_gain=_ARM_PILOT_GAIN,
        eval_batch=_ARM_EVAL_BATCH,
        measures=_ARM_MEASURES,
        plot=_ARM_PLOT,
        robot_type=_ARM_ROBOT,
        recipe=BLOCK_CHOICE_RECIPE,
        goal_parts=_object_goal,
        depth_axis=_ARM_DEPTH_AXIS,
    )


def _drawers() -> TaskSpec:
    from sim import panda as m

    return TaskSpec(
        name="drawers",
        goals=tuple(m.DRAWERS_GOALS),
        obs_fields=tuple(m.DRAWERS_OBS_FIELDS),
        action_fields=_PANDA_ACTIONS,
        time_limit_s=float(m.DrawersConfig().time_limit_s),
        control_dt=0.1,
        make_env=m.DrawersEnv,
        make_expert=m.DrawersExpert,
        disco=ARM_DISCO,
        compare=_ARM_COMPARE,
        demo_episodes=120,
        pilot_gain=_ARM_PILOT_GAIN,
        eval_batch=_ARM_EVAL_BATCH,
        measures=(*_ARM_MEASURES, "correct_drawer_rate", "correct_object_rate"),
        plot=_ARM_PLOT,
        robot_type=_ARM_ROBOT,
        recipe=DRAWERS_RECIPE,
        goal_parts=_drawers_goal,
        depth_axis=_ARM_DEPTH_AXIS,
    )


_BUILDERS: dict[str, Callable[[], TaskSpec]] = {
    "intersection": _intersection,
    "block-choice": _block_choice,
    "drawers": _drawers,
}
_CACHE: dict[str, TaskSpec] = {}


def task_spec(task: str) -> TaskSpec:
    """The spec of ``task``; raises :class:`UnknownTaskError` listing the tasks."""
    if task not in _BUILDERS:
        raise UnknownTaskError(f"unknown task {task!r}; expected one of {list(TASK_NAMES)}")
    if task not in _CACHE:
        _CACHE[task] = _BUILDERS[task]()
    return _CACHE[task]


def make_env(task: str, **kwargs: Any) -> gym.Env:
    """A fresh environment of ``task``."""
    return task_spec(task).make_env(**kwargs)


def make_expert(task: str) -> Expert:
    """A fresh scripted expert for ``task``."""
    return task_spec(task).make_expert()


def balanced_goals(task: str, n: int, offset: int = 0) -> list[str]:
    """``n`` goals cycling through the task's goals, so each appears equally often."""
    goals = task_spec(task).goals
    return [goals[(offset + i) % len(goals)] for i in range(n)]


def _shell_value(value: Any) -> str:
    if isinstance(value, tuple | list):
        return ",".join(_shell_value(v) for v in value)
    if isinstance(value, bool):
        return "true" if value else "false"
    return f"{value:g}" if isinstance(value, float) else str(value)


def recipe_shell() -> str:
    """The shipped recipe as the bash tables ``scripts/make_checkpoints.sh`` evaluates:
    ``EPISODES``, ``NOISE``, ``DIFFUSION_STEPS``, ``DIFFUSION_SET`` (the ``--set key=value``
    overrides, space-separated), ``STATE_STEPS`` (overridable from the environment),
    ``EPSILON_EPISODES`` and ``EPSILON_STEPS``."""
    specs = [task_spec(t) for t in TASK_NAMES]

    def table(name: str, values: dict[str, str], quote: bool = False) -> str:
        cells = " ".join(f'[{k}]="{v}"' if quote else f"[{k}]={v}" for k, v in values.items())
        return f"declare -A {name}=({cells})"

    state_steps = {s.recipe.state_based_steps for s in specs}
    if len(state_steps) != 1:
        raise ValueError("make_checkpoints.sh takes one State-Based step count for every task")
    eps = [s for s in specs if s.recipe.epsilon_steps is not None]
    lines = [
        table("EPISODES", {s.name: str(s.recipe.episodes) for s in specs}),
        table("NOISE", {s.name: _shell_value(s.recipe.noise) for s in specs}),
        table("DIFFUSION_STEPS", {s.name: str(s.recipe.diffusion_steps) for s in specs}),
        table(
            "DIFFUSION_SET",
            {
                s.name: " ".join(f"{k}={_shell_value(v)}" for k, v in s.recipe.diffusion_overrides)
                for s in specs
            },
            quote=True,
        ),
        f"STATE_STEPS=${{STATE_STEPS:-{state_steps.pop()}}}",
        table("EPSILON_EPISODES", {s.name: str(s.recipe.epsilon_episodes) for s in eps}),
        table("EPSILON_STEPS", {s.name: str(s.recipe.epsilon_steps) for s in eps}),
    ]
    return "\n".join(lines)
