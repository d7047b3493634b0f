"""The one copilot interface for No Copilot, the State-Based Copilot and DiSCo.

``make_copilot(config, checkpoint)`` gives a single-episode :class:`Copilot`;
``make_batch_copilot(config, checkpoint)`` gives a :class:`BatchCopilot` that steps N episodes
together (one network call per denoising step for all N). Both are used the same way::

    copilot.reset(first_obs)
    every frame: action, info = copilot.step(obs, corrupted_user_action)

:class:`Copilot` is :class:`BatchCopilot` with N = 1 and the leading axis removed.

Conventions:

- Everything the networks see is normalized with the checkpoint's normalizer; the corrupted
  user action is sanitized (:func:`sim.actions.sanitize_action`) and normalized with the action
  normalizer. Executed actions are blended in task units: ``a = β u_t + (1-β) ã_t`` with the
  *current* corrupted user action ``u_t`` (the blend commutes with the affine normalizer).
- Levels: ``k_sw = round(γ K)``, ``k_ip = round(ρ k_sw)``, rounding halves up.
- DiSCo: a plan is requested at frame 0 and then every ``replan_interval`` frames (default O).
  A plan requested at frame t covers ``a_{t-O+1} … a_{t+R}``; the row for frame ``t+j`` is
  ``O-1+j``. It plays from the frame it becomes available until a newer plan is available.
  Virtual clock: available at ``t + D`` (rows ``O-1+D … 2O+D-2`` with a replan every O frames,
  the last row a one-frame margin); wall clock: at the first frame after the worker finishes.
- History before frame O-1: padded by repeating the first observation (from ``reset``) and the
  first user action (frame 0).
- Seeds: ``"user"`` — the last O user actions, then ``u_t`` repeated R times; ``"hybrid"`` — the
  last O user actions, then the future rows of the plan in use at frame t aligned by absolute
  frame (row for frame f is ``O-1+f-t_plan``), its last row repeated to fill P; user-centric
  while there is no plan yet.
- Frames without a planned action execute the user's action. Before the first plan of an
  episode is available they are *warm-up* frames (``info.warmup``; D frames with the virtual
  clock); after it, each is a *stutter* (``info.stutter``), counted in ``counters["stutters"]``.
- The State-Based Copilot runs every frame on the calling thread (its action for frame t needs
  ``u_t``): noise ``u_t`` to level ``k_sw-1``, denoise ``k_sw`` steps conditioned on ``o_t``.
- Randomness: one ``torch.Generator`` seeded from ``config.seed``; ``reset(obs, seed=s)``
  re-seeds it from ``(config.seed, s)``. With the virtual clock the same seeds and inputs give
  the same actions. ``reset(obs, seeds=[s_0, …])`` instead gives episode i its own generator
  seeded from ``(config.seed, s_i)`` (:meth:`~policies.sampler.PlanNoise.draw_rows`): its noise
  then does not depend on N or on its place in the batch, and equals that of a single-episode
  copilot reset with ``seed=s_i``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.kinds import CLOCKS, COPILOT_KINDS, SEEDINGS, Clock, CopilotKind, Seeding
from policies.checkpoint import (
    Checkpoint,
    CheckpointError,
    default_checkpoint_path,
    load_checkpoint,
    policy_kind_for,
)
from policies.diffusion.modeling import DiffusionPolicy
from policies.realtime import (
    PlanRequest,
    PlanResult,
    PlanScheduler,
    VirtualClockScheduler,
    WallClockScheduler,
)
from policies.sampler import PlanNoise
from sim.actions import sanitize_action
from sim.tasks import ARM_DISCO, UnknownTaskError, task_spec

#: The real-time settings of every DiSCo preset, on every task: a plan is released one frame
#: after it is requested (virtual-clock delay D = 1) and a new one is requested every frame. The
#: paper's D = 4 with a replan every O frames bounds its slower inference; a plan of ours is
#: ready within a frame, and the later a plan plays the later it answers the user's action.
REAL_TIME_PRESET: dict[str, Any] = {"inference_delay": 1, "replan_interval": 1}
#: The State-Based Copilot as the paper ran it: no inpainting, no blending (its γ is the
#: task's, :attr:`sim.tasks.TaskSpec.state_based_gamma`).
STATE_BASED_FIXED: dict[str, Any] = {"rho": 0.0, "beta": 0.0}
#: No Copilot: the user's action, unblended.
NO_COPILOT_FIXED: dict[str, Any] = {"beta": 1.0}


def preset_params(task: str, kind: str) -> dict[str, Any]:
    """The settings of copilot ``kind`` on ``task`` before overrides (see :meth:`preset`).

    DiSCo: the task's :class:`~sim.tasks.DiscoPreset` and :data:`REAL_TIME_PRESET`; State-Based:
    the task's γ, no inpainting or blending; No Copilot: β = 1.
    """
    try:
        spec = task_spec(task)
    except UnknownTaskError as exc:
        raise CopilotConfigError(f"no copilot preset: {exc}") from None
    if kind == "disco":
        return {**REAL_TIME_PRESET, **spec.disco.as_dict()}
    if kind == "state-based":
        return {"gamma": spec.state_based_gamma, **STATE_BASED_FIXED}
    if kind == "none":
        return dict(NO_COPILOT_FIXED)
    raise CopilotConfigError(f"unknown copilot {kind!r}; expected one of {list(COPILOT_KINDS)}")


class CopilotConfigError(ValueError):
    """A copilot setting out of range, or a checkpoint that does not fit the copilot."""


class CopilotInputError(ValueError):
    """An observation or user action of the wrong shape, or a non-finite observation."""


def mixed_seed(base: int, seed: int) -> int:
    """The generator seed of episode seed ``seed`` under copilot seed ``base``."""
    mixed = np.random.SeedSequence([int(base), int(seed)]).generate_state(2)
    return int(mixed[0]) << 32 | int(mixed[1])


def round_half_up(x: float) -> int:
    """Round a non-negative number to the nearest int, halves up (tolerant to float fuzz)."""
    return int(np.floor(x + 0.5 + 1e-9))


def diffusion_levels(gamma: float, rho: float, num_train_timesteps: int) -> tuple[int, int]:
    """``(k_sw, k_ip) = (round(γ K), round(ρ k_sw))``."""
    k_sw = round_half_up(gamma * num_train_timesteps)
    return k_sw, round_half_up(rho * k_sw)


def user_centric_seed(past: torch.Tensor, horizon: int) -> torch.Tensor:
    """U⁰ = the last O user actions ``past`` (N, O, A), then ``u_t`` repeated to ``horizon``."""
    n_obs = past.shape[1]
    return torch.cat((past, past[:, -1:].expand(-1, horizon - n_obs, -1)), dim=1)


def hybrid_seed(
    past: torch.Tensor,
    horizon: int,
    prev_plan: torch.Tensor | None,
    prev_frame: int,
    frame: int,
) -> torch.Tensor:
    """U⁰ = the last O user actions, then ``prev_plan``'s rows for frames ``frame+1 …``.

    ``prev_plan`` (N, P, A) was requested at ``prev_frame``; its row for frame f is
    ``O-1 + f - prev_frame``. Rows past its end repeat its last row. Without a previous plan
    this is :func:`user_centric_seed`.
    """
    if prev_plan is None:
        return user_centric_seed(past, horizon)
    n_obs = past.shape[1]
    last = prev_plan.shape[1] - 1
    rows = [min(n_obs - 1 + (frame + 1 + j - prev_frame), last) for j in range(horizon - n_obs)]
    return torch.cat((past, prev_plan[:, rows]), dim=1)


@dataclass(frozen=True)
class CopilotConfig:
    """How a copilot behaves. A task's settings come from :meth:`preset` (the task registry,
    :mod:`sim.tasks`); the field defaults, the arm tasks' preset, serve direct construction."""

    kind: CopilotKind = "disco"
    gamma: float = ARM_DISCO.gamma  # diffusion ratio γ = k_sw / K
    rho: float = ARM_DISCO.rho  # inpainting ratio ρ = k_ip / k_sw (DiSCo only)
    beta: float = ARM_DISCO.beta  # blending ratio β (1 = the user's action)
    seeding: Seeding = ARM_DISCO.seeding
    replan_interval: int | None = None  # frames between plan requests; None → O
    inference_delay: int | None = None  # virtual-clock delay D in frames; None → checkpoint's
    seed: int = 0
    clock: Clock = "virtual"
    # torch.set_num_threads at creation (process-wide; None leaves it). 1: on a shared machine
    # more intra-op threads made plans much slower under load.
    threads: int | None = 1
    fast: bool = True  # frozen TorchScript body (tested equal to eager)

    def __post_init__(self) -> None:
        if self.kind not in COPILOT_KINDS:
            raise CopilotConfigError(
                f"unknown copilot {self.kind!r}; expected one of {list(COPILOT_KINDS)}"
            )
        for name in ("gamma", "rho", "beta"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not 0.0 <= float(v) <= 1.0:
                raise CopilotConfigError(f"{name} must be a number in [0, 1], got {v!r}")
        if self.seeding not in SEEDINGS:
            raise CopilotConfigError(
                f"seeding must be one of {list(SEEDINGS)}, got {self.seeding!r}"
            )
        if self.clock not in CLOCKS:
            raise CopilotConfigError(f"clock must be one of {list(CLOCKS)}, got {self.clock!r}")
        if self.replan_interval is not None and self.replan_interval < 1:
            raise CopilotConfigError(f"replan_interval must be >= 1, got {self.replan_interval}")
        if self.inference_delay is not None and self.inference_delay < 0:
            raise CopilotConfigError(f"inference_delay must be >= 0, got {self.inference_delay}")
        if self.threads is not None and self.threads < 1:
            raise CopilotConfigError(f"threads must be >= 1, got {self.threads}")

    @classmethod
    def preset(cls, task: str, kind: str = "disco", **overrides: Any) -> CopilotConfig:
        """Copilot ``kind`` at ``task``'s preset (:func:`preset_params`), ``overrides`` applied.

        Every default of a task's copilot comes from here: ``disco evaluate``, ``disco compare``
        and a study's trials build their copilots with it.
        """
        return cls(kind=kind, **{**preset_params(task, kind), **overrides})

    def with_overrides(self, **overrides: Any) -> CopilotConfig:
        return replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class CopilotInfo:
    """What happened at one frame (shared by all N episodes of a batch).

    ``plan``: the raw plan (N, P, A) whose ``row`` was executed (None: no plan played);
    ``plan_frame``: the frame it was requested at; ``latency_ms``: compute time of that plan
    (state-based: of this frame's denoising); ``counters``: running totals since ``reset``.
    """

    frame: int
    plan: np.ndarray | None
    plan_frame: int | None
    row: int | None
    latency_ms: float | None
    stutter: bool
    warmup: bool
    counters: dict[str, int] = field(default_factory=dict)


@dataclass
class _Plan:
    norm: torch.Tensor  # (N, P, A) normalized
    raw: np.ndarray  # (N, P, A) task units
    epoch: int


class BatchCopilot:
    """A copilot for N episodes stepped together (arrays with a leading axis N)."""

    def __init__(self, config: CopilotConfig, policy: DiffusionPolicy | None = None) -> None:
        self.config = config
        self.policy = policy
        if config.kind == "none":
            policy = self.policy = None  # No Copilot needs no network
        else:
            want = "diffusion" if config.kind == "disco" else "state-based"
            if policy is None:
                raise CopilotConfigError(f"copilot {config.kind!r} needs a {want!r} checkpoint")
            if policy.config.kind != want:
                raise CopilotConfigError(
                    f"copilot {config.kind!r} needs a {want!r} policy, got {policy.config.kind!r}"
                )
        self.k_sw = self.k_ip = 0
        self.n_obs_steps = self.horizon = 1
        self.delay = 0
        self.replan_interval = 1
        if policy is not None:
            pc = policy.config
            self.k_sw, self.k_ip = diffusion_levels(
                config.gamma, config.rho, pc.num_train_timesteps
            )
            if config.kind == "state-based":
                self.k_ip = 0
            self.n_obs_steps, self.horizon = pc.n_obs_steps, pc.horizon
            self.delay = (
                pc.inference_delay if config.inference_delay is None else config.inference_delay
            )
            self.replan_interval = config.replan_interval or pc.n_obs_steps
            r = pc.horizon - pc.n_obs_steps
            if config.kind == "disco" and self.delay > r:
                raise CopilotConfigError(
                    f"inference delay D = {self.delay} exceeds R = P - O = {r}: no plan row "
                    "would ever be playable"
                )
            if config.threads is not None:
                torch.set_num_threads(config.threads)
        self._gen = torch.Generator().manual_seed(int(config.seed))
        self._row_gens: list[torch.Generator] | None = None
        self._wall: WallClockScheduler | None = None
        self._planner_priority = 0
        self._scheduler: PlanScheduler | None = None
        self._epoch = 0
        self._n: int | None = None
        self._first_obs: np.ndarray | None = None
        self._counters: dict[str, int] = {}
        self._plan: PlanResult | None = None
        self._frame = 0

    # ------------------------------------------------------------------------- properties
    @property
    def obs_dim(self) -> int | None:
        return None if self.policy is None else self.policy.config.obs_dim

    @property
    def action_dim(self) -> int | None:
        return None if self.policy is None else self.policy.config.action_dim

    @property
    def counters(self) -> dict[str, int]:
        """Running totals since the last ``reset`` (frames, plans, stutters, warm-up frames)."""
        return dict(self._counters)

    @property
    def plan_in_use(self) -> PlanResult | None:
        """The newest plan adopted in this episode (DiSCo), with its request frame."""
        return self._plan if self._n is not None and self.config.kind == "disco" else None

    @property
    def scheduler(self) -> PlanScheduler | None:
        """The plan scheduler of this episode (DiSCo; virtual or wall clock)."""
        return self._scheduler

    @property
    def planner_priority(self) -> int:
        """``SCHED_FIFO`` priority the wall-clock planner thread takes before its next plan
        (0: normal scheduling); see :class:`~policies.realtime.WallClockScheduler`."""
        return self._planner_priority

    @planner_priority.setter
    def planner_priority(self, priority: int) -> None:
        self._planner_priority = max(int(priority), 0)
        if self._wall is not None:
            self._wall.priority = self._planner_priority

    @property
    def planner_obtained(self) -> str | None:
        """What the planner thread got when it raised itself (None: not yet, or no planner)."""
        return None if self._wall is None else self._wall.obtained

    # ------------------------------------------------------------------------- lifecycle
    def reset(
        self,
        first_obs: np.ndarray,
        seed: int | None = None,
        seeds: Sequence[int] | None = None,
    ) -> None:
        """Start N new episodes from observations ``first_obs`` (N, obs_dim).

        ``seed`` re-seeds the batch's one generator; ``seeds`` (one per episode, exclusive with
        ``seed``) gives every episode its own noise stream (module docstring).
        """
        obs = self._check_obs(first_obs)
        if seeds is not None:
            if seed is not None:
                raise CopilotInputError("give seed or seeds, not both")
            if len(seeds) != obs.shape[0]:
                raise CopilotInputError(
                    f"need one seed per episode ({obs.shape[0]}), got {len(seeds)}"
                )
            base = int(self.config.seed)
            self._row_gens = [torch.Generator().manual_seed(mixed_seed(base, s)) for s in seeds]
        else:
            self._row_gens = None
        self._n = obs.shape[0]
        self._rows: torch.Tensor | None = None
        if self.policy is not None:
            self.policy.sampler.warmup(self._n)
        self._first_obs = obs
        self._epoch += 1
        if seed is not None:
            self._gen.manual_seed(mixed_seed(self.config.seed, seed))
        self._frame = 0
        self._obs_hist: torch.Tensor | None = None
        self._user_hist: torch.Tensor | None = None
        self._plan: PlanResult | None = None
        self._counters = {
            "frames": 0,
            "plans_requested": 0,
            "plan_rows": 0,  # batch rows the network planned, summed over plans
            "plans_used": 0,
            "stutters": 0,
            "warmup_frames": 0,
        }
        if self.config.kind == "disco":
            if self.config.clock == "wall":
                if self._wall is None:
                    self._wall = WallClockScheduler(self._make_plan, self._planner_priority)
                self._scheduler = self._wall
            else:
                self._scheduler = VirtualClockScheduler(self._make_plan, self.delay)

    def close(self) -> None:
        """Stop the planner thread (wall clock)."""
        if self._wall is not None:
            self._wall.close()
            self._wall = None

    def __enter__(self) -> BatchCopilot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------- checks
    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float32)
        if o.ndim != 2 or (self.obs_dim is not None and o.shape[1] != self.obs_dim):
            raise CopilotInputError(
                f"observations must be (N, {self.obs_dim or 'obs_dim'}), got {o.shape}"
            )
        if not np.isfinite(o).all():
            raise CopilotInputError("observations contain NaN or inf")
        return o

    # ------------------------------------------------------------------------- stepping
    def step(
        self, obs: np.ndarray, user: np.ndarray, active: np.ndarray | None = None
    ) -> tuple[np.ndarray, CopilotInfo]:
        """The executed actions (N, A) for this frame, and what the copilot did.

        ``active`` (N bools; None: all): the episodes still running. The network runs only
        for those rows — a finished episode costs nothing more — and the others get the
        user's action back. With per-episode noise (``reset(seeds=...)``) an active
        episode's actions do not depend on which others are still running.
        """
        if self._n is None:
            raise CopilotInputError("call reset(first_obs) before step()")
        o = self._check_obs(obs)
        if o.shape[0] != self._n:
            raise CopilotInputError(f"reset with N = {self._n} episodes, got {o.shape[0]}")
        self._rows = self._active_rows(active)
        dim = self.action_dim if self.action_dim is not None else np.asarray(user).shape[-1]
        # The user's action stays float64 end to end, so β = 1 returns it exactly; the network
        # paths take float32 copies.
        u = sanitize_action(user, dim, batch=True)
        if u.shape[0] != self._n:
            raise CopilotInputError(f"reset with N = {self._n} episodes, got {u.shape[0]} actions")
        if self.config.kind == "none":
            action, info = u, self._info(None, None, None, None, False, False)
        elif self.config.kind == "state-based":
            action, info = self._step_state_based(o, u)
        else:
            action, info = self._step_disco(o, u)
        if self._rows is not None:  # finished episodes: the user's action, nothing planned
            idle = np.ones(self._n, dtype=bool)
            idle[self._rows.numpy()] = False
            action = action.copy()
            action[idle] = u[idle]
        self._frame += 1
        self._counters["frames"] += 1
        info.counters = dict(self._counters)
        return action, info

    def _active_rows(self, active: np.ndarray | None) -> torch.Tensor | None:
        """The indices of the active rows (None: every row is active)."""
        if active is None:
            return None
        a = np.asarray(active)
        if a.shape != (self._n,) or a.dtype != np.bool_:
            raise CopilotInputError(f"active must be {self._n} booleans, got {a.dtype} {a.shape}")
        if a.all():
            return None
        return torch.from_numpy(np.flatnonzero(a))

    def _n_rows(self) -> int:
        """Rows the network plans this frame."""
        assert self._n is not None
        return self._n if self._rows is None else int(self._rows.numel())

    def _sample(
        self,
        cond: torch.Tensor,
        seed: torch.Tensor,
        rows: torch.Tensor | None,
        k_ip: int,
        n_known: int,
    ) -> torch.Tensor:
        """The sampler's plan for ``rows`` of the batch (None: all); other rows keep ``seed``."""
        pol = self.policy
        assert pol is not None
        if rows is not None and rows.numel() == 0:
            return seed.clone()
        sub_cond = cond if rows is None else cond[rows]
        sub_seed = seed if rows is None else seed[rows]
        norm = pol.sampler.plan(
            sub_cond,
            sub_seed,
            k_sw=self.k_sw,
            k_ip=k_ip,
            n_known=n_known,
            generator=self._gen,
            noise=self._noise(sub_seed, rows),
        )
        if rows is None:
            return norm
        out = seed.clone()
        out[rows] = norm
        return out

    def _info(
        self,
        plan: np.ndarray | None,
        plan_frame: int | None,
        row: int | None,
        latency: float | None,
        stutter: bool,
        warmup: bool,
    ) -> CopilotInfo:
        return CopilotInfo(self._frame, plan, plan_frame, row, latency, stutter, warmup)

    def _blend(self, user: np.ndarray, planned: np.ndarray) -> np.ndarray:
        b = float(self.config.beta)
        return np.clip(b * user + (1.0 - b) * planned.astype(np.float64), -1.0, 1.0)

    def _step_state_based(self, o: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, CopilotInfo]:
        pol = self.policy
        assert pol is not None
        t0 = time.perf_counter()
        with torch.inference_mode():
            cond = pol.normalizer.obs.normalize(torch.from_numpy(o))
            seed = pol.normalizer.action.normalize(torch.from_numpy(u.astype(np.float32)))
            seed = seed[:, None, :]
            norm = self._sample(cond, seed, self._rows, k_ip=0, n_known=0)
            raw = pol.normalizer.action.unnormalize(norm).numpy()
        latency = (time.perf_counter() - t0) * 1e3
        self._counters["plans_requested"] += 1
        self._counters["plans_used"] += 1
        self._counters["plan_rows"] += self._n_rows()
        info = self._info(raw, self._frame, 0, latency, False, False)
        return self._blend(u, raw[:, 0]), info

    def _push_history(self, o: np.ndarray, u: np.ndarray) -> None:
        ot, ut = torch.from_numpy(o)[:, None], torch.from_numpy(u.astype(np.float32))[:, None]
        if self._obs_hist is None:
            first = torch.from_numpy(self._first_obs)[:, None]
            self._obs_hist = first.repeat(1, self.n_obs_steps, 1)
            self._user_hist = ut.repeat(1, self.n_obs_steps, 1)
        self._obs_hist = torch.cat((self._obs_hist[:, 1:], ot), dim=1)
        self._user_hist = torch.cat((self._user_hist[:, 1:], ut), dim=1)

    def seed_actions(self, frame: int) -> torch.Tensor:
        """The normalized seed U⁰ (N, P, A) for a plan requested at ``frame`` (now)."""
        pol = self.policy
        assert pol is not None and self._user_hist is not None
        past = pol.normalizer.action.normalize(self._user_hist)
        if self.config.seeding == "hybrid" and self._plan is not None:
            return hybrid_seed(past, self.horizon, self._plan.plan.norm, self._plan.frame, frame)
        return user_centric_seed(past, self.horizon)

    def _make_plan(self, request: PlanRequest) -> _Plan:
        pol = self.policy
        assert pol is not None
        with torch.inference_mode():
            norm = self._sample(
                request.global_cond, request.seed, request.rows, self.k_ip, self.n_obs_steps
            )
            raw = pol.normalizer.action.unnormalize(norm).numpy()
        return _Plan(norm, raw, request.epoch)

    def _noise(self, seed: torch.Tensor, rows: torch.Tensor | None = None) -> PlanNoise | None:
        """Per-episode noise for a plan from ``seed`` (the batch's ``rows``, None: all), or
        None when the shared generator draws it."""
        if self._row_gens is None or self.k_sw == 0:
            return None
        gens = self._row_gens if rows is None else [self._row_gens[int(i)] for i in rows]
        shape = (int(seed.shape[0]), int(seed.shape[1]), int(seed.shape[2]))
        return PlanNoise.draw_rows(shape, self.k_sw, self.k_ip, gens)

    def _adopt(self) -> None:
        assert self._scheduler is not None
        res = self._scheduler.poll(self._frame)
        if res is None or res.plan.epoch != self._epoch:
            return
        if self._plan is None or res.frame > self._plan.frame:
            self._plan = res
            self._counters["plans_used"] += 1

    def _step_disco(self, o: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, CopilotInfo]:
        pol = self.policy
        assert pol is not None and self._scheduler is not None
        t = self._frame
        self._push_history(o, u)
        self._adopt()
        if t % self.replan_interval == 0:
            with torch.inference_mode():
                request = PlanRequest(
                    frame=t,
                    global_cond=pol.normalized_obs_history(self._obs_hist),
                    seed=self.seed_actions(t),
                    epoch=self._epoch,
                    rows=self._rows,
                )
            self._scheduler.submit(request)
            self._counters["plans_requested"] += 1
            self._counters["plan_rows"] += self._n_rows()
            self._adopt()
        plan = self._plan
        row = None if plan is None else self.n_obs_steps - 1 + (t - plan.frame)
        if plan is not None and row < self.horizon:
            info = self._info(plan.plan.raw, plan.frame, row, plan.latency_ms, False, False)
            return self._blend(u, plan.plan.raw[:, row]), info
        warmup = plan is None
        self._counters["warmup_frames" if warmup else "stutters"] += 1
        latency = None if plan is None else plan.latency_ms
        return u.copy(), self._info(
            None, None if plan is None else plan.frame, None, latency, not warmup, warmup
        )


