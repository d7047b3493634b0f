"""The admin JSON API (``/api/admin/...``, in the OpenAPI schema): the same studies, live rows,
replays, bot runs, session actions and training jobs as the pages, as JSON."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request
from pydantic import ValidationError

from app.admin.actions import ActionName, SessionAction, session_action
from app.admin.deps import Admin, check_csrf, require_admin, server_of
from app.admin.live_table import admission_table, live_rows
from app.admin.queries import studies_overview, study_detail
from app.admin.routes_training import training_api_router
from app.web import RowId


async def action_body(request: Request, admin: Admin) -> SessionAction:
    """The JSON body of a session action, read only after the session and the CSRF token were
    checked (a FastAPI ``Body()`` parameter is read and parsed before any dependency runs, so an
    anonymous peer could make the server take in a body before being refused). Empty: no
    reason."""
    check_csrf(request, admin)
    raw = await request.body()  # bounded by app.http_limits.BodyLimit
    if not raw.strip():
        return SessionAction()
    try:
        return SessionAction.model_validate_json(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err.get("loc", ())) or "body"
        raise HTTPException(422, f"invalid request: {loc}: {err.get('msg', 'invalid')}") from None


def admin_api_router() -> APIRouter:
    """The admin JSON API (in the OpenAPI schema; every route needs a session)."""
    router = APIRouter(prefix="/api/admin", tags=["admin"], dependencies=[Depends(require_admin)])

    @router.get("/studies")
    def api_studies(request: Request) -> list[dict[str, Any]]:
        """Every study with its participant and session counts."""
        return studies_overview(server_of(request).engine)

    @router.get("/studies/{study_id}")
    def api_study(request: Request, study_id: RowId) -> dict[str, Any]:
        """One study: config, conditions (and whether their copilots can run), participants,
        the trials that ran (newest first, at most 500; each can be replayed)."""
        return study_detail(server_of(request).engine, study_id)

    @router.get("/live")
    def api_live(
        request: Request, ticks_last: Annotated[int | None, Query(ge=2, le=100_000)] = None
    ) -> dict[str, Any]:
        """``sessions``: the live sessions — step, trial in flight, condition, input rate and
        count, viewer pose updates, loop rate, tick jitter (``run.ticks``; over each trial's
        newest ``ticks_last`` periods when given), copilot plan latency, stutters and warm-up
        frames (``run.copilot_stats``), stutters of finished trials, whether it holds a live
        slot (``slot``) or its place in the queue (``queue_position``). ``admission``: the
        slots (``max_live``, 0 = no limit; ``live`` held, ``running`` trials) and the queue
        (``queue``: who, since when, position; see
        :meth:`app.live.LiveManager.admission_view`)."""
        manager = server_of(request).manager
        return {
            "sessions": live_rows(manager, ticks_last=ticks_last),
            "admission": admission_table(manager),
        }

    @router.get("/trials/{trial_id}/replay")
    def api_replay(request: Request, trial_id: RowId) -> dict[str, Any]:
        """Open (or reuse) the replay of a stored trial: its viewer path and facts (frames,
        whether the re-simulation matches the stored observations)."""
        server = server_of(request)
        replay = server.replays.open(trial_id)
        return {
            **replay.data.summary,
            "token": replay.token,
            "view_path": f"/view/{replay.token}/",
            "view_url": server.view_url(request, replay.token),
        }

    @router.get("/jobs")
    def api_jobs(request: Request, study: Annotated[RowId | None, Query()] = None) -> list[dict]:
        """Pilot bot runs started from the admin page."""
        return [j.as_dict() for j in server_of(request).jobs.jobs(study)]

    @router.post(
        "/sessions/{session_id}/{action}",
        openapi_extra={
            "requestBody": {
                "required": False,
                "content": {"application/json": {"schema": SessionAction.model_json_schema()}},
            }
        },
    )
    def api_act(
        request: Request,
        session_id: RowId,
        action: ActionName,
        body: Annotated[SessionAction, Depends(action_body)],
        x_csrf_token: Annotated[str | None, Header()] = None,  # for the schema; check_csrf reads it
    ) -> dict[str, str]:
        """Pause / resume / abort the running trial (reason) / end the session (reason)."""
        return {"result": session_action(request, session_id, action, body.reason)}

    router.include_router(training_api_router())
    return router
