"""Diffusion Policy: the conditional 1-D U-Net, the DDPM model around it, and the policy noun.

Ownership follows LeRobot's ``policies/diffusion``: :class:`DiffusionPolicy` (what callers use:
``predict_action_chunk``, ``select_action``) owns a :class:`DiffusionModel` (network + noise
schedule + loss), which owns the :class:`ConditionalUnet1D` and its blocks. Normalization lives
in :mod:`policies.normalize` and is applied by the policy, never inside the network.

The U-Net is Chi et al.'s CNN: residual blocks of (Conv1d → GroupNorm → Mish) × 2 with FiLM
(per-channel scale and bias) between the two convolutions, a 1x1 residual convolution when the
width changes, stride-2 down/up-sampling between levels and skip connections. The FiLM input
("condition") is the sinusoidal diffusion-level embedding (through a small MLP) concatenated
with the flattened last O normalized observations. Optional fixed row encodings
(``positional_channels``) enter beside the sample: FiLM is the same for every row of a plan
and the convolutions shift with the rows, so without them the only cue to a row's place in
the plan is the zero padding at its ends.
Training minimizes the MSE to ε (the paper), x0 or v (``prediction_type``), uniform over
levels or min-SNR weighted (``loss_weighting``).

Because the condition depends only on the level and the observations — never on the noisy
sample — the network is split into :meth:`ConditionalUnet1D.film` (condition → every block's
scale and bias, one matrix product) and its ``body`` (sample + FiLM → ε).
``forward`` is exactly ``body(x, film(condition(k, obs)))``; the sampler computes the
FiLM parameters of all levels of a plan in one batched call before its loop.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policies.diffusion.configuration import DiffusionConfig
from policies.normalize import Normalizer
from policies.schedule import NoiseSchedule


class ShapeError(ValueError):
    """An input array whose shape does not match the policy's dimensions."""


# --------------------------------------------------------------------------------------- blocks
class SinusoidalPosEmb(nn.Module):
    """Transformer-style sinusoidal embedding of the (integer) diffusion level."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000) / (half - 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        arg = k.to(torch.float32)[:, None] * self.freqs[None, :]
        return torch.cat((arg.sin(), arg.cos()), dim=-1)


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish, ``x · tanh(softplus(x))``; without autograd, in place, for large tensors in one
    exponential.

    ``tanh(log(1 + eˣ)) = n / (n + 2)`` with ``n = eˣ (eˣ + 2)``, so inference needs one
    ``exp`` and three vectorised arithmetic passes instead of ATen's scalar-loop Mish kernel
    (measured faster on a batched evaluation's tensors, one thread, where Mish had been a large
    share of the denoiser's time). It agrees with ``F.mish`` to 1e-6 (tested); ``x`` is
    clamped at 20 inside the exponential (``n / (n + 2)`` is 1 in float32 there) so nothing
    overflows. Below 4,096 elements (a live plan, batch 1) ATen's in-place kernel is faster and
    is used (measured: there five small ops cost more than one; docs/history.md, "Inference
    speed"). TorchScript compiles this function, so the threshold is a literal.
    """
    if torch.is_grad_enabled():
        return F.mish(x)
    if x.numel() < 4096:
        return F.mish(x, inplace=True)
    e = torch.clamp(x, max=20.0).exp_()
    n = e.add(2.0).mul_(e)
    return x.mul_(n.div_(n + 2.0))