class Copilot:
    """One episode: :class:`BatchCopilot` with N = 1 and 1-D arrays."""

    def __init__(self, config: CopilotConfig, policy: DiffusionPolicy | None = None) -> None:
        self.batch = BatchCopilot(config, policy)

    @property
    def config(self) -> CopilotConfig:
        return self.batch.config

    @property
    def planner_priority(self) -> int:
        """See :attr:`BatchCopilot.planner_priority`."""
        return self.batch.planner_priority

    @planner_priority.setter
    def planner_priority(self, priority: int) -> None:
        self.batch.planner_priority = priority

    @property
    def planner_obtained(self) -> str | None:
        """See :attr:`BatchCopilot.planner_obtained`."""
        return self.batch.planner_obtained

    def reset(self, first_obs: np.ndarray, seed: int | None = None) -> None:
        self.batch.reset(np.asarray(first_obs, dtype=np.float32)[None, :], seed=seed)

    def step(self, obs: np.ndarray, user: np.ndarray) -> tuple[np.ndarray, CopilotInfo]:
        """The executed action (A,) for this frame, and what the copilot did."""
        u = np.asarray(user, dtype=np.float64)
        if u.ndim != 1:
            raise CopilotInputError(f"user action must be 1-D, got shape {u.shape}")
        action, info = self.batch.step(np.asarray(obs, dtype=np.float32)[None, :], u[None, :])
        return action[0], info

    def close(self) -> None:
        self.batch.close()

    def __enter__(self) -> Copilot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _policy_for(
    config: CopilotConfig,
    checkpoint: Checkpoint | str | Path | None,
    task: str | None,
) -> DiffusionPolicy | None:
    if config.kind == "none":
        return None
    want = policy_kind_for(config.kind)
    if checkpoint is None:
        if task is None:
            raise CopilotConfigError(f"copilot {config.kind!r} needs a {want!r} checkpoint")
        checkpoint = default_checkpoint_path(task, want)
    if not isinstance(checkpoint, Checkpoint):
        checkpoint = load_checkpoint(checkpoint, kind=want, task=task)
    elif checkpoint.kind != want:
        where = checkpoint.path or "<in memory>"
        raise CheckpointError(
            f"checkpoint {where} holds a {checkpoint.kind!r} policy, need {want!r}"
        )
    return checkpoint.policy(fast=config.fast, threads=config.threads)


def make_batch_copilot(
    config: CopilotConfig,
    checkpoint: Checkpoint | str | Path | None = None,
    *,
    task: str | None = None,
) -> BatchCopilot:
    """A copilot for N episodes at once (N is set by ``reset``)."""
    return BatchCopilot(config, _policy_for(config, checkpoint, task))


def make_copilot(
    config: CopilotConfig,
    checkpoint: Checkpoint | str | Path | None = None,
    *,
    task: str | None = None,
) -> Copilot:
    """A single-episode copilot. ``checkpoint``: the policy for ``config.kind`` (none: None)."""
    return Copilot(config, _policy_for(config, checkpoint, task))
