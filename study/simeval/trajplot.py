"""``disco plot-trajectories``: sample paths per condition, coloured by outcome.

Intersection (paper Fig. 3b): car paths (x, y) on the road plan, black = crash, red = wrong
goal, green = success, grey = timeout; by default every episode has the goal ``left``, as in the
paper. Arm tasks (Fig. 4c): top-down end-effector paths (x, y), green = correct, red = wrong,
grey = timeout. One panel per condition (default: the compare conditions), the same episode
seeds in every panel.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon

from sim.tasks import task_spec
from sim.vector import EpisodeRecord
from study.pilots import PilotConfig
from study.simeval.conditions import (
    Condition,
    check_counts,
    check_pilot,
    check_task,
    paper_conditions,
    resolve_checkpoints,
    run_condition,
)
from study.simeval.errors import SimEvalError
from study.simeval.plots import save_figure

#: Outcome colours: the paper's black crash, red wrong, green success.
OUTCOME_COLOURS: dict[str, str] = {
    "crash": "black",
    "wrong": "#d62728",
    "success": "#2ca02c",
    "timeout": "#999999",
}


def outcome_label(task: str, outcome: str) -> str:
    """The legend text of an outcome on ``task``."""
    if outcome == "success":
        return "success" if task == "intersection" else "correct"
    if outcome == "wrong":
        return "wrong goal" if task == "intersection" else "wrong"
    return outcome


def _draw_roads(ax: Any) -> None:
    from sim.intersection import IntersectionGeometry

    geo = IntersectionGeometry.build()
    for piece in geo.surface_pieces:
        ax.add_patch(Polygon(piece, closed=True, facecolor="#e6e6e6", edgecolor="none", zorder=0))
    for line in geo.solid_lines.values():
        ax.plot(line[:, 0], line[:, 1], color="#555555", linewidth=0.8, zorder=1)
    for line in geo.lane_dividers.values():
        ax.plot(line[:, 0], line[:, 1], color="#aaaaaa", linewidth=0.5, linestyle="--", zorder=1)
    pts = np.concatenate(list(geo.solid_lines.values()))
    ax.set_xlim(pts[:, 0].min() - 2, pts[:, 0].max() + 2)
    ax.set_ylim(pts[:, 1].min() - 2, pts[:, 1].max() + 2)


def trajectory_figure(
    task: str,
    runs: Sequence[tuple[Condition, Sequence[EpisodeRecord]]],
    title: str = "",
) -> Figure:
    """One panel per condition with every episode's path, coloured by outcome."""
    n = len(runs)
    layout = task_spec(task).plot
    cols = min(n, layout.columns)
    rows = (n + cols - 1) // cols
    size = layout.panel_in
    fig = Figure(figsize=(size * cols, size * rows + 0.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    seen: set[str] = set()
    for ax, (cond, records) in zip(axes, runs, strict=False):
        if task == "intersection":
            _draw_roads(ax)
        counts: dict[str, int] = {}
        for rec in records:
            path = np.asarray(rec.trajectory, dtype=float)
            if path.ndim != 2 or len(path) == 0:
                continue
            colour = OUTCOME_COLOURS.get(rec.outcome, "#1f77b4")
            ax.plot(path[:, 0], path[:, 1], color=colour, linewidth=1.0, alpha=0.75, zorder=2)
            ax.plot(path[0, 0], path[0, 1], "o", color=colour, markersize=2.5, zorder=3)
            counts[rec.outcome] = counts.get(rec.outcome, 0) + 1
            seen.add(rec.outcome)
        ax.set_aspect("equal", adjustable="box")
        summary = ", ".join(f"{v} {outcome_label(task, k)}" for k, v in sorted(counts.items()))
        ax.set_title(f"{cond.label}\n{summary}", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.tick_params(labelsize=7)
    if task != "intersection":  # one top-down frame for every panel, so they compare
        paths = [np.asarray(r.trajectory, float) for _, recs in runs for r in recs]
        pts = np.concatenate(
            [q[:, :2] for q in paths if q.ndim == 2 and len(q)] or [np.zeros((1, 2))]
        )
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        half = max(float((hi - lo).max()) / 2 * 1.08, 0.05)
        mid = (lo + hi) / 2
        for ax in axes[:n]:
            ax.set_xlim(mid[0] - half, mid[0] + half)
            ax.set_ylim(mid[1] - half, mid[1] + half)
    for ax in axes[n:]:
        ax.set_visible(False)
    handles = [
        Line2D([], [], color=OUTCOME_COLOURS[k], label=outcome_label(task, k))
        for k in OUTCOME_COLOURS
        if k in seen
    ]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def plot_trajectories(
    task: str,
    out: str | Path,
    *,
    pilot: PilotConfig | str = "corrupted",
    episodes: int = 10,
    seed: int = 0,
    goal: str | None = "default",
    conditions: Sequence[Condition] | None = None,
    checkpoints: dict[str, str | Path | None] | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` per condition with positions recorded and write the PNG ``out``.

    ``goal``: ``"default"`` (the task's plot goal, :class:`sim.tasks.PlotDefaults`: left for the
    intersection, balanced on the arm tasks), None
    (balanced) or a goal name given to every episode. Returns what was plotted.
    """
    task = check_task(task)
    pilot_cfg = check_pilot(pilot, task)
    check_counts(episodes, 1)
    if goal == "default":
        goal = task_spec(task).plot.goal
    if goal is not None and goal not in task_spec(task).goals:
        raise SimEvalError(
            f"unknown goal {goal!r} for {task}; expected one of {list(task_spec(task).goals)}"
        )
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise SimEvalError(f"--out must name a .png file, got {out}")
    conds = list(conditions) if conditions is not None else paper_conditions(task)
    paths = resolve_checkpoints(task, conds, checkpoints)
    runs = []
    for cond in conds:
        kind = {"disco": "diffusion", "state-based": "state-based"}.get(cond.kind)
        run = run_condition(
            task,
            pilot_cfg,
            cond.copilot,
            episodes,
            1,
            seed,
            paths.get(kind) if kind else None,
            record_positions=True,
            goal=goal,
        )
        runs.append((cond, run.repeats[0]))
    what = "end-effector paths, top-down" if task != "intersection" else "car paths"
    title = f"{task}: {what}, {pilot_cfg.kind} pilot, goal {goal or 'balanced'}, seed {seed}"
    save_figure(trajectory_figure(task, runs, title), out)
    return {
        "out": str(out),
        "task": task,
        "pilot": pilot_cfg.kind,
        "pilot_config": pilot_cfg.as_dict(),
        "goal": goal,
        "episodes": episodes,
        "seed": seed,
        "checkpoints": paths,
        "conditions": [
            {
                "label": c.label,
                **c.params(),
                "outcomes": {o: sum(r.outcome == o for r in recs) for o in OUTCOME_COLOURS},
            }
            for c, recs in runs
        ],
    }
