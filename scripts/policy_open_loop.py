"""Open-loop check of a diffusion checkpoint on its own demos (a diagnostic, not a test).

For random training windows it samples a plan from pure noise (γ = 1, as autonomous Diffusion
Policy does) and compares the plan's current-frame action with the expert's label, grouped by
the frame's place in its episode; the expert's label is deterministic given the goal, so the
error is what the network did not learn (or the goal it could not infer from the history).
For Block Choice it also samples many plans from each of the first demos' start observation and
reports how the first action splits between the two blocks, and how far each plan would move
the arm in its first 8 frames (a plan that commits to a block moves ~0.1-0.2 m).

    .venv/bin/python scripts/policy_open_loop.py block-choice [--checkpoint P] [--demos P]
                                                 [--windows 300] [--seed 0]

The demos are not committed: ``scripts/make_checkpoints.sh`` (or the ``disco demos`` line in it)
writes ``demos/TASK.npz``, the file the shipped checkpoints were trained on; a demo file other
than the checkpoint's own (by sha256) is reported before the numbers.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from core.hashing import file_sha256
from policies.checkpoint import default_checkpoint_path, load_checkpoint
from policies.diffusion.modeling import DiffusionPolicy
from policies.training import window_indices
from sim.demos import Demos, load_demos
from sim.panda.base import PandaConfig
from sim.panda.block_choice import BLOCK_CHOICE_OBS_FIELDS
from sim.panda.expert import ExpertGains
from sim.tasks import TASK_NAMES

FRAME_BINS = ((0, 4), (4, 8), (8, 14), (14, 20), (20, 1000))


def open_loop_errors(
    task: str, policy: DiffusionPolicy, demos: Demos, windows: int, seed: int
) -> None:
    """Print the mean absolute action error by frame-in-episode (rows: frame bins)."""
    cfg = policy.config
    obs_rows, act_rows = window_indices(
        demos.episode_ends, cfg.n_obs_steps, cfg.horizon, cfg.window_pad_after
    )
    windows = min(windows, len(obs_rows))
    pick = np.random.default_rng(seed).choice(len(obs_rows), windows, replace=False)
    obs = torch.as_tensor(demos.obs[obs_rows[pick]], dtype=torch.float32)
    labels = demos.actions[act_rows[pick][:, cfg.n_obs_steps - 1]]
    plan = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(seed))
    err = np.abs(plan[:, cfg.n_obs_steps - 1].numpy() - labels)
    starts = np.concatenate([[0], demos.episode_ends[:-1]])
    current = obs_rows[pick][:, -1]
    frame = current - starts[np.searchsorted(demos.episode_ends, current, side="right")]
    print(f"{task}: |plan - expert| of the current action, {windows} windows, by frame")
    for lo, hi in FRAME_BINS:
        m = (frame >= lo) & (frame < hi)
        if m.any():
            print(
                f"  frames {lo:>2}-{hi:<4} n={int(m.sum()):>4}  error {err[m].mean(0).round(3)}"
                f"  |label| {np.abs(labels[m]).mean(0).round(3)}"
            )


def block_choice_modes(policy: DiffusionPolicy, demos: Demos, episodes: int, samples: int) -> None:
    """Print how plans from each start observation split between the two blocks."""
    o_steps = policy.config.n_obs_steps
    idx = {name: i for i, name in enumerate(BLOCK_CHOICE_OBS_FIELDS)}

    def xy(o: np.ndarray, body: str) -> np.ndarray:
        return o[[idx[f"{body}_x"], idx[f"{body}_y"]]]

    step = PandaConfig().max_translation
    gain = ExpertGains().position_gain
    starts = np.concatenate([[0], demos.episode_ends[:-1]])
    for e in range(min(episodes, demos.n_episodes)):
        o = demos.obs[starts[e]]
        history = np.repeat(o[None, None], o_steps, axis=1).repeat(samples, axis=0)
        gen = torch.Generator().manual_seed(e)
        plan = policy.predict_action_chunk(history, generator=gen).numpy()
        first = plan[:, o_steps - 1, :2]
        ee = xy(o, "ee")
        to = {b: np.clip(gain * (xy(o, f"{b}_block") - ee) / step, -1, 1) for b in ("red", "blue")}
        d = {b: np.linalg.norm(first - t, axis=1) for b, t in to.items()}
        moved = np.linalg.norm(plan[:, o_steps - 1 : o_steps + 7, :2].sum(1) * step, axis=1)
        print(
            f"  demo {e}: first action nearer red {np.mean(d['red'] < d['blue']):.2f}, "
            f"distance to the nearer block's action {np.minimum(d['red'], d['blue']).mean():.2f} "
            f"(between the two {np.linalg.norm(to['red'] - to['blue']):.2f}); "
            f"8-frame move p25/p50/p75 {np.percentile(moved, [25, 50, 75]).round(3)} m"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task", choices=TASK_NAMES)
    parser.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped one")
    parser.add_argument("--demos", type=Path, default=None, help="default: demos/TASK.npz")
    parser.add_argument("--windows", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.windows < 1:
        parser.error("--windows must be >= 1")
    torch.set_num_threads(1)
    ckpt_path = args.checkpoint or default_checkpoint_path(args.task, "diffusion")
    demo_path = args.demos or Path("demos") / f"{args.task}.npz"
    try:
        ckpt = load_checkpoint(ckpt_path, kind="diffusion", task=args.task)
        demos = load_demos(demo_path)
        if ckpt.config.obs_dim != demos.obs.shape[1]:
            raise ValueError(
                f"{demo_path} has {demos.obs.shape[1]}-D observations, {ckpt_path} expects "
                f"{ckpt.config.obs_dim}"
            )
    except ValueError as exc:  # CheckpointError, DemoFileError, a dimension mismatch
        sys.exit(f"error: {exc}")
    if ckpt.provenance.get("demo_sha256") not in (None, file_sha256(demo_path)):
        print(f"note: {demo_path} is not the demo file {ckpt_path} was trained on")
    policy = ckpt.policy(fast=True, threads=1)
    open_loop_errors(args.task, policy, demos, args.windows, args.seed)
    if args.task == "block-choice":
        block_choice_modes(policy, demos, episodes=4, samples=64)


if __name__ == "__main__":
    main()
