"""Open-loop check of a diffusion checkpoint on its own demos (a diagnostic, not a test).

For random training windows it samples a plan from pure noise (γ = 1, as autonomous Diffusion
Policy does) and compares the plan's current-frame action with the expert's label, grouped by
the frame's place in its episode; the expert's label is deterministic given the goal, so the
error is what the network did not learn (or the goal it could not infer from the history).
For Block Choice it also samples many plans from each of the first demos' start observation and
reports how the first action splits between the two blocks, and how far each plan would move
the arm in its first 8 frames (a plan that commits to a block moves ~0.1-0.2 m).

    .venv/bin/python scripts/policy_open_loop.py block-choice [--checkpoint P] [--windows 300]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from policies.checkpoint import default_checkpoint_path
from policies.training import window_indices
from sim.demos import load_demos
from sim.panda.base import PandaConfig
from sim.panda.block_choice import BLOCK_CHOICE_OBS_FIELDS
from sim.panda.expert import ExpertGains
from study.simeval.conditions import load_policy

FRAME_BINS = ((0, 4), (4, 8), (8, 14), (14, 20), (20, 1000))


def open_loop_errors(task: str, checkpoint: str, windows: int, seed: int) -> None:
    """Print the mean absolute action error by frame-in-episode (rows: frame bins)."""
    policy = load_policy(checkpoint, "diffusion", task)
    cfg = policy.config
    demos = load_demos(f"demos/{task}.npz")
    obs_rows, act_rows = window_indices(
        demos.episode_ends, cfg.n_obs_steps, cfg.horizon, cfg.window_pad_after
    )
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


def block_choice_modes(checkpoint: str, episodes: int, samples: int) -> None:
    """Print how plans from each start observation split between the two blocks."""
    policy = load_policy(checkpoint, "diffusion", "block-choice")
    o_steps = policy.config.n_obs_steps
    demos = load_demos("demos/block-choice.npz")
    idx = {name: i for i, name in enumerate(BLOCK_CHOICE_OBS_FIELDS)}
    xy = lambda o, body: o[[idx[f"{body}_x"], idx[f"{body}_y"]]]  # noqa: E731
    step = PandaConfig().max_translation
    gain = ExpertGains().position_gain
    starts = np.concatenate([[0], demos.episode_ends[:-1]])
    for e in range(episodes):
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
    parser.add_argument("task", choices=("intersection", "block-choice", "drawers"))
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--windows", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    ckpt = args.checkpoint or str(default_checkpoint_path(args.task, "diffusion"))
    open_loop_errors(args.task, ckpt, args.windows, args.seed)
    if args.task == "block-choice":
        block_choice_modes(ckpt, episodes=4, samples=64)


if __name__ == "__main__":
    main()
