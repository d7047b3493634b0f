"""The live sessions page and the experimenter's actions on a session (pause / resume, abort
the trial, end the session), each a form post that returns to the page it came from."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from app.admin.actions import ActionName, session_action
from app.admin.deps import Admin, check_csrf, safe_next, server_of
from app.admin.live_table import admission_table, live_rows
from app.web import Form, RowId, read_form, redirect, render


def live_router() -> APIRouter:
    """``/admin/live`` and ``/admin/sessions/{id}/{action}`` (the guard: the including router)."""
    router = APIRouter(prefix="/admin")

    @router.get("/live")
    def live(request: Request, admin: Admin) -> Response:
        manager = server_of(request).manager
        return render(
            request,
            "admin_live.html",
            admin=admin,
            rows=live_rows(manager),
            admission=admission_table(manager),
        )

    @router.post("/sessions/{session_id}/{action}")
    def act(
        request: Request,
        admin: Admin,
        session_id: RowId,
        action: ActionName,
        form: Annotated[Form, Depends(read_form)],
    ) -> Response:
        check_csrf(request, admin, form)
        session_action(request, session_id, action, form.get("reason", ""))
        back = form.get("back", "/admin/live")
        return redirect(safe_next(back))

    return router
