"""The training page (``/admin/training``: start a job from a demo set, the jobs with their
loss curves, cancel) and its JSON (``/api/admin/training``, ``/api/admin/training/{id}``, which
the page polls). Every form is CSRF-checked; a bad value re-renders the form with a 400 and the
reason."""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from app.admin.deps import Admin, check_csrf, server_of
from app.admin.training_view import form_defaults, job_json
from app.auth import AdminSession
from app.web import Form, RowId, form_id, read_form, redirect, render
from policies.diffusion.configuration import POLICY_KINDS
from policies.recipe import NETWORK_SIZES, RecipeError, network_size
from study.demo_sets import list_sets
from study.errors import StudyError
from study.training_jobs import cancel_job, get_job, list_jobs, queue_training

PREDICTION_CHOICES = ("epsilon", "sample")
SIZE_CHOICES = ("small", "medium", "custom")
FORM_DEFAULTS = {"policy": "diffusion", "steps": "", "prediction_type": "", "size": "small"}


class FormError(ValueError):
    """A training form value that cannot be used (the page shows it with a 400)."""


def _live(request: Request) -> dict[str, Any] | None:
    sup = server_of(request).training
    return None if sup is None else sup.status()


def _jobs(request: Request) -> list[dict[str, Any]]:
    live = _live(request)
    return [job_json(j, live) for j in list_jobs(server_of(request).engine)]


def _page(
    request: Request,
    admin: AdminSession,
    values: dict[str, str] | None = None,
    error: str = "",
) -> Response:
    server = server_of(request)
    sets = list_sets(server.engine)
    shown = {**FORM_DEFAULTS, "seed": "0", "widths": "", **(values or {})}
    return render(
        request,
        "admin_training.html",
        status_code=400 if error else 200,
        admin=admin,
        sets=sets,
        jobs=_jobs(request),
        values=shown,
        error=error,
        policies=POLICY_KINDS,
        predictions=PREDICTION_CHOICES,
        sizes=SIZE_CHOICES,
        network_sizes=NETWORK_SIZES,
        defaults_json=json.dumps(form_defaults()),
        runs_here=server.training is not None,
        jobs_dir=str(server.jobs_dir),
    )


def _job_from_form(request: Request, form: Form) -> int:
    """Queue the job the form describes; :class:`FormError` or a study error saying what is
    wrong."""
    from study.demo_sets import set_info

    engine = server_of(request).engine
    try:
        set_id = form_id(form, "set_id")
    except Exception:
        raise FormError("choose a demo set") from None
    task = set_info(engine, set_id).task
    policy = form.get("policy", "diffusion")
    if policy not in POLICY_KINDS:
        raise FormError(f"policy must be one of {', '.join(POLICY_KINDS)}, not {policy!r}")
    steps_text = form.get("steps", "").strip()
    try:
        steps = int(steps_text) if steps_text else None
    except ValueError:
        raise FormError(f"steps must be a whole number, got {steps_text!r}") from None
    seed_text = form.get("seed", "0").strip() or "0"
    try:
        seed = int(seed_text)
    except ValueError:
        raise FormError(f"seed must be a whole number, got {seed_text!r}") from None
    overrides: dict[str, Any] = {}
    prediction = form.get("prediction_type", "").strip()
    if prediction:
        if prediction not in PREDICTION_CHOICES:
            raise FormError(
                f"prediction type must be {' or '.join(PREDICTION_CHOICES)}, not {prediction!r}"
            )
        overrides["prediction_type"] = prediction
    size = form.get("size", "small")
    if size not in SIZE_CHOICES:
        raise FormError(f"network size must be one of {', '.join(SIZE_CHOICES)}, not {size!r}")
    try:
        overrides["down_dims"] = network_size(
            policy, form.get("widths", "") if size == "custom" else size
        )
    except RecipeError as exc:
        raise FormError(str(exc)) from None
    return queue_training(
        engine,
        task=task,
        source=f"set:{set_id}",
        policy=policy,
        steps=steps,
        seed=seed,
        overrides=overrides,
    )


def training_router() -> APIRouter:
    """The training page and its forms (the guard is the including router's)."""
    router = APIRouter(prefix="/admin/training")

    @router.get("")
    def page(request: Request, admin: Admin) -> Response:
        return _page(request, admin)

    @router.post("")
    def start(
        request: Request, admin: Admin, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        try:
            job_id = _job_from_form(request, form)
        except (FormError, StudyError) as exc:
            values = {k: v for k, v in form.items() if k != "csrf"}
            return _page(request, admin, values, error=str(exc))
        return redirect(f"/admin/training#job-{job_id}")

    @router.post("/{job_id}/cancel")
    def cancel(
        request: Request, admin: Admin, job_id: RowId, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        cancel_job(server_of(request).engine, job_id)  # unknown: 404; ended: 409
        return redirect(f"/admin/training#job-{job_id}")

    return router


def training_api_router() -> APIRouter:
    """``/api/admin/training``: the jobs and one job, as JSON (the page polls the latter)."""
    router = APIRouter(prefix="/training")

    @router.get("")
    def api_jobs(request: Request) -> dict[str, Any]:
        """The newest jobs, newest first, each with its loss curve and whether it is paused."""
        return {"jobs": _jobs(request)}

    @router.get("/{job_id}")
    def api_job(request: Request, job_id: RowId) -> dict[str, Any]:
        """One job: status, step / total, loss log and curve, paused time, whether it is paused
        now (a trial is live), its history."""
        job = get_job(server_of(request).engine, job_id, events=True)
        return job_json(job, _live(request))

    return router
