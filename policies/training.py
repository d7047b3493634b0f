"""Training a diffusion policy on demo windows, and the entry point the CLI calls.

Windows (Diffusion Policy's sequence sampler): for every frame ``t`` of an episode that can be
the "current" frame, the sample is the P actions ``a_{t-O+1} … a_{t+R}`` conditioned on the O
observations ``o_{t-O+1} … o_t`` (the last observation sits at row O-1 of the action window).
Indices before the episode start or after its end repeat the edge frame. Current frames run from
the episode's first frame (O-1 padded frames before) to the one whose window ends
``pad_after`` frames past the episode's last frame (default O - 1, Diffusion Policy's
``n_action_steps - 1`` with O actions executed per plan).

Optimisation: AdamW, linear warm-up then cosine decay, power-law EMA of the weights (what the
checkpoint stores). The loss log is the mean ε-MSE over each logging interval.
"""

from __future__ import annotations

import copy
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from core.hashing import dataset_sha256
from policies.checkpoint import Checkpoint, save_checkpoint
from policies.diffusion.configuration import POLICY_KINDS, DiffusionConfig
from policies.diffusion.modeling import DiffusionModel
from policies.normalize import Normalizer
from sim.demos import Demos, load_any
from sim.version import code_version, library_versions


class TrainingError(ValueError):
    """Demos that do not fit the config, or bad training arguments."""


# ------------------------------------------------------------------------------------- windows
def window_indices(
    episode_ends: np.ndarray, n_obs_steps: int, horizon: int, pad_after: int
) -> tuple[np.ndarray, np.ndarray]:
    """Row indices into the concatenated arrays: obs ``(W, O)`` and actions ``(W, P)``."""
    obs_rows: list[np.ndarray] = []
    act_rows: list[np.ndarray] = []
    start = 0
    for end in np.asarray(episode_ends, dtype=np.int64):
        length = int(end) - start
        first = -(n_obs_steps - 1)  # window start of current frame 0
        last = max(first, length - horizon + pad_after)
        starts = np.arange(first, last + 1)
        act = np.clip(starts[:, None] + np.arange(horizon)[None, :], 0, length - 1)
        obs = np.clip(starts[:, None] + np.arange(n_obs_steps)[None, :], 0, length - 1)
        obs_rows.append(obs + start)
        act_rows.append(act + start)
        start = int(end)
    return np.concatenate(obs_rows), np.concatenate(act_rows)


