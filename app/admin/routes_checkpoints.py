"""The checkpoint registry's admin page (``/admin/checkpoints``): the registered checkpoints of
each task with their evaluation, a form that registers a file inside a checkpoint folder, and
per entry an "evaluate" button (it queues a background evaluation job) and "delete"."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from app.admin.deps import Admin, check_csrf, server_of
from app.auth import AdminSession
from app.web import Form, RowId, read_form, redirect, render
from study.errors import NotFoundError, StateError
from study.registry import (
    RegistryError,
    delete_checkpoint,
    engine_checkpoint_roots,
    engine_registry_dir,
    evaluation_jobs,
    list_checkpoints,
    queue_evaluation,
    register_checkpoint,
)

PAGE = "/admin/checkpoints"
MAX_PATH = 4096


def checkpoints_router() -> APIRouter:
    """The registry page and its three forms (the guard is the including router's)."""
    router = APIRouter(prefix=PAGE)

    @router.get("")
    def page(request: Request, admin: Admin) -> Response:
        return _page(request, admin)

    @router.post("")
    def register(
        request: Request, admin: Admin, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        path = form.get("path", "").strip()
        name = form.get("name", "").strip() or None
        values = {"path": path, "name": name or "", "evaluate": form.get("evaluate", "")}
        if not path or len(path) > MAX_PATH:
            why = "path: give the checkpoint file's path" if not path else "path: too long"
            return _page(request, admin, error=why, values=values, status_code=400)
        engine = server_of(request).engine
        try:
            entry_id = register_checkpoint(engine, path, name=name, source="file", confine=True)
            if form.get("evaluate"):
                queue_evaluation(engine, entry_id)
        except RegistryError as exc:
            return _page(request, admin, error=str(exc), values=values, status_code=400)
        return redirect(f"{PAGE}#c{entry_id}")

    @router.post("/{checkpoint_id}/evaluate")
    def evaluate(
        request: Request,
        admin: Admin,
        checkpoint_id: RowId,
        form: Annotated[Form, Depends(read_form)],
    ) -> Response:
        check_csrf(request, admin, form)
        queue_evaluation(server_of(request).engine, checkpoint_id)  # unknown id: 404
        return redirect(f"{PAGE}#c{checkpoint_id}")

    @router.post("/{checkpoint_id}/delete")
    def delete(
        request: Request,
        admin: Admin,
        checkpoint_id: RowId,
        form: Annotated[Form, Depends(read_form)],
    ) -> Response:
        check_csrf(request, admin, form)
        try:
            delete_checkpoint(server_of(request).engine, checkpoint_id)
        except RegistryError as exc:  # unknown: 404; named by a study: 409; shipped: 400
            status = (
                404
                if isinstance(exc, NotFoundError)
                else 409
                if isinstance(exc, StateError)
                else 400
            )
            return _page(request, admin, error=str(exc), status_code=status)
        return redirect(PAGE)

    return router


def _page(
    request: Request,
    admin: AdminSession,
    error: str = "",
    values: dict[str, str] | None = None,
    status_code: int = 200,
) -> Response:
    from sim.tasks import TASK_NAMES

    engine = server_of(request).engine
    entries = list_checkpoints(engine)
    jobs = evaluation_jobs(engine)
    groups = [(task, [e for e in entries if e.task == task]) for task in TASK_NAMES]
    return render(
        request,
        "admin_checkpoints.html",
        status_code=status_code,
        admin=admin,
        groups=[(task, rows) for task, rows in groups if rows],
        jobs=jobs,
        roots=[str(r) for r in engine_checkpoint_roots(engine)],
        registry_dir=str(engine_registry_dir(engine)),
        error=error,
        values=values or {"path": "", "name": "", "evaluate": "1"},
    )