class Conv1dBlock(nn.Module):
    """Conv1d → GroupNorm → Mish, length-preserving."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv = nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(n_groups, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # torch.group_norm directly: F.group_norm's batch-size check costs ~10 TorchScript ops;
        # Mish in place when no gradient is needed (one allocation fewer per block).
        n = self.norm
        h = torch.group_norm(self.conv(x), n.num_groups, n.weight, n.bias, n.eps)
        return mish(h)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM between them, plus a residual path.

    ``film`` maps Mish(condition) to ``2 · out_channels`` values: the scale then the bias.
    ``offset`` is where this block's pair sits in the U-Net's concatenated FiLM vector.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        cond_dim: int,
        kernel_size: int,
        n_groups: int,
    ) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.film = nn.Linear(cond_dim, 2 * out_channels)
        self.residual = (
            nn.Conv1d(in_channels, out_channels, 1)
            if in_channels != out_channels
            else nn.Identity()
        )
        self.out_channels = out_channels
        self.set_offset(0)

    def set_offset(self, offset: int) -> None:
        """Place this block's (scale, bias) pair at ``offset`` in the concatenated FiLM vector."""
        c = self.out_channels
        self.offset = offset
        self.scale_end = offset + c
        self.bias_end = offset + 2 * c

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """``x``: (B, C_in, L); ``film``: (B, F, 1) — the U-Net's concatenated FiLM vector."""
        h = self.block1(x)
        scale = film[:, self.offset : self.scale_end]
        bias = film[:, self.scale_end : self.bias_end]
        h = torch.addcmul(bias, h, scale)
        h = self.block2(h)
        return h + self.residual(x)


