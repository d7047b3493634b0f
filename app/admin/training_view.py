"""The training page's pieces: a job as its table row and JSON (with the loss curve as SVG
polyline points, so the page's script and the first render draw the same line), and the form's
defaults per task and policy (the shipped recipe)."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any

from policies.recipe import NETWORK_SIZES
from sim.tasks import TASK_NAMES, task_spec
from study.training_jobs import JobInfo, checkpoint_name

CURVE_W, CURVE_H = 240, 64
CURVE_PAD = 3


def curve_points(
    loss_log: list[list[float]], total_steps: int, w: int = CURVE_W, h: int = CURVE_H
) -> str:
    """``loss_log`` (``[[step, loss], …]``) as SVG polyline points: step on x over the whole
    run (0 … ``total_steps``), log10 of the loss on y between the log's smallest and largest
    values (a loss falls over orders of magnitude; non-positive values are left out)."""
    pts = [(float(s), float(v)) for s, v in loss_log if v is not None and float(v) > 0]
    if not pts:
        return ""
    ys = [math.log10(v) for _, v in pts]
    lo, hi = min(ys), max(ys)
    span = hi - lo or 1.0
    x_max = max(float(total_steps), pts[-1][0], 1.0)
    inner_w, inner_h = w - 2 * CURVE_PAD, h - 2 * CURVE_PAD
    out = []
    for (s, _), y in zip(pts, ys, strict=True):
        px = CURVE_PAD + inner_w * s / x_max
        py = CURVE_PAD + inner_h * (1.0 - (y - lo) / span)
        out.append(f"{px:.1f},{py:.1f}")
    return " ".join(out)


def job_json(job: JobInfo, live: dict[str, Any] | None = None) -> dict[str, Any]:
    """A job as the page and ``/api/admin/training/{id}`` show it: :meth:`JobInfo.as_dict`
    plus ``curve`` (polyline points), ``loss_range`` and — for the job this server runs now —
    ``paused`` (held while a trial is live), ``pid`` and ``scheduling``."""
    out = job.as_dict()
    out["curve"] = curve_points(job.loss_log, job.total_steps)
    losses = [v for _, v in job.loss_log if v is not None]
    out["loss_range"] = [min(losses), max(losses)] if losses else None
    mine = live is not None and live.get("job_id") == job.id
    out["paused"] = bool(mine and live.get("paused"))  # type: ignore[union-attr]
    out["pid"] = live.get("pid") if mine else None  # type: ignore[union-attr]
    out["scheduling"] = live.get("scheduling") if mine else None  # type: ignore[union-attr]
    out["status_text"] = status_text(out)
    out.update(timing(job))
    out["recipe_text"] = recipe_text(job)
    out["checkpoint_file"] = (
        f"job-{job.id}/{checkpoint_name(job.task, job.policy, job.id)}.pt"
        if job.status == "completed" and job.kind == "train"
        else None
    )
    return out


PREDICTION_WORDS = {"epsilon": "predicts ε (noise)", "sample": "predicts x0 (actions)"}


def recipe_text(job: JobInfo) -> str:
    """A train job's recipe in a few words: ``network 32,64 · predicts ε (noise) · seed 0``
    (then any other config override as ``key=value``); empty for other jobs."""
    if job.kind != "train":
        return ""
    overrides = dict(job.recipe.get("overrides") or {})
    parts = []
    dims = overrides.pop("down_dims", None)
    if dims is not None:
        parts.append("network " + ",".join(str(d) for d in dims))
    prediction = str(overrides.pop("prediction_type", "epsilon"))
    parts.append(PREDICTION_WORDS.get(prediction, f"predicts {prediction}"))
    parts.append(f"seed {job.recipe.get('seed', 0)}")
    parts += [f"{k}={v}" for k, v in overrides.items()]
    return " · ".join(parts)


def duration_text(seconds: float) -> str:
    """``45 s``, ``12 min``, ``2 h 05 min``."""
    s = max(0, int(round(seconds)))
    if s < 90:
        return f"{s} s"
    if s < 5400:
        return f"{round(s / 60)} min"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def timing(job: JobInfo, now: datetime | None = None) -> dict[str, Any]:
    """``elapsed_s`` since the job first started (to its end), and for a running job
    ``eta_s``: the steps left at the pace so far, paused time not counted (a rough guess: the
    job runs on the CPU time nothing else uses); ``timing_text`` says both."""
    if job.started_at is None:
        return {"elapsed_s": None, "eta_s": None, "timing_text": ""}
    end = job.ended_at or now or datetime.now(UTC)
    elapsed = max(0.0, (end - job.started_at).total_seconds())
    eta = None
    working = elapsed - job.paused_s
    if job.status == "running" and job.step > 0 and working > 0:
        eta = (job.total_steps - job.step) * working / job.step
    text = ("ran " if job.ended else "running for ") + duration_text(elapsed)
    if eta is not None:
        text += f", about {duration_text(eta)} left at this pace"
    return {
        "elapsed_s": round(elapsed, 1),
        "eta_s": None if eta is None else round(eta),
        "timing_text": text,
    }


def status_text(job: dict[str, Any]) -> str:
    """One line for the status cell: ``running · paused (a trial is live)``, ``cancelling``…"""
    status = job["status"]
    if status == "running" and job.get("cancel_requested"):
        return "cancelling"
    if status == "running" and job.get("paused"):
        return "running · paused (a trial is live)"
    if status == "running" and job["step"] == 0 and not job.get("loss_log"):
        return "running · starting (loading the data)"
    if status == "queued" and job.get("state_saved"):
        return f"queued (resumes at step {job['step']})"
    return status


def form_defaults() -> dict[str, Any]:
    """Per task and policy, the shipped recipe's steps and prediction type, and per policy the
    network sizes — what the form shows as its defaults (``data-recipes``)."""
    recipes: dict[str, Any] = {}
    for task in TASK_NAMES:
        r = task_spec(task).recipe
        recipes[task] = {
            policy: {
                "steps": r.steps(policy),
                "prediction_type": r.overrides(policy).get("prediction_type", "epsilon"),
            }
            for policy in NETWORK_SIZES
        }
    sizes = {p: {k: ",".join(map(str, v)) for k, v in s.items()} for p, s in NETWORK_SIZES.items()}
    return {"recipes": recipes, "sizes": sizes}
