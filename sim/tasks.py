"""The task registry: one place that knows which tasks exist and how to build their parts.

Everything above ``sim`` (copilots, the study, the CLI) names tasks by these strings and asks
this module for environments, experts and facts, so adding a task is a change here only.

Every per-task setting lives in the task's :class:`TaskSpec` too, and nowhere else: the copilot
presets (:class:`DiscoPreset`, the State-Based Copilot's γ) that a study condition, ``disco
evaluate`` and ``disco compare`` fall back to, the DiSCo conditions ``disco compare`` runs, the
demo defaults of ``disco demos``, the surrogate pilots' gain, the simulated evaluation's batch
size and measures, and the trajectory plots' layout.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

import gymnasium as gym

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
    (``meta/info.json``'s ``robot_type``).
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
    state_based_gamma: float = STATE_BASED_GAMMA
    demo_noise: float = 0.0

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