class UnetBody(nn.Module):
    """The per-step part of the U-Net: sample + precomputed FiLM → ε (scriptable)."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...],
        kernel_size: int,
        n_groups: int,
        horizon: int = 16,
        positional_channels: int = 0,
    ) -> None:
        super().__init__()
        self.positional_channels = positional_channels
        rows = torch.arange(horizon, dtype=torch.float32) / max(1, horizon - 1)
        freqs = torch.arange(1, positional_channels // 2 + 1, dtype=torch.float32)
        ang = math.pi * freqs[:, None] * rows[None, :]
        pos = torch.cat((torch.sin(ang), torch.cos(ang)))[:positional_channels]
        self.register_buffer("positions", pos, persistent=False)
        dims = [action_dim + positional_channels, *down_dims]
        in_out = list(zip(dims[:-1], dims[1:], strict=True))

        def res(cin: int, cout: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(cin, cout, cond_dim, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(in_out):
            last = i == len(in_out) - 1
            sample = nn.Identity() if last else nn.Conv1d(cout, cout, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([res(cin, cout), res(cout, cout), sample]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([res(mid, mid), res(mid, mid)])
        self.up = nn.ModuleList()
        for cin, cout in reversed(in_out[1:]):
            up = nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([res(2 * cout, cin), res(cin, cin), up]))
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """The output (ε, x0 or v) for samples ``x`` (B, P, A) given FiLM ``film`` (B, F, 1)."""
        h = x.transpose(1, 2)
        if self.positional_channels > 0:
            h = torch.cat((h, self.positions.expand(h.shape[0], -1, -1)), dim=1)
        skips: list[torch.Tensor] = []
        for level in self.down:
            h = level[0](h, film)
            h = level[1](h, film)
            skips.append(h)
            h = level[2](h)
        for block in self.mid:
            h = block(h, film)
        for level in self.up:
            h = torch.cat((h, skips.pop()), dim=1)
            h = level[0](h, film)
            h = level[1](h, film)
            h = level[2](h)
        return self.final(h).transpose(1, 2)


class ConditionalUnet1D(nn.Module):
    """ε-network over action sequences ``(B, P, action_dim)`` conditioned by FiLM."""

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: tuple[int, ...] = (32, 64),
        kernel_size: int = 5,
        n_groups: int = 8,
        diffusion_step_embed_dim: int = 32,
        horizon: int = 16,
        positional_channels: int = 0,
    ) -> None:
        super().__init__()
        d = diffusion_step_embed_dim
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d)
        )
        self.cond_dim = d + global_cond_dim
        self.body = UnetBody(
            action_dim,
            self.cond_dim,
            down_dims,
            kernel_size,
            n_groups,
            horizon,
            positional_channels,
        )
        offset = 0
        for block in self.res_blocks():
            block.set_offset(offset)
            offset += 2 * block.out_channels
        self.film_dim = offset

    def res_blocks(self) -> list[ConditionalResidualBlock1D]:
        """The residual blocks in the order their FiLM pairs are laid out."""
        return [m for m in self.body.modules() if isinstance(m, ConditionalResidualBlock1D)]

    def condition(self, k: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """FiLM input for levels ``k`` (B,) and observations ``global_cond`` (B, G): (B, cond)."""
        return torch.cat((self.step_encoder(k), global_cond), dim=-1)

    def film(self, cond: torch.Tensor) -> torch.Tensor:
        """Every block's FiLM scale/bias from conditions ``(..., cond_dim)``: ``(..., F, 1)``.

        All blocks' FiLM layers run as one matrix product on the shared Mish(condition).
        """
        blocks = self.res_blocks()
        weight = torch.cat([b.film.weight for b in blocks], dim=0)
        bias = torch.cat([b.film.bias for b in blocks], dim=0)
        return F.linear(F.mish(cond), weight, bias).unsqueeze(-1)

    def forward(self, x: torch.Tensor, k: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """ε for ``x`` (B, P, A) at levels ``k`` (B,) given observations ``global_cond`` (B, G)."""
        return self.body(x, self.film(self.condition(k, global_cond)))


# ---------------------------------------------------------------------------------------- model
class DiffusionModel(nn.Module):
    """The U-Net together with the one noise schedule, and the training loss."""

    def __init__(self, config: DiffusionConfig) -> None:
        super().__init__()
        self.config = config
        self.unet = ConditionalUnet1D(
            action_dim=config.action_dim,
            global_cond_dim=config.global_cond_dim,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim,
            horizon=config.horizon,
            positional_channels=config.positional_channels,
        )
        self.schedule = NoiseSchedule(
            config.num_train_timesteps,
            config.beta_schedule,
            config.clip_sample,
            config.clip_sample_range,
            config.prediction_type,
            config.hybrid_level,
        )

    def global_condition(self, obs: torch.Tensor) -> torch.Tensor:
        """Flatten normalized observation histories (B, O, obs_dim) → (B, O · obs_dim)."""
        c = self.config
        if obs.dim() != 3 or obs.shape[1:] != (c.n_obs_steps, c.obs_dim):
            raise ShapeError(
                f"observation history must be (B, {c.n_obs_steps}, {c.obs_dim}), got "
                f"{tuple(obs.shape)}"
            )
        return obs.reshape(obs.shape[0], -1)

    def predict_noise(
        self, x: torch.Tensor, k: torch.Tensor | int, global_cond: torch.Tensor
    ) -> torch.Tensor:
        """Eager network output — ε, x0 or v by ``prediction_type`` (the reference path; the
        sampler's fast path must equal it)."""
        if isinstance(k, int):
            k = torch.full((x.shape[0],), k, dtype=torch.long)
        return self.unet(x, k, global_cond)

    def compute_loss(
        self, obs: torch.Tensor, actions: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """DDPM MSE on normalized windows: obs (B, O, obs_dim), actions (B, P, A).

        The target is the noise, the clean window or the velocity, by ``prediction_type``
        (:meth:`NoiseSchedule.target`); the draws of levels and noise are the same for all.
        """
        b = actions.shape[0]
        k = torch.randint(0, self.schedule.num_train_timesteps, (b,), generator=generator)
        noise = torch.randn(actions.shape, generator=generator)
        noisy = self.schedule.q_sample(actions, k, noise)
        out = self.unet(noisy, k, self.global_condition(obs))
        target = self.schedule.target(actions, noise, k)
        if self.config.loss_weighting == "uniform":
            return F.mse_loss(out, target)
        per_sample = (out - target).square().mean(dim=(1, 2))
        return (self.loss_weights(k) * per_sample).mean()

    def loss_weights(self, k: torch.Tensor) -> torch.Tensor:
        """Weight of each level's MSE under ``config.loss_weighting`` (``k``: (B,) levels).

        min-SNR-γ (Hang et al. 2023) for ε-prediction is min(SNR, γ) / SNR; the x0-MSE is the
        ε-MSE over SNR and the v-MSE the ε-MSE times (SNR + 1) / SNR, so the same weighting is
        min(SNR, γ) on the x0-MSE and min(SNR, γ) / (SNR + 1) on the v-MSE (``hybrid``: each
        level by what it predicts).
        """
        if self.config.loss_weighting == "uniform":
            return torch.ones(k.shape, dtype=torch.float32)
        ab = self.schedule.alphas_cumprod[k]
        snr = ab / (1 - ab)
        clamped = snr.clamp(max=self.config.min_snr_gamma)
        code = torch.tensor(self.schedule.predictions)[k]  # 0 ε, 1 x0, 2 v per row
        return torch.where(code == 1, clamped, clamped / torch.where(code == 2, snr + 1, snr))


# --------------------------------------------------------------------------------------- policy
def _as_tensor(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).float()


class DiffusionPolicy:
    """A trained diffusion policy in raw (task) units: normalizer + model + fast sampler.

    ``predict_action_chunk`` samples a whole plan (optionally SDEdit-seeded and inpainted, as
    DiSCo does); ``select_action`` runs the policy autonomously, keeping its own observation
    history and executing the O actions from row O-1 of each plan, as Diffusion Policy does.
    """

    def __init__(
        self,
        config: DiffusionConfig,
        normalizer: Normalizer,
        model: DiffusionModel | None = None,
        *,
        fast: bool = True,
        threads: int | None = None,
    ) -> None:
        from policies.sampler import Sampler

        if normalizer.obs.dim != config.obs_dim or normalizer.action.dim != config.action_dim:
            raise ShapeError(
                f"normalizer dims ({normalizer.obs.dim}, {normalizer.action.dim}) do not match "
                f"config ({config.obs_dim}, {config.action_dim})"
            )
        self.config = config
        self.normalizer = normalizer
        self.model = (model or DiffusionModel(config)).eval()
        self.sampler = Sampler(self.model, fast=fast, threads=threads)
        self._obs: list[torch.Tensor] = []
        self._queue: list[torch.Tensor] = []

    def reset(self) -> None:
        """Forget the observation history and the queued actions (new episode)."""
        self._obs = []
        self._queue = []

    def normalized_obs_history(self, obs_history: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Raw (B, O, obs_dim) → the normalized, flattened condition (B, O · obs_dim)."""
        o = _as_tensor(obs_history)
        return self.model.global_condition(self.normalizer.obs.normalize(o))

    def predict_action_chunk(
        self,
        obs_history: np.ndarray | torch.Tensor,
        *,
        seed_actions: np.ndarray | torch.Tensor | None = None,
        k_sw: int | None = None,
        k_ip: int = 0,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """A plan (B, P, A) in raw units for observation histories (B, O, obs_dim).

        Without ``seed_actions`` this is Diffusion Policy's sampler (pure noise, all K levels).
        With them (raw, (B, P, A)), the seed is noised to level ``k_sw - 1`` and denoised
        ``k_sw`` steps, inpainting the first O rows during the first ``k_ip`` steps (DiSCo).
        """
        cond = self.normalized_obs_history(obs_history)
        seed = None
        if seed_actions is not None:
            seed = self.normalizer.action.normalize(_as_tensor(seed_actions))
        k = self.config.num_train_timesteps if k_sw is None else k_sw
        plan = self.sampler.plan(
            cond, seed, k_sw=k, k_ip=k_ip, n_known=self.config.n_obs_steps, generator=generator
        )
        return self.normalizer.action.unnormalize(plan)

    def select_action(
        self, obs: np.ndarray | torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Autonomous control: the action (B, A) for the current observations (B, obs_dim)."""
        o = _as_tensor(obs)
        if o.dim() != 2 or o.shape[1] != self.config.obs_dim:
            raise ShapeError(f"obs must be (B, {self.config.obs_dim}), got {tuple(o.shape)}")
        if not self._obs:
            self._obs = [o] * self.config.n_obs_steps  # pad by repeating the first observation
        else:
            self._obs = [*self._obs[1:], o]
        if not self._queue:
            plan = self.predict_action_chunk(torch.stack(self._obs, dim=1), generator=generator)
            first = self.config.n_obs_steps - 1
            n_exec = max(1, self.config.n_obs_steps)
            self._queue = [plan[:, first + j] for j in range(n_exec)]
        return self._queue.pop(0)