@dataclass
class WindowDataset:
    """All training windows, normalized, in memory (demo sets here are small)."""

    obs: torch.Tensor  # (T, obs_dim) normalized
    actions: torch.Tensor  # (T, A) normalized
    obs_index: torch.Tensor  # (W, O)
    act_index: torch.Tensor  # (W, P)

    @classmethod
    def from_demos(
        cls, demos: Demos, config: DiffusionConfig, normalizer: Normalizer
    ) -> WindowDataset:
        oi, ai = window_indices(
            demos.episode_ends, config.n_obs_steps, config.horizon, config.window_pad_after
        )
        obs = normalizer.obs.normalize(torch.as_tensor(demos.obs, dtype=torch.float32))
        act = normalizer.action.normalize(torch.as_tensor(demos.actions, dtype=torch.float32))
        return cls(obs, act, torch.as_tensor(oi), torch.as_tensor(ai))

    def __len__(self) -> int:
        return int(self.obs_index.shape[0])

    def sample(
        self, batch_size: int, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A random batch of windows: obs (B, O, obs_dim), actions (B, P, A)."""
        idx = torch.randint(0, len(self), (batch_size,), generator=generator)
        return self.obs[self.obs_index[idx]], self.actions[self.act_index[idx]]


# ------------------------------------------------------------------------------------ schedules
def lr_lambda(step: int, warmup_steps: int, total_steps: int) -> float:
    """Linear warm-up to 1 over ``warmup_steps``, then cosine decay to 0 at ``total_steps``."""
    if step < warmup_steps:
        return (step + 1) / max(1, warmup_steps)
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))


def ema_decay(step: int, config: DiffusionConfig) -> float:
    """Power-law EMA decay after ``step`` optimizer steps (Diffusion Policy's EMAModel)."""
    s = step - 1
    if s <= 0:
        return 0.0
    value = 1 - (1 + s / config.ema_inv_gamma) ** -config.ema_power
    return max(config.ema_min_decay, min(value, config.ema_max_decay))


def _sha256_arrays(demos: Demos) -> str:
    h = hashlib.sha256()
    for a in (demos.obs, demos.actions, demos.episode_ends):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


# -------------------------------------------------------------------------------------- training
def train(
    demos: Demos,
    config: DiffusionConfig | None = None,
    steps: int = 20_000,
    seed: int = 0,
    *,
    kind: str = "diffusion",
    progress: bool = True,
    log_every: int | None = None,
    threads: int | None = None,
    demo_sha256: str | None = None,
    task: str | None = None,
    demo_path: str | Path | None = None,
) -> Checkpoint:
    """Train a policy on ``demos`` for ``steps`` optimizer steps; returns its checkpoint.

    ``config`` defaults to :meth:`DiffusionConfig.for_kind` with the demos' dimensions.
    Everything random (init, batches, noise levels, noise) follows ``seed``. ``demo_path`` /
    ``demo_sha256``: where the demos came from and their :func:`core.hashing.dataset_sha256`,
    for the provenance.
    """
    if steps < 1:
        raise TrainingError(f"steps must be >= 1, got {steps}")
    if threads is not None and threads < 1:
        raise TrainingError(f"threads must be >= 1, got {threads}")
    obs_dim, action_dim = int(demos.obs.shape[1]), int(demos.actions.shape[1])
    if config is None:
        config = DiffusionConfig.for_kind(kind, obs_dim, action_dim)
    if (config.obs_dim, config.action_dim) != (obs_dim, action_dim):
        raise TrainingError(
            f"config dims (obs {config.obs_dim}, action {config.action_dim}) do not match the "
            f"demos (obs {obs_dim}, action {action_dim})"
        )
    if threads is not None:
        torch.set_num_threads(int(threads))
    log_every = log_every or max(1, steps // 500)
    normalizer = Normalizer.fit(demos.obs, demos.actions)
    data = WindowDataset.from_demos(demos, config, normalizer)
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = DiffusionModel(config)
    ema = copy.deepcopy(model).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(
        model.parameters(),
        lr=config.lr,
        betas=config.adam_betas,
        eps=config.adam_eps,
        weight_decay=config.weight_decay,
    )
    warmup = min(config.warmup_steps, steps // 10)  # short runs: warm up for 10 % of them
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_lambda(s, warmup, steps))
    params = list(model.parameters())
    ema_params = list(ema.parameters())
    loss_log: list[tuple[int, float]] = []
    acc, n_acc = 0.0, 0
    model.train()
    bar = tqdm(range(1, steps + 1), desc=f"train {config.kind}", disable=not progress)
    for step in bar:
        obs, act = data.sample(config.batch_size, gen)
        loss = model.compute_loss(obs, act, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        decay = ema_decay(step, config)
        with torch.no_grad():
            for pe, p in zip(ema_params, params, strict=True):
                pe.lerp_(p, 1.0 - decay)
        acc += float(loss.detach())
        n_acc += 1
        if step % log_every == 0 or step == steps:
            loss_log.append((step, acc / n_acc))
            bar.set_postfix(loss=f"{acc / n_acc:.4f}")
            acc, n_acc = 0.0, 0
    bar.close()
    provenance: dict[str, Any] = {
        "task": task if task is not None else demos.meta.get("task"),
        "demo_path": None if demo_path is None else str(Path(demo_path).resolve()),
        "demo_sha256": demo_sha256,
        "demo_arrays_sha256": _sha256_arrays(demos),
        "demo_episodes": demos.n_episodes,
        "windows": len(data),
        "seed": int(seed),
        "steps": int(steps),
        "final_loss": loss_log[-1][1],
        "loss_log": loss_log,
        "code_version": code_version(),
        "libraries": library_versions(),
    }
    return Checkpoint(config, normalizer, ema.state_dict(), provenance)


def train_task(
    task: str,
    policy: str,
    demos_path: str | Path,
    steps: int,
    seed: int,
    out: str | Path,
    overrides: dict[str, Any] | None = None,
    *,
    progress: bool = True,
    threads: int | None = None,
) -> Path:
    """Train ``policy`` ("diffusion" or "state-based") for ``task`` from a demo set.

    ``demos_path``: a ``.npz`` demo file or a LeRobot dataset directory
    (:func:`sim.demos.load_any`); a set of another task raises :class:`sim.demos.DemoFileError`.
    Dimensions come from the demos; ``overrides`` change config fields (e.g.
    ``{"down_dims": (32, 64)}``). ``out`` is a file, or a directory that gets
    ``<task>-<policy>.pt``. Returns the path written.
    """
    if policy not in POLICY_KINDS:
        raise TrainingError(f"unknown policy {policy!r}; expected one of {list(POLICY_KINDS)}")
    demos = load_any(demos_path, task)
    config = DiffusionConfig.for_kind(
        policy, int(demos.obs.shape[1]), int(demos.actions.shape[1]), **(overrides or {})
    )
    ckpt = train(
        demos,
        config,
        steps,
        seed,
        progress=progress,
        threads=threads,
        demo_sha256=dataset_sha256(demos_path),
        task=task,
        demo_path=demos_path,
    )
    out = Path(out)
    if out.is_dir() or out.suffix == "":
        out = out / f"{task}-{policy}.pt"
    return save_checkpoint(out, ckpt)
