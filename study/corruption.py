"""The one corruption model: what stands between raw input (human or surrogate) and the copilot.

The paper's model, applied each frame in this order:

1. *delay*: with probability ``delay_prob`` the emitted action is the raw action from
   ``delay_frames`` frames earlier (the earliest one available during the first frames);
2. *negation*: then, with probability ``negate_prob``, one element chosen uniformly is negated;
3. *broken pedal*: then, with probability ``pedal_zero_prob``, element ``pedal_index`` (the
   throttle of the intersection task) is set to 0;
4. *noise*: then, with ``noise_std > 0``, Gaussian noise of that std is added and the result
   clipped to [-1, 1]. Studies never set it; a demonstration set does (executed-action noise for
   state diversity, as ``disco demos --noise`` gives the scripted expert), drawn from a stream of
   its own so the steps above are the same with or without it.

Presets: ``paper`` (0.95 / 3 frames, 0.5, no pedal), ``broken-pedal`` (pedal zeroed with
p = 0.85 only) and ``none``. The model is stateful (it keeps the last raw actions) and seeded per
trial. Random numbers are drawn per episode in blocks from the episode's own generator, so a
batch of N episodes corrupts exactly as N single episodes with the same seeds would.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Literal, get_args

import numpy as np

CorruptionKind = Literal["none", "paper", "broken-pedal"]
CORRUPTION_KINDS: tuple[str, ...] = get_args(CorruptionKind)
_BLOCK = 256  # frames of random numbers drawn at a time per episode
NOISE_STREAM = 0xD3  # the noise's generator: SeedSequence([seed, NOISE_STREAM])


class CorruptionConfigError(ValueError):
    """A corruption parameter out of range."""


@dataclass(frozen=True)
class CorruptionConfig:
    """Parameters of the corruption model; defaults are the paper's."""

    kind: CorruptionKind = "paper"
    delay_frames: int = 3
    delay_prob: float = 0.95
    negate_prob: float = 0.5
    pedal_index: int = 1
    pedal_zero_prob: float = 0.0
    noise_std: float = 0.0

    def __post_init__(self) -> None:
        for name in ("delay_prob", "negate_prob", "pedal_zero_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise CorruptionConfigError(f"corruption.{name} must be in [0, 1], got {value}")
        if self.delay_frames < 0:
            raise CorruptionConfigError(
                f"corruption.delay_frames must be >= 0, got {self.delay_frames}"
            )
        if not 0.0 <= self.noise_std <= 1.0:
            raise CorruptionConfigError(
                f"corruption.noise_std must be in [0, 1], got {self.noise_std}"
            )
        if self.pedal_index < 0:
            raise CorruptionConfigError(
                f"corruption.pedal_index must be >= 0, got {self.pedal_index}"
            )

    @classmethod
    def preset(cls, kind: str, **overrides: float | int) -> CorruptionConfig:
        """The named preset (``none``, ``paper``, ``broken-pedal``) with optional overrides."""
        presets = {
            "none": cls(kind="none", delay_prob=0.0, negate_prob=0.0, pedal_zero_prob=0.0),
            "paper": cls(kind="paper"),
            "broken-pedal": cls(
                kind="broken-pedal", delay_prob=0.0, negate_prob=0.0, pedal_zero_prob=0.85
            ),
        }
        if kind not in presets:
            raise CorruptionConfigError(
                f"unknown corruption {kind!r}; expected one of {list(CORRUPTION_KINDS)}"
            )
        return replace(presets[kind], **overrides)

    def as_dict(self) -> dict:
        return asdict(self)


class Corruptor:
    """Corrupts a batch of N action streams of dimension ``dim``, one seed per stream."""

    def __init__(self, config: CorruptionConfig, dim: int, seeds: list[int] | np.ndarray):
        if config.pedal_zero_prob > 0 and config.pedal_index >= dim:
            raise CorruptionConfigError(
                f"corruption.pedal_index {config.pedal_index} is outside a {dim}-D action"
            )
        self.config = config
        self.dim = dim
        self.n = len(seeds)
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]
        self._noise_rngs = (
            [np.random.default_rng(np.random.SeedSequence([int(s), NOISE_STREAM])) for s in seeds]
            if config.noise_std > 0
            else []
        )
        self._history = np.zeros((self.n, config.delay_frames + 1, dim))
        self._frames = 0
        self._draws = np.zeros((self.n, _BLOCK, 4))
        self._cursor = _BLOCK

    def _next_draws(self) -> np.ndarray:
        if self._cursor == _BLOCK:
            self._draws = np.stack([rng.random((_BLOCK, 4)) for rng in self._rngs])
            self._cursor = 0
        out = self._draws[:, self._cursor]
        self._cursor += 1
        return out

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        """Corrupt this frame's raw actions ``(N, dim)``; returns a new array."""
        cfg = self.config
        raw = np.asarray(raw, dtype=np.float64).reshape(self.n, self.dim)
        if self._frames == 0:
            self._history[:] = raw[:, None, :]
        else:
            self._history = np.roll(self._history, 1, axis=1)
            self._history[:, 0] = raw
        self._frames += 1
        u = self._next_draws()  # columns: delay, negate, which element, pedal
        out = raw.copy()
        delayed = u[:, 0] < cfg.delay_prob
        out[delayed] = self._history[delayed, cfg.delay_frames]
        negate = u[:, 1] < cfg.negate_prob
        which = np.minimum((u[:, 2] * self.dim).astype(int), self.dim - 1)
        rows = np.nonzero(negate)[0]
        out[rows, which[rows]] *= -1.0
        if cfg.pedal_zero_prob > 0:
            out[u[:, 3] < cfg.pedal_zero_prob, cfg.pedal_index] = 0.0
        if self._noise_rngs:
            noise = np.stack([rng.normal(0.0, cfg.noise_std, self.dim) for rng in self._noise_rngs])
            out = np.clip(out + noise, -1.0, 1.0)
        return out
