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

A run is a :class:`Trainer`: stepped one optimizer step at a time, with a hook after each step
that may pause or stop it, its full state saved to a file every few steps and resumed from it
bit for bit (what a background training job needs: :mod:`study.job_process`); :func:`train` is
one uninterrupted run of it.
"""

from __future__ import annotations

import copy
import hashlib
import io
import math
import time
from collections.abc import Callable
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
from policies.files import StateFileError, read_state_payload, torch_bytes, write_state_file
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
STATE_FORMAT = "disco-train-state/1"
PAUSE_POLL_S = 0.1  # while paused, how often the hook is asked again

StepHook = Callable[[int, float], str | None]
"""Called after each optimizer step with (step, its loss); returns None to go on, ``"pause"``
(the trainer sleeps :data:`PAUSE_POLL_S` and asks again, as long as it says so) or ``"stop"``
(the run returns at once, with the state of that step)."""


class Trainer:
    """One training run of a policy on ``demos``, step by step, that can be saved and resumed.

    Everything random (init, batches, noise levels, noise) follows ``seed``; the full state —
    weights, EMA weights, optimizer, learning-rate schedule, the batch generator's state, the
    step, the loss log and the loss accumulated since the last log entry — goes into a state
    file (:meth:`save_state`), and a run resumed from it (:meth:`resume`) continues bit for bit
    as the uninterrupted run would have (same library versions and torch thread count).
    :func:`train` is one uninterrupted run.
    """

    def __init__(
        self,
        demos: Demos,
        config: DiffusionConfig | None = None,
        steps: int = 20_000,
        seed: int = 0,
        *,
        kind: str = "diffusion",
        log_every: int | None = None,
        threads: int | None = None,
        demo_sha256: str | None = None,
        task: str | None = None,
        demo_path: str | Path | None = None,
    ) -> None:
        if steps < 1:
            raise TrainingError(f"steps must be >= 1, got {steps}")
        if threads is not None and threads < 1:
            raise TrainingError(f"threads must be >= 1, got {threads}")
        obs_dim, action_dim = int(demos.obs.shape[1]), int(demos.actions.shape[1])
        if config is None:
            config = DiffusionConfig.for_kind(kind, obs_dim, action_dim)
        if (config.obs_dim, config.action_dim) != (obs_dim, action_dim):
            raise TrainingError(
                f"config dims (obs {config.obs_dim}, action {config.action_dim}) do not match "
                f"the demos (obs {obs_dim}, action {action_dim})"
            )
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.demos, self.config = demos, config
        self.steps, self.seed = int(steps), int(seed)
        self.log_every = int(log_every or max(1, steps // 500))
        self.demo_sha256 = demo_sha256
        self.demo_path = None if demo_path is None else str(Path(demo_path).resolve())
        self.task = task if task is not None else demos.meta.get("task")
        self.demo_arrays_sha256 = _sha256_arrays(demos)
        self.normalizer = Normalizer.fit(demos.obs, demos.actions)
        self.data = WindowDataset.from_demos(demos, config, normalizer=self.normalizer)
        self.generator = torch.Generator().manual_seed(self.seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.model = DiffusionModel(config)
        self.ema = copy.deepcopy(self.model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(),
            lr=config.lr,
            betas=config.adam_betas,
            eps=config.adam_eps,
            weight_decay=config.weight_decay,
        )
        warmup = min(config.warmup_steps, self.steps // 10)  # short runs: warm up for 10 %
        total = self.steps
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_lambda(s, warmup, total)
        )
        self._params = list(self.model.parameters())
        self._ema_params = list(self.ema.parameters())
        self.step = 0
        self.loss_log: list[tuple[int, float]] = []
        self._acc, self._n_acc = 0.0, 0
        self.paused_s = 0.0  # time spent paused by the hook (this object's runs only)
        self.model.train()

    @property
    def done(self) -> bool:
        """Whether all steps are done."""
        return self.step >= self.steps

    def train_step(self) -> float:
        """One optimizer step (and the EMA update after it); returns its loss."""
        if self.done:
            raise TrainingError(f"the run is done ({self.steps} steps)")
        obs, act = self.data.sample(self.config.batch_size, self.generator)
        loss = self.model.compute_loss(obs, act, generator=self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        decay = ema_decay(self.step, self.config)
        with torch.no_grad():
            for pe, p in zip(self._ema_params, self._params, strict=True):
                pe.lerp_(p, 1.0 - decay)
        value = float(loss.detach())
        self._acc += value
        self._n_acc += 1
        if self.step % self.log_every == 0 or self.step == self.steps:
            self.loss_log.append((self.step, self._acc / self._n_acc))
            self._acc, self._n_acc = 0.0, 0
        return value

    def run(
        self,
        hook: StepHook | None = None,
        *,
        state_path: str | Path | None = None,
        save_every: int | None = None,
        progress: bool = False,
    ) -> Checkpoint | None:
        """Train to the last step; returns the checkpoint, or None when ``hook`` said stop.

        With ``state_path`` and ``save_every`` the state is saved there after every
        ``save_every``-th step (not after the last one: the checkpoint is the result), before
        ``hook`` is called for that step."""
        if save_every is not None and save_every < 1:
            raise TrainingError(f"save_every must be >= 1, got {save_every}")
        # no bar object at all without progress: tqdm makes a multiprocessing lock even when
        # disabled, which a job process would leave behind
        bar = (
            tqdm(total=self.steps, initial=self.step, desc=f"train {self.config.kind}")
            if progress
            else None
        )
        try:
            while not self.done:
                loss = self.train_step()
                if bar is not None:
                    bar.update(1)
                    if self.loss_log and self.loss_log[-1][0] == self.step:
                        bar.set_postfix(loss=f"{self.loss_log[-1][1]:.4f}")
                if state_path is not None and save_every and self.step % save_every == 0:
                    if not self.done:
                        self.save_state(state_path)
                if hook is not None and self._ask(hook, loss) == "stop":
                    return None
        finally:
            if bar is not None:
                bar.close()
        return self.checkpoint()

    def _ask(self, hook: StepHook, loss: float) -> str | None:
        answer = hook(self.step, loss)
        while answer == "pause":
            t0 = time.monotonic()
            time.sleep(PAUSE_POLL_S)
            self.paused_s += time.monotonic() - t0
            answer = hook(self.step, loss)
        if answer not in (None, "stop"):
            raise TrainingError(f"a step hook returns None, 'pause' or 'stop', not {answer!r}")
        return answer

    def checkpoint(self) -> Checkpoint:
        """The EMA weights now, with their provenance (the result, once :attr:`done`)."""
        provenance: dict[str, Any] = {
            "task": self.task,
            "demo_path": self.demo_path,
            "demo_sha256": self.demo_sha256,
            "demo_arrays_sha256": self.demo_arrays_sha256,
            "demo_episodes": self.demos.n_episodes,
            "windows": len(self.data),
            "seed": self.seed,
            "steps": self.steps,
            "final_loss": self.loss_log[-1][1] if self.loss_log else None,
            "loss_log": list(self.loss_log),
            "code_version": code_version(),
            "libraries": library_versions(),
        }
        return Checkpoint(self.config, self.normalizer, self.ema.state_dict(), provenance)

    # ------------------------------------------------------------------- saving and resuming
    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs, as plain tensors and containers."""
        return {
            "format": STATE_FORMAT,
            "config": self.config.to_dict(),
            "steps": self.steps,
            "seed": self.seed,
            "log_every": self.log_every,
            "task": self.task,
            "demo_path": self.demo_path,
            "demo_sha256": self.demo_sha256,
            "demo_arrays_sha256": self.demo_arrays_sha256,
            "step": self.step,
            "loss_log": [list(x) for x in self.loss_log],
            "acc": self._acc,
            "n_acc": self._n_acc,
            "model": self.model.state_dict(),
            "ema": self.ema.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "generator": self.generator.get_state(),
        }

    def save_state(self, path: str | Path) -> Path:
        """Write the full state to ``path`` atomically (:func:`policies.files.write_state_file`;
        a failed write raises :class:`policies.files.WriteError` and leaves no partial file)."""
        meta = {"format": STATE_FORMAT, "step": self.step, "steps": self.steps}
        return write_state_file(path, meta, torch_bytes(self.state_dict()))

    @classmethod
    def resume(cls, path: str | Path, demos: Demos, *, threads: int | None = None) -> Trainer:
        """The run saved at ``path``, on the same ``demos`` (checked: a :class:`TrainingError`
        if they differ from the ones it was trained on)."""
        try:
            raw = torch.load(io.BytesIO(read_state_payload(path)), weights_only=True)
        except StateFileError as exc:
            raise TrainingError(str(exc)) from None
        except Exception as exc:  # torch raises RuntimeError, UnpicklingError, …
            raise TrainingError(f"saved state {path} could not be read: {exc}") from None
        if not isinstance(raw, dict) or raw.get("format") != STATE_FORMAT:
            raise TrainingError(f"{path} is not a {STATE_FORMAT} training state")
        trainer = cls(
            demos,
            DiffusionConfig.from_dict(dict(raw["config"])),
            int(raw["steps"]),
            int(raw["seed"]),
            log_every=int(raw["log_every"]),
            threads=threads,
            demo_sha256=raw["demo_sha256"],
            task=raw["task"],
            demo_path=raw.get("demo_path"),
        )
        if trainer.demo_arrays_sha256 != raw["demo_arrays_sha256"]:
            raise TrainingError(
                f"the demonstrations differ from the ones the run saved at {path} was trained on "
                "(episodes added, discarded or changed since): start a new run"
            )
        trainer.model.load_state_dict(raw["model"])
        trainer.ema.load_state_dict(raw["ema"])
        trainer.optimizer.load_state_dict(raw["optimizer"])
        trainer.scheduler.load_state_dict(raw["scheduler"])
        trainer.generator.set_state(raw["generator"])
        trainer.step = int(raw["step"])
        trainer.loss_log = [(int(s), float(v)) for s, v in raw["loss_log"]]
        trainer._acc, trainer._n_acc = float(raw["acc"]), int(raw["n_acc"])
        return trainer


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
    for the provenance. One uninterrupted :class:`Trainer` run.
    """
    trainer = Trainer(
        demos,
        config,
        steps,
        seed,
        kind=kind,
        log_every=log_every,
        threads=threads,
        demo_sha256=demo_sha256,
        task=task,
        demo_path=demo_path,
    )
    ckpt = trainer.run(progress=progress)
    assert ckpt is not None  # no hook: nothing stops it
    return ckpt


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
