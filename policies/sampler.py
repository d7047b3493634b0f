"""The hand-written reverse-diffusion loop: SDEdit seeding + RePaint-style inpainting (DiSCo).

One plan, for a batch of B episodes, in normalized action space:

1. ``k_sw = 0`` returns the seed unchanged.
2. Forward: ``X = q_sample(U⁰, k_sw - 1, ε)`` (or pure noise when there is no seed).
3. Reverse: for levels ``k = k_sw-1 … 0`` one DDPM step (:meth:`NoiseSchedule.step`) conditioned
   on the observations. During the *first* ``k_ip`` steps, after the step, rows ``0 … n_known-1``
   are overwritten with ``q_sample(U⁰[:, :n_known], k - 1, fresh ε)`` — and with the clean
   ``U⁰`` rows after the step that reaches the clean sample (new level "-1").

Speed: FiLM conditioning depends only on the level and the observations, so the sampler keeps a
per-level table (the step-embedding part of every block's FiLM, computed once per weight set)
and per plan adds the observation part for all levels in one batched call; the loop then runs
only the convolutional body. The fast path runs the whole loop (body, step arithmetic and
inpainting) as one frozen TorchScript module (:class:`ReverseLoop`); the eager path runs the
same steps in Python (and is the one that can record a :class:`PlanTrace`). Both are tested
equal to the eager ``ConditionalUnet1D.forward`` and to diffusers' ``DDPMScheduler`` loop.
Small batches turn oneDNN convolutions off for the plan (see :data:`MKLDNN_MIN_BATCH`); large
ones (batched evaluation) run the body on the channels-last engine with fused C kernels when
they could be built (:data:`ENGINE_MIN_BATCH`, :mod:`policies.diffusion.engine`).

Noise order (when drawn from a generator): one ``randn`` call of shape
``(1 + n_step + n_inpaint, B, P, A)`` — index 0 is the forward noise, the next ``n_step``
(``= k_sw - 1``) are the step noises of levels ``k_sw-1 … 1``, the rest are the re-noising draws
of the inpainting steps whose new level is ≥ 0 (rows ``0 … n_known-1`` used).
:meth:`PlanNoise.draw_rows` makes the same draws row by row, one generator per episode.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from policies.diffusion.engine import ChannelsLastBody
from policies.diffusion.loop import FusedReverseLoop
from policies.diffusion.modeling import DiffusionModel, UnetBody
from policies.schedule import ddpm_step, q_sample_scalar

#: Batch size from which oneDNN (mkldnn) convolutions beat ATen's im2col path on these
#: sequence lengths (measured on a 30-step plan of the default network, one thread: ATen's path
#: is faster for small batches, oneDNN far faster for large ones; docs/performance.md).
MKLDNN_MIN_BATCH = 12

#: Batch size from which a fast sampler runs its body on the channels-last engine with fused
#: kernels (:mod:`policies.diffusion.engine`) instead of the frozen TorchScript loop (measured
#: on the intersection network, 30-step plan, one thread: faster at every batch size from 2;
#: docs/performance.md, ``disco bench sweep``). A batch-1 plan (a live copilot) takes the fused
#: reverse loop instead (:mod:`policies.diffusion.loop`): one C call for the whole plan, which
#: holds no interpreter lock — the engine, stepped from Python, would hold it between its
#: operations, and the study's control loop shares that lock with its copilot's planning thread.
ENGINE_MIN_BATCH = 2


@contextmanager
def _mkldnn(enabled: bool) -> Iterator[None]:
    """Switch oneDNN convolutions on or off (process-wide) for the duration of a plan."""
    before = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = enabled
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = before


class SamplerError(ValueError):
    """Inconsistent plan arguments (levels out of range, wrong shapes, missing seed)."""


@dataclass
class PlanNoise:
    """Every random draw of one plan, given explicitly (tests, reproducible comparisons)."""

    forward: torch.Tensor  # (B, P, A): noise of the forward q_sample (or the pure-noise start)
    steps: torch.Tensor  # (k_sw - 1, B, P, A): step noise of levels k_sw-1 … 1
    inpaint: torch.Tensor  # (n, B, ≥ n_known, A): re-noising of inpainting steps with level ≥ 0

    @staticmethod
    def counts(k_sw: int, k_ip: int) -> tuple[int, int]:
        """(step noises, inpainting noises) a plan with these levels consumes."""
        n_step = max(k_sw - 1, 0)
        n_inpaint = max(min(k_ip, k_sw - 1), 0)  # the step that reaches level -1 uses U⁰ itself
        return n_step, n_inpaint

    @classmethod
    def draw(
        cls,
        shape: tuple[int, int, int],
        k_sw: int,
        k_ip: int,
        generator: torch.Generator | None,
    ) -> PlanNoise:
        """All draws of one plan in one ``randn`` call (order in the module docstring)."""
        n_step, n_inpaint = cls.counts(k_sw, k_ip)
        z = torch.randn((1 + n_step + n_inpaint, *shape), generator=generator)
        return cls(forward=z[0], steps=z[1 : 1 + n_step], inpaint=z[1 + n_step :])

    @classmethod
    def draw_rows(
        cls,
        shape: tuple[int, int, int],
        k_sw: int,
        k_ip: int,
        generators: Sequence[torch.Generator],
    ) -> PlanNoise:
        """Row ``b``'s draws from ``generators[b]`` alone (one generator per episode).

        Row ``b`` equals ``draw((1, P, A), k_sw, k_ip, generators[b])``, so an episode's noise
        does not depend on the batch size or on its place in the batch.
        """
        if len(generators) != shape[0]:
            raise SamplerError(f"need {shape[0]} generators (one per row), got {len(generators)}")
        n_step, n_inpaint = cls.counts(k_sw, k_ip)
        rows = [
            torch.randn((1 + n_step + n_inpaint, 1, *shape[1:]), generator=g) for g in generators
        ]
        z = torch.cat(rows, dim=1)
        return cls(forward=z[0], steps=z[1 : 1 + n_step], inpaint=z[1 + n_step :])


@dataclass
class StepRecord:
    """What one reverse step did: its level, and the level inpainted rows were set to.

    ``inpaint_level`` is None when the step did not inpaint, ``-1`` when the known rows were set
    to the clean seed. ``x_in`` / ``x_out`` are copies of the sample before / after the step.
    """

    index: int
    level: int
    inpaint_level: int | None
    x_in: torch.Tensor
    x_out: torch.Tensor


@dataclass
class PlanTrace:
    """A trace of one plan (pass an empty one to :meth:`Sampler.plan` to fill it)."""

    start_level: int | None = None  # the level the seed was noised to (None: k_sw = 0)
    x_start: torch.Tensor | None = None
    steps: list[StepRecord] = field(default_factory=list)

    @property
    def levels(self) -> list[int]:
        return [s.level for s in self.steps]

    @property
    def inpaint_levels(self) -> list[int | None]:
        return [s.inpaint_level for s in self.steps]


class ReverseLoop(torch.nn.Module):
    """The whole reverse loop as one module, so it can run as frozen TorchScript.

    Same arithmetic as the Python loop in :meth:`Sampler.plan` (both call
    :func:`ddpm_step` and :func:`q_sample_scalar`); per-step constants come in as lists.
    """

    def __init__(self, body: UnetBody) -> None:
        super().__init__()
        self.body = body

    def forward(
        self,
        x: torch.Tensor,
        films: torch.Tensor,
        s1: list[float],
        s2: list[float],
        c0: list[float],
        c1: list[float],
        std: list[float],
        step_noise: torch.Tensor,
        known: torch.Tensor,
        ip_a: list[float],
        ip_s: list[float],
        ip_noise: torch.Tensor,
        k_ip: int,
        clip_range: float,
        prediction: list[int],
    ) -> torch.Tensor:
        n = len(s1)
        n_known = known.shape[1]
        for i in range(n):
            eps = self.body(x, films[i])
            noise: torch.Tensor | None = None
            if i < n - 1:
                noise = step_noise[i]
            x = ddpm_step(
                x, eps, s1[i], s2[i], c0[i], c1[i], std[i], noise, clip_range, prediction[i]
            )
            if i < k_ip and n_known > 0:
                if i < n - 1:
                    x[:, :n_known] = q_sample_scalar(
                        known, ip_a[i], ip_s[i], ip_noise[i, :, :n_known]
                    )
                else:
                    x[:, :n_known] = known
        return x


class Sampler:
    """Fast DDPM/SDEdit/inpainting sampler for one :class:`DiffusionModel`.

    The sampler snapshots the model's weights (per-level FiLM table, frozen body): call
    :meth:`refresh` after changing them. ``threads`` (if given) is passed to
    ``torch.set_num_threads``, which is process-wide.
    """

    def __init__(self, model: DiffusionModel, *, fast: bool = True, threads: int | None = None):
        if threads is not None:
            if threads < 1:
                raise SamplerError(f"threads must be >= 1, got {threads}")
            torch.set_num_threads(int(threads))
        self.model = model
        self.schedule = model.schedule
        self.fast = bool(fast)
        self.refresh()

    def refresh(self) -> None:
        """Recompute the per-level FiLM table and the frozen body from the current weights."""
        unet = self.model.unet
        d = unet.step_encoder[1].in_features
        blocks = unet.res_blocks()
        weight = torch.cat([b.film.weight for b in blocks], dim=0).detach()  # (F, d + G)
        bias = torch.cat([b.film.bias for b in blocks], dim=0).detach()
        self._w_obs = weight[:, d:].contiguous()
        with torch.inference_mode():
            levels = torch.arange(self.schedule.num_train_timesteps)
            emb = unet.step_encoder(levels)
            self._level_film = F.linear(F.mish(emb), weight[:, :d], bias)  # (K, F)
        self._body: torch.nn.Module = unet.body
        self._loop: torch.nn.Module | None = None
        self._engine: ChannelsLastBody | None = None
        self._engine_tried = False  # built on the first batched plan (a live copilot never is)
        self._fused: FusedReverseLoop | None = None
        self._fused_tried = False  # built on the first batch-1 plan
        self._level_film_rev = self._level_film.flip(0).contiguous()  # levels K-1 … 0
        self._warm: set[int] = set()
        if self.fast:
            was_training = unet.training
            unet.eval()
            with torch.no_grad(), warnings.catch_warnings():
                # TorchScript is deprecated in favour of torch.compile, which takes long to
                # compile a U-Net on a CPU and was not faster than frozen TorchScript here
                # (docs/history.md, "Inference speed"); it still works in torch 2.13.
                warnings.simplefilter("ignore", DeprecationWarning)
                self._body = torch.jit.freeze(torch.jit.script(unet.body))
                self._loop = torch.jit.freeze(torch.jit.script(ReverseLoop(unet.body).eval()))
            unet.train(was_training)
            self.warmup(1)

    def batched_engine(self) -> ChannelsLastBody | None:
        """The fused-kernel engine for batched plans (None: slow path; built on first use)."""
        if self.fast and not self._engine_tried:
            self._engine_tried = True
            self._engine = ChannelsLastBody.create(self.model.unet.body)
        return self._engine

    def live_loop(self) -> FusedReverseLoop | None:
        """The fused C reverse loop for batch-1 plans (None: the frozen TorchScript loop)."""
        if self.fast and not self._fused_tried:
            self._fused_tried = True
            cfg = self.model.config
            self._fused = FusedReverseLoop.create(self.model.unet.body, cfg.horizon, cfg.action_dim)
        return self._fused

    def warmup(self, batch_size: int) -> None:
        """Run the frozen body a few times at this batch size.

        TorchScript's profiling executor optimizes a graph for the shapes it has seen during
        its first calls; doing that here keeps the first real plan from paying for it.
        """
        if not self.fast or batch_size in self._warm:
            return
        cfg = self.model.config
        x = torch.zeros(batch_size, cfg.horizon, cfg.action_dim)
        film = torch.zeros(batch_size, self._level_film.shape[1], 1)
        with torch.inference_mode():
            for _ in range(3):
                self._body(x, film)
            for _ in range(3):  # a 2-step inpainting plan exercises every branch of the loop
                self.plan(
                    torch.zeros(batch_size, cfg.global_cond_dim), x, k_sw=2, k_ip=2, n_known=1
                )
        self._warm.add(batch_size)

    def film(self, levels: list[int], global_cond: torch.Tensor) -> torch.Tensor:
        """FiLM parameters of every (level, episode): ``(len(levels), B, F, 1)``.

        Equal to ``unet.film(unet.condition(k, global_cond))`` per level, in one batched call.
        The reverse-loop case (levels ``k-1 … 0``) is a view of the per-level table.
        """
        lv, obs_part = self._film_parts(levels, global_cond)
        return (lv[:, None, :] + obs_part[None, :, :]).unsqueeze(-1)

    def _film_parts(
        self, levels: list[int], global_cond: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The FiLM parameters as (level part ``(n, F)``, observation part ``(B, F)``)."""
        obs_part = F.linear(F.mish(global_cond), self._w_obs)  # (B, F)
        n = len(levels)
        K = self.schedule.num_train_timesteps
        if n and list(levels) == list(range(n - 1, -1, -1)):
            lv = self._level_film_rev[K - n :]
        else:
            lv = self._level_film[torch.as_tensor(levels, dtype=torch.long)]  # (n, F)
        return lv, obs_part

    def _check(
        self,
        global_cond: torch.Tensor,
        seed: torch.Tensor | None,
        k_sw: int,
        k_ip: int,
        n_known: int,
    ) -> tuple[int, int, int]:
        cfg = self.model.config
        K = self.schedule.num_train_timesteps
        if not 0 <= k_sw <= K:
            raise SamplerError(f"k_sw must be in 0 … K = {K}, got {k_sw}")
        if not 0 <= k_ip <= k_sw:
            raise SamplerError(f"k_ip must be in 0 … k_sw = {k_sw}, got {k_ip}")
        if global_cond.dim() != 2 or global_cond.shape[1] != cfg.global_cond_dim:
            raise SamplerError(
                f"global_cond must be (B, {cfg.global_cond_dim}), got {tuple(global_cond.shape)}"
            )
        b = global_cond.shape[0]
        shape = (b, cfg.horizon, cfg.action_dim)
        if seed is None:
            if k_ip > 0 or k_sw == 0:
                raise SamplerError("inpainting (k_ip > 0) and k_sw = 0 need a seed")
        elif tuple(seed.shape) != shape:
            raise SamplerError(f"seed must be {shape}, got {tuple(seed.shape)}")
        if not 0 <= n_known <= cfg.horizon:
            raise SamplerError(f"n_known must be in 0 … P = {cfg.horizon}, got {n_known}")
        return shape

    def plan(
        self,
        global_cond: torch.Tensor,
        seed: torch.Tensor | None,
        *,
        k_sw: int,
        k_ip: int = 0,
        n_known: int = 0,
        generator: torch.Generator | None = None,
        noise: PlanNoise | None = None,
        trace: PlanTrace | None = None,
    ) -> torch.Tensor:
        """Denoise ``seed`` (B, P, A) from level ``k_sw - 1`` to clean, inpainting as above.

        ``global_cond``: normalized, flattened observations (B, O · obs_dim). Returns the
        normalized plan (B, P, A). ``seed=None`` starts from pure noise (Diffusion Policy).
        """
        shape = self._check(global_cond, seed, k_sw, k_ip, n_known)
        with torch.inference_mode(), _mkldnn(shape[0] >= MKLDNN_MIN_BATCH):
            if k_sw == 0:
                if trace is not None:
                    trace.start_level = None
                return seed.clone()
            if noise is None:
                noise = PlanNoise.draw(shape, k_sw, k_ip, generator)
            n_step, n_inpaint = PlanNoise.counts(k_sw, k_ip)
            if noise.steps.shape[0] < n_step or noise.inpaint.shape[0] < n_inpaint:
                raise SamplerError(f"explicit noise too short for k_sw = {k_sw}, k_ip = {k_ip}")
            sched = self.schedule
            start = k_sw - 1
            x = (
                noise.forward.clone()
                if seed is None
                else sched.q_sample(seed, start, noise.forward)
            )
            known = None if seed is None else seed[:, :n_known]
            if trace is not None:
                trace.start_level = start
                trace.x_start = x.clone()
            levels = list(range(start, -1, -1))
            engine = (
                self.batched_engine() if shape[0] >= ENGINE_MIN_BATCH and trace is None else None
            )
            if engine is None:
                films = self.film(levels, global_cond)
                if self._loop is not None and trace is None:
                    return self._run_loop(x, films, levels, known, noise, k_ip, n_known)
            else:  # one level's FiLM at a time: all levels at once is (n, B, F), tens of MB
                level_film, obs_film = self._film_parts(levels, global_cond)
            body = self._body if engine is None else engine
            for i, k in enumerate(levels):
                x_in = x.clone() if trace is not None else x
                eps = body(x, films[i] if engine is None else obs_film + level_film[i])
                x = sched.step(eps, k, x, noise=noise.steps[i] if k > 0 else None)
                inpaint_level = None
                if i < k_ip and n_known > 0:
                    inpaint_level = k - 1
                    if inpaint_level >= 0:
                        x[:, :n_known] = sched.q_sample(
                            known, inpaint_level, noise.inpaint[i, :, :n_known]
                        )
                    else:
                        x[:, :n_known] = known
                if trace is not None:
                    trace.steps.append(StepRecord(i, k, inpaint_level, x_in, x.clone()))
            return x

    def _run_loop(
        self,
        x: torch.Tensor,
        films: torch.Tensor,
        levels: list[int],
        known: torch.Tensor | None,
        noise: PlanNoise,
        k_ip: int,
        n_known: int,
    ) -> torch.Tensor:
        sched = self.schedule
        cs = [sched.coefficients(k) for k in levels]
        qs = [sched.q_coefficients(k - 1) if k > 0 else (1.0, 0.0) for k in levels]
        if known is None or n_known == 0:
            known = x.new_zeros(x.shape[0], 0, x.shape[2])
        clip = sched.clip_sample_range if sched.clip_sample else -1.0
        loop = self.live_loop() if x.shape[0] == 1 else None
        tensors = (x, films, noise.steps, known, noise.inpaint)
        if loop is not None and not all(
            t.dtype == torch.float32 and t.device.type == "cpu" for t in tensors
        ):
            loop = None  # explicit noise of another dtype: TorchScript promotes it, C cannot
        if loop is None:
            assert self._loop is not None
            loop = self._loop
        return loop(
            x,
            films,
            [c.sqrt_one_minus_alpha_prod for c in cs],
            [c.sqrt_alpha_prod for c in cs],
            [c.x0_coeff for c in cs],
            [c.sample_coeff for c in cs],
            [c.std for c in cs],
            noise.steps,
            known,
            [q[0] for q in qs],
            [q[1] for q in qs],
            noise.inpaint,
            k_ip,
            clip,
            [sched.predictions[k] for k in levels],
        )
