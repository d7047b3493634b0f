"""Gymnasium environment: one car of :class:`IntersectionWorld`.

``reset(seed=s, options={"goal": g})`` starts car 0 with the same jitter as
``IntersectionWorld.reset(..., seed=[s])``; without a goal, one is drawn from the seed on a stream
separate from the jitter (so the start pose says nothing about the goal). Reward: 1.0 on the step
that reaches the correct exit, 0.0 otherwise (the task is judged by its outcome).
``terminated`` on success, wrong exit or crash; ``truncated`` on timeout. ``info``: ``outcome``
(label), ``goal``, ``metrics`` (:meth:`sim.outcome.EpisodeMetrics.as_dict`; ``collisions`` is
None for this task).

The view: with :attr:`IntersectionEnv.display_steps` = k > 1 (a live trial's view),
:meth:`IntersectionEnv.frame_poses` gives k poses of the car between the last two control frames,
interpolated for display only (position linearly, heading along the shorter turn); the simulated
state is never touched.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from sim.actions import sanitize_action
from sim.outcome import Outcome
from sim.scene import Poses, SceneDescription

from .geometry import GOALS, RANGE_ANGLES_DEG, RANGE_MAX_M, goal_index
from .world import ACTION_DIM, OBS_DIM, IntersectionConfig, IntersectionWorld, car_poses

_GOAL_STREAM = 0x60A1  # spawn key of the goal draw, apart from the start-pose jitter


class IntersectionEnv(gym.Env):
    """Drive to the exit of the prompted goal (``u-turn``, ``left``, ``right``, ``straight``)."""

    metadata = {"render_modes": []}

    def __init__(self, config: IntersectionConfig | None = None, render_mode: str | None = None):
        if render_mode is not None:
            raise ValueError(f"IntersectionEnv has no render modes, got {render_mode!r}")
        self.config = config or IntersectionConfig()
        self.world = IntersectionWorld(1, self.config)
        g = self.world.geometry
        reach = g.box_half + max(g.road_lengths.values()) + 20.0
        n_rays = len(RANGE_ANGLES_DEG)
        low = np.array([-reach, -reach, -1.0, -1.0, 0.0, -1.0] + [0.0] * n_rays, np.float32)
        high = np.array(
            [reach, reach, 1.0, 1.0, self.config.vehicle.max_speed, 1.0] + [RANGE_MAX_M] * n_rays,
            dtype=np.float32,
        )
        self.observation_space = gym.spaces.Box(low, high, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.goal: str = GOALS[0]
        self._started = False
        self.display_steps = 1
        """Poses per control frame for a viewer (:meth:`frame_poses`); 1: only the frame's
        end."""
        self._before: tuple[float, float, float] | None = None  # the car before the last step

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        car_seed = int(seed) if seed is not None else int(self.np_random.integers(2**63 - 1))
        goal = (options or {}).get("goal")
        if goal is None:
            rng = np.random.default_rng([car_seed, _GOAL_STREAM])
            goal = GOALS[int(rng.integers(len(GOALS)))]
        goal_index(goal)
        self.goal = str(goal)
        obs = self.world.reset([self.goal], seed=[car_seed])
        self._started = True
        self._before = None
        return self._clip(obs[0]), self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("IntersectionEnv.step called before reset")
        if self.world.done[0]:
            raise RuntimeError("the episode has ended; call reset")
        a = sanitize_action(action, ACTION_DIM)  # wrong shape: ActionShapeError (a ValueError)
        w = self.world
        self._before = (float(w.x[0]), float(w.y[0]), float(w.yaw[0]))
        obs, outcomes, _ = self.world.step(a[None])
        outcome = Outcome(int(outcomes[0]))
        reward = 1.0 if outcome == Outcome.SUCCESS else 0.0
        terminated = outcome in (Outcome.SUCCESS, Outcome.WRONG, Outcome.CRASH)
        truncated = outcome == Outcome.TIMEOUT
        return self._clip(obs[0]), reward, terminated, truncated, self._info()

    def _clip(self, obs: np.ndarray) -> np.ndarray:
        sp = self.observation_space
        return np.clip(obs.astype(np.float32), sp.low, sp.high)

    def _info(self) -> dict[str, Any]:
        m = self.world.metrics(0)
        return {"outcome": m.outcome, "goal": self.goal, "metrics": m.as_dict()}

    def scene(self) -> SceneDescription:
        """Static road, exit markers and the car (see :func:`sim.intersection.build_scene`)."""
        return self.world.scene()

    def poses(self) -> Poses:
        """Current poses of ``road`` and ``car``."""
        return self.world.poses(0)

    def frame_poses(self) -> list[Poses]:
        """The last frame's :attr:`display_steps` poses, oldest first, the current pose last
        (the current pose alone for k = 1 or before the first step)."""
        k = int(self.display_steps)
        if k <= 1 or self._before is None:
            return [self.poses()]
        x0, y0, yaw0 = self._before
        w = self.world
        x1, y1, yaw1 = float(w.x[0]), float(w.y[0]), float(w.yaw[0])
        turn = (yaw1 - yaw0 + math.pi) % (2 * math.pi) - math.pi
        out = []
        for i in range(1, k):
            f = i / k
            out.append(car_poses(x0 + f * (x1 - x0), y0 + f * (y1 - y0), yaw0 + f * turn))
        out.append(self.poses())
        return out

    def tracked_position(self) -> np.ndarray:
        """The car's (x, y), for trajectory plots."""
        return np.array([self.world.x[0], self.world.y[0]])
