"""The one DDPM noise schedule used by training, the sampler and every copilot.

Levels are indexed as diffusers indexes them: ``k = 0 … K-1``, ``x_k = sqrt(ᾱ_k) x_0 +
sqrt(1-ᾱ_k) ε``, and one reverse :meth:`NoiseSchedule.step` maps level ``k`` to level ``k-1``
(from ``k = 0`` to the clean sample). The math is that of diffusers' ``DDPMScheduler`` with
``beta_schedule="squaredcos_cap_v2"``, ``prediction_type="epsilon"`` (or the others),
``clip_sample=True`` and ``variance_type="fixed_small"``, evaluated in float32 in the same
order, so a loop built on this class reproduces diffusers' trajectory for the same network
and the same noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from policies.diffusion.configuration import PREDICTION_TYPES  # noqa: F401  (re-exported)

BETA_SCHEDULES: tuple[str, ...] = ("squaredcos_cap_v2",)

OUTPUT_CODES: dict[str, int] = {"epsilon": 0, "sample": 1, "v_prediction": 2}
"""How :func:`ddpm_step` reads the network's output, by diffusers' prediction type."""


class ScheduleError(ValueError):
    """A bad schedule parameter or a noise level outside ``0 … K-1``."""


def squaredcos_cap_v2_betas(num_train_timesteps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Glide's cosine betas: ``β_i = min(1 - ᾱ(t_{i+1}) / ᾱ(t_i), max_beta)``, float32."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(
            1 - alpha_bar((i + 1) / num_train_timesteps) / alpha_bar(i / num_train_timesteps),
            max_beta,
        )
        for i in range(num_train_timesteps)
    ]
    return torch.tensor(betas, dtype=torch.float32)


@dataclass(frozen=True)
class StepCoefficients:
    """The constants of one reverse step from level ``k`` (python floats, float32-exact)."""

    sqrt_one_minus_alpha_prod: float  # sqrt(1 - ᾱ_k): scales ε in the x0 estimate
    sqrt_alpha_prod: float  # sqrt(ᾱ_k): divides in the x0 estimate
    x0_coeff: float  # coefficient of the clipped x0 in the posterior mean
    sample_coeff: float  # coefficient of x_k in the posterior mean
    std: float  # posterior standard deviation ("fixed_small"); 0 at k = 0


class NoiseSchedule:
    """DDPM with ``K`` training levels; owns betas, ᾱ and the per-level step coefficients."""

    def __init__(
        self,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        clip_sample: bool = True,
        clip_sample_range: float = 1.0,
        prediction_type: str = "epsilon",
        hybrid_level: int = 30,
    ) -> None:
        if num_train_timesteps < 1:
            raise ScheduleError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
        if beta_schedule not in BETA_SCHEDULES:
            raise ScheduleError(
                f"unknown beta_schedule {beta_schedule!r}; expected one of {list(BETA_SCHEDULES)}"
            )
        if clip_sample_range <= 0:
            raise ScheduleError(f"clip_sample_range must be > 0, got {clip_sample_range}")
        if prediction_type not in PREDICTION_TYPES:
            raise ScheduleError(
                f"unknown prediction_type {prediction_type!r}; expected one of "
                f"{list(PREDICTION_TYPES)}"
            )
        if not 0 <= hybrid_level <= num_train_timesteps:
            raise ScheduleError(
                f"hybrid_level must be in 0 … {num_train_timesteps}, got {hybrid_level}"
            )
        self.prediction_type = prediction_type
        self.hybrid_level = int(hybrid_level)
        self.num_train_timesteps = int(num_train_timesteps)
        self.predictions: list[int] = [
            (1 if k >= self.hybrid_level else 0)
            if prediction_type == "hybrid"
            else OUTPUT_CODES[prediction_type]
            for k in range(self.num_train_timesteps)
        ]
        """Per level, how :func:`ddpm_step` reads the network's output (0 ε, 1 x0, 2 v)."""
        self.clip_sample = bool(clip_sample)
        self.clip_sample_range = float(clip_sample_range)
        self.betas = squaredcos_cap_v2_betas(self.num_train_timesteps)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)
        self.sqrt_alphas_cumprod = self.alphas_cumprod**0.5
        self.sqrt_one_minus_alphas_cumprod = (1 - self.alphas_cumprod) ** 0.5
        self._coeffs = [self._coefficients(k) for k in range(self.num_train_timesteps)]
        self._q = [
            (float(a), float(s))
            for a, s in zip(
                self.sqrt_alphas_cumprod, self.sqrt_one_minus_alphas_cumprod, strict=True
            )
        ]

    def _coefficients(self, k: int) -> StepCoefficients:
        # Same float32 expressions, in the same order, as diffusers' DDPMScheduler.step.
        one = torch.tensor(1.0)
        alpha_prod_t = self.alphas_cumprod[k]
        alpha_prod_t_prev = self.alphas_cumprod[k - 1] if k > 0 else one
        beta_prod_t = 1 - alpha_prod_t
        beta_prod_t_prev = 1 - alpha_prod_t_prev
        current_alpha_t = alpha_prod_t / alpha_prod_t_prev
        current_beta_t = 1 - current_alpha_t
        x0_coeff = (alpha_prod_t_prev ** (0.5) * current_beta_t) / beta_prod_t
        sample_coeff = current_alpha_t ** (0.5) * beta_prod_t_prev / beta_prod_t
        variance = torch.clamp(beta_prod_t_prev / beta_prod_t * current_beta_t, min=1e-20)
        std = float(variance**0.5) if k > 0 else 0.0
        return StepCoefficients(
            sqrt_one_minus_alpha_prod=float(beta_prod_t ** (0.5)),
            sqrt_alpha_prod=float(alpha_prod_t ** (0.5)),
            x0_coeff=float(x0_coeff),
            sample_coeff=float(sample_coeff),
            std=std,
        )

    def check_level(self, k: int) -> int:
        """``k`` as an int, or a :class:`ScheduleError` if it is not a level ``0 … K-1``."""
        if not 0 <= int(k) < self.num_train_timesteps:
            raise ScheduleError(
                f"noise level {k} outside 0 … {self.num_train_timesteps - 1} (K = "
                f"{self.num_train_timesteps})"
            )
        return int(k)

    def coefficients(self, k: int) -> StepCoefficients:
        """The reverse-step constants for level ``k``."""
        return self._coeffs[self.check_level(k)]

    def q_coefficients(self, k: int) -> tuple[float, float]:
        """``(sqrt(ᾱ_k), sqrt(1-ᾱ_k))`` as python floats."""
        return self._q[self.check_level(k)]

    def q_sample(
        self, x0: torch.Tensor, k: int | torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        """Forward-diffuse ``x0`` to level ``k`` (an int, or one level per batch row)."""
        if isinstance(k, int):
            a, s = self.q_coefficients(k)
            return q_sample_scalar(x0, a, s, noise)
        a, s = self._row_coefficients(k, x0)
        return a * x0 + s * noise

    def _row_coefficients(
        self, k: torch.Tensor, like: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``sqrt(ᾱ_k)`` and ``sqrt(1-ᾱ_k)`` for one level per batch row, shaped to broadcast."""
        k = k.long()
        if k.numel() and (int(k.min()) < 0 or int(k.max()) >= self.num_train_timesteps):
            raise ScheduleError(f"noise levels outside 0 … {self.num_train_timesteps - 1}")
        shape = (-1,) + (1,) * (like.dim() - 1)
        a = self.sqrt_alphas_cumprod.to(like.dtype)[k].reshape(shape)
        s = self.sqrt_one_minus_alphas_cumprod.to(like.dtype)[k].reshape(shape)
        return a, s

    def step(
        self,
        eps: torch.Tensor,
        k: int,
        x_k: torch.Tensor,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """One reverse DDPM step from level ``k`` to ``k-1`` given the network's output ``eps``.

        x0 is estimated from the output (ε, x0 itself or v, by ``prediction_type`` and, for
        ``hybrid``, by the level), clipped
        to ``±clip_sample_range``, and the posterior mean plus
        ``std_k · z`` is returned. ``z`` is ``noise`` if given, else drawn from ``generator``
        (only for ``k > 0``; level 0 adds no noise).
        """
        c = self.coefficients(k)
        if k > 0 and noise is None:
            noise = torch.randn(x_k.shape, generator=generator, dtype=x_k.dtype)
        return ddpm_step(
            x_k,
            eps,
            c.sqrt_one_minus_alpha_prod,
            c.sqrt_alpha_prod,
            c.x0_coeff,
            c.sample_coeff,
            c.std,
            noise if k > 0 else None,
            self.clip_sample_range if self.clip_sample else -1.0,
            self.predictions[k],
        )

    def target(self, x0: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """What the network is trained to output for ``x_k = q_sample(x0, k, noise)``."""
        if self.prediction_type == "epsilon":
            return noise
        if self.prediction_type == "sample":
            return x0
        if self.prediction_type == "hybrid":
            rows = (k >= self.hybrid_level).reshape((-1,) + (1,) * (x0.dim() - 1))
            return torch.where(rows, x0, noise)
        a, s = self._row_coefficients(k, x0)
        return a * noise - s * x0


def ddpm_step(
    x_k: torch.Tensor,
    eps: torch.Tensor,
    sqrt_one_minus_alpha_prod: float,
    sqrt_alpha_prod: float,
    x0_coeff: float,
    sample_coeff: float,
    std: float,
    noise: torch.Tensor | None,
    clip_range: float,
    prediction: int = 0,
) -> torch.Tensor:
    """The reverse-step arithmetic (TorchScript-compatible; ``clip_range < 0``: no clipping).

    x0 = (x_k - sqrt(1-ᾱ_k) ε) / sqrt(ᾱ_k) for ``prediction`` 0 (ε), the output itself for 1
    (x0), sqrt(ᾱ_k) x_k - sqrt(1-ᾱ_k) v for 2 (v); clipped; returns the posterior mean
    ``x0_coeff · x0 + sample_coeff · x_k`` plus ``std · noise`` (fused, in place on fresh
    tensors). Shared by :meth:`NoiseSchedule.step` and the sampler's scripted loop.
    """
    if prediction == 1:
        x0 = eps.clone()
    elif prediction == 2:
        x0 = torch.mul(x_k, sqrt_alpha_prod).sub_(eps, alpha=sqrt_one_minus_alpha_prod)
    else:
        x0 = torch.add(x_k, eps, alpha=-sqrt_one_minus_alpha_prod).div_(sqrt_alpha_prod)
    if clip_range >= 0:
        x0.clamp_(-clip_range, clip_range)
    prev = x0.mul_(x0_coeff).add_(x_k, alpha=sample_coeff)
    if noise is not None:
        prev.add_(noise, alpha=std)
    return prev


def q_sample_scalar(
    x0: torch.Tensor, sqrt_alpha_prod: float, sqrt_one_minus: float, noise: torch.Tensor
) -> torch.Tensor:
    """``sqrt(ᾱ) x0 + sqrt(1-ᾱ) noise`` with the coefficients given (TorchScript-compatible)."""
    return sqrt_alpha_prod * x0 + sqrt_one_minus * noise
