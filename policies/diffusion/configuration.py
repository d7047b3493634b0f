"""Configuration of the diffusion policies: the network, the noise schedule and training.

One dataclass serves both policy kinds:

- ``"diffusion"`` — Diffusion Policy over action sequences (what DiSCo samples from): O = 6
  observations, inference delay D = 4 frames, horizon P = 16 = 2O + D (paper, Methods);
- ``"state-based"`` — the State-Based Copilot's single-step model p(a_t | o_t) (Yoneda et al.
  2023): O = 1, P = 1. It is the same conditional U-Net with one level and kernel size 1, i.e. a
  residual FiLM-conditioned MLP over the action vector (see :meth:`DiffusionConfig.state_based`).

Network widths are right-sized for 2-core CPUs (a DiSCo plan must fit a 100 ms frame budget
with room to spare); the benchmark in :mod:`policies.bench` measures the choice. This module
imports no torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

PREDICTION_TYPES: tuple[str, ...] = ("epsilon", "sample", "v_prediction", "hybrid")
"""What the network predicts (diffusers' names for the first three): the noise ε (DDPM, the
paper), the clean sample x0, the velocity v = sqrt(ᾱ) ε - sqrt(1-ᾱ) x0 (Salimans & Ho 2022),
or ``hybrid``: x0 at the levels ``k >= hybrid_level`` and ε below them, so a plan from pure
noise decides its mode on x0 estimates while a DiSCo plan from a user's seed (``k_sw <=
hybrid_level``) runs on ε alone. Defined here, not beside the schedule that uses it, so that the
configuration imports no torch (the web server checks a training form with it)."""

PolicyKind = Literal["diffusion", "state-based"]
POLICY_KINDS: tuple[str, ...] = ("diffusion", "state-based")
LOSS_WEIGHTINGS: tuple[str, ...] = ("uniform", "min-snr")


class ConfigError(ValueError):
    """A configuration value that is out of range or inconsistent with the others."""


@dataclass(frozen=True)
class DiffusionConfig:
    """Everything needed to build, train and sample one diffusion policy.

    EMA: the power-law warm-up of Diffusion Policy, ``decay = 1 - (1 + step / inv_gamma)^-power``
    clipped to ``[ema_min_decay, ema_max_decay]``; checkpoints hold the EMA weights.
    Optimizer: AdamW with a linear warm-up then cosine decay to 0 over the run.
    """

    obs_dim: int
    action_dim: int
    kind: PolicyKind = "diffusion"
    # horizons (paper: O = 6, D = 4, P = 16)
    n_obs_steps: int = 6
    inference_delay: int = 4
    horizon: int = 16
    # conditional 1-D U-Net
    down_dims: tuple[int, ...] = (32, 64)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 32
    # Fixed encodings of the plan row, sin/cos(π f r / (P-1)) for f = 1 … n/2, fed to the U-Net
    # as extra input channels beside the sample (0: none, Diffusion Policy's U-Net). FiLM is
    # the same for every row and convolutions shift with the rows, so without them the network
    # learns where a row sits in the plan only from the zero padding at the plan's ends.
    positional_channels: int = 0
    # DDPM (paper: K = 100)
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    # What the network predicts: "epsilon" (the noise; DDPM and the paper), "sample" (the
    # clean window x0), "v_prediction", or "hybrid" (x0 at levels >= hybrid_level, ε below;
    # the default level round(0.3 K) keeps a DiSCo plan at the paper's γ = 0.3 on ε alone).
    # The default is the paper's ε; each checkpoint records its own (scripts/make_checkpoints.sh
    # trains the shipped arm-task networks on x0 and keeps ε ones in checkpoints/epsilon/).
    prediction_type: str = "epsilon"
    hybrid_level: int = 30
    # Per-level weight of the training MSE: "uniform" (DDPM's simple loss) or "min-snr" —
    # min(SNR_k, γ) / SNR_k on the ε-MSE (Hang et al. 2023; the equivalent weight for x0 and v,
    # see DiffusionModel.loss_weights), which stops the nearly noise-free levels from
    # dominating the loss.
    loss_weighting: str = "uniform"
    min_snr_gamma: float = 5.0
    # training (Diffusion Policy's recipe)
    batch_size: int = 256
    # 1e-4 is Diffusion Policy's rate for its 256-1024-wide U-Net; it left this (32, 64) net
    # under-trained on the intersection, where 1e-3 trained it (docs/history.md).
    lr: float = 1e-3
    adam_betas: tuple[float, float] = (0.95, 0.999)
    adam_eps: float = 1e-8
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_min_decay: float = 0.0
    ema_max_decay: float = 0.9999
    pad_after: int | None = None  # window padding after an episode's end; None → O - 1

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "down_dims", tuple(int(d) for d in self.down_dims))
            object.__setattr__(self, "adam_betas", tuple(float(b) for b in self.adam_betas))
        except (TypeError, ValueError):
            raise ConfigError(
                f"down_dims and adam_betas must be sequences of numbers, got "
                f"{self.down_dims!r} and {self.adam_betas!r}"
            ) from None
        self._check_types()
        self.validate()

    def _check_types(self) -> None:
        """Each scalar field has its default's type (a float field also takes an int), so a
        value like ``--set kernel_size=abc`` is a ConfigError, not a TypeError in validate."""
        for f in fields(self):
            if f.name in ("down_dims", "adam_betas"):
                continue
            v = getattr(self, f.name)
            if f.name in ("obs_dim", "action_dim") or f.default is None:
                want: tuple[type, ...] = (int,) if f.default is not None else (int, type(None))
            elif isinstance(f.default, float):
                want = (int, float)
            else:
                want = (type(f.default),)
            if isinstance(v, bool) != (bool in want) or not isinstance(v, want):
                names = " or ".join("None" if t is type(None) else t.__name__ for t in want)
                raise ConfigError(f"{f.name} must be {names}, got {v!r}")

    # ----------------------------------------------------------------- derived horizons
    @property
    def replan_horizon(self) -> int:
        """R: the future actions a plan holds (P - O); the paper's "replan interval"."""
        return self.horizon - self.n_obs_steps

    @property
    def global_cond_dim(self) -> int:
        """Width of the flattened observation condition (O · obs_dim)."""
        return self.n_obs_steps * self.obs_dim

    @property
    def window_pad_after(self) -> int:
        return self.n_obs_steps - 1 if self.pad_after is None else self.pad_after

    # ----------------------------------------------------------------- presets
    @classmethod
    def state_based(cls, obs_dim: int, action_dim: int, **overrides: Any) -> DiffusionConfig:
        """The State-Based Copilot's model: O = 1, P = 1, one U-Net level with kernel size 1."""
        base: dict[str, Any] = dict(
            kind="state-based",
            n_obs_steps=1,
            inference_delay=0,
            horizon=1,
            down_dims=(128,),
            kernel_size=1,
            diffusion_step_embed_dim=32,
        )
        base.update(overrides)
        return cls(obs_dim=obs_dim, action_dim=action_dim, **base)

    @classmethod
    def for_kind(
        cls, kind: str, obs_dim: int, action_dim: int, **overrides: Any
    ) -> DiffusionConfig:
        """The default config of policy ``kind`` for these dimensions."""
        if kind == "state-based":
            return cls.state_based(obs_dim, action_dim, **overrides)
        if kind == "diffusion":
            return cls(obs_dim=obs_dim, action_dim=action_dim, **overrides)
        raise ConfigError(f"unknown policy kind {kind!r}; expected one of {list(POLICY_KINDS)}")

    def with_overrides(self, **overrides: Any) -> DiffusionConfig:
        """A copy with some fields changed (unknown names raise :class:`ConfigError`)."""
        names = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ConfigError(f"unknown config fields {unknown}; known: {sorted(names)}")
        return replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DiffusionConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown config fields {unknown}")
        return cls(**data)

    # ----------------------------------------------------------------- validation
    def validate(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ConfigError(msg)

        need(
            self.kind in POLICY_KINDS,
            f"kind must be one of {list(POLICY_KINDS)}, got {self.kind!r}",
        )
        need(self.obs_dim >= 1, f"obs_dim must be >= 1, got {self.obs_dim}")
        need(self.action_dim >= 1, f"action_dim must be >= 1, got {self.action_dim}")
        need(self.n_obs_steps >= 1, f"n_obs_steps (O) must be >= 1, got {self.n_obs_steps}")
        need(
            self.inference_delay >= 0,
            f"inference_delay (D) must be >= 0, got {self.inference_delay}",
        )
        need(self.horizon >= self.n_obs_steps, "horizon (P) must be >= n_obs_steps (O)")
        if self.kind == "diffusion":
            need(
                self.replan_horizon >= self.n_obs_steps + self.inference_delay,
                f"R = P - O = {self.replan_horizon} must be >= O + D = "
                f"{self.n_obs_steps + self.inference_delay} (no stutter; paper: P = 2O + D)",
            )
        else:
            need(
                self.n_obs_steps == 1 and self.horizon == 1,
                f"a state-based model has O = 1 and P = 1, got O = {self.n_obs_steps}, "
                f"P = {self.horizon}",
            )
        need(len(self.down_dims) >= 1, "down_dims must hold at least one width")
        need(all(d >= 1 for d in self.down_dims), f"down_dims must be positive: {self.down_dims}")
        need(
            all(d % self.n_groups == 0 for d in self.down_dims),
            f"every down_dims width must be divisible by n_groups = {self.n_groups}: "
            f"{self.down_dims}",
        )
        factor = 2 ** (len(self.down_dims) - 1)
        need(
            self.horizon % factor == 0,
            f"horizon P = {self.horizon} must be divisible by 2^(levels-1) = {factor} for "
            f"{len(self.down_dims)} U-Net levels",
        )
        need(
            self.positional_channels >= 0 and self.positional_channels % 2 == 0,
            f"positional_channels must be even and >= 0, got {self.positional_channels}",
        )
        need(self.kernel_size >= 1 and self.kernel_size % 2 == 1, "kernel_size must be odd")
        need(
            self.diffusion_step_embed_dim >= 4 and self.diffusion_step_embed_dim % 2 == 0,
            "diffusion_step_embed_dim must be even and >= 4",
        )
        need(self.num_train_timesteps >= 1, "num_train_timesteps (K) must be >= 1")
        need(
            self.beta_schedule == "squaredcos_cap_v2",
            f"beta_schedule must be 'squaredcos_cap_v2', got {self.beta_schedule!r}",
        )
        need(
            self.prediction_type in PREDICTION_TYPES,
            f"prediction_type must be one of {list(PREDICTION_TYPES)}, got "
            f"{self.prediction_type!r}",
        )
        need(
            0 <= self.hybrid_level <= self.num_train_timesteps,
            f"hybrid_level must be in 0 … num_train_timesteps ({self.num_train_timesteps}), "
            f"got {self.hybrid_level}",
        )
        need(self.clip_sample_range > 0, "clip_sample_range must be > 0")
        need(
            self.loss_weighting in LOSS_WEIGHTINGS,
            f"loss_weighting must be one of {list(LOSS_WEIGHTINGS)}, got {self.loss_weighting!r}",
        )
        need(self.min_snr_gamma > 0, "min_snr_gamma must be > 0")
        need(self.batch_size >= 1, "batch_size must be >= 1")
        need(self.lr > 0, "lr must be > 0")
        need(self.weight_decay >= 0, "weight_decay must be >= 0")
        need(self.warmup_steps >= 0, "warmup_steps must be >= 0")
        need(0 <= self.ema_min_decay <= self.ema_max_decay < 1, "need 0 <= ema_min <= ema_max < 1")
        need(self.ema_power > 0 and self.ema_inv_gamma > 0, "ema_power, ema_inv_gamma must be > 0")
        need(self.window_pad_after >= 0, "pad_after must be >= 0")
