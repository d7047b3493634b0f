"""The demonstrator's page: ``/d/{token}`` records episodes into a demonstration set.

The page is the participant's live page without corruption or copilot (see
:mod:`app.demo_live`): the goal in words and colour, Start, 3-2-1, the live view with a
time-left HUD, the outcome and whether the episode was kept, the set's progress per goal, and a
button that discards the last kept episode. JSON: ``GET /d/{token}/api/status`` (polled),
``POST /d/{token}/api/begin`` (start the next episode after the countdown; 409 with the reason
when the set is complete or no live slot is free) and ``POST /d/{token}/api/discard``. An
unknown token gets 404 and nothing else.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response

from app.demo_live import DemoManager, DemoStation
from app.goals import CONTROLS, device_kind
from app.web import check_same_origin, render
from study.errors import NotFoundError


def _manager(request: Request) -> DemoManager:
    return request.app.state.disco.demos


def _station(request: Request, token: str) -> DemoStation:
    try:
        return _manager(request).attach(token)
    except NotFoundError:
        raise HTTPException(
            404, "This link is not valid. Please check it or ask the experimenter."
        ) from None


def demonstrator_router() -> APIRouter:
    """The demonstrator routes (all under ``/d/{token}``)."""
    router = APIRouter(tags=["demonstrator"])

    @router.get("/d/{token}", include_in_schema=False)
    def page(request: Request, token: str) -> Response:
        station = _station(request, token)
        manager = _manager(request)
        goal = manager.preview(station)
        status = manager.status(station)
        server = request.app.state.disco
        return render(
            request,
            "d_live.html",
            token=token,
            base=f"/d/{token}",
            task=station.task,
            kind=device_kind(station.task),
            controls=CONTROLS[device_kind(station.task)],
            input_path=f"/input/{token}",
            view_url=server.view_url(request, token),
            code=station.code,
            info=status["set"],
            prompt=status["next_prompt"] if goal else None,
        )

    @router.get("/d/{token}/api/status")
    def status(request: Request, token: str) -> dict[str, Any]:
        """The set's progress, the next goal and the episode in flight (or the last one)."""
        return _manager(request).status(_station(request, token))

    @router.post("/d/{token}/api/begin")
    def begin(request: Request, token: str) -> dict[str, Any]:
        """Start the next episode after the countdown (idempotent while one is in flight)."""
        check_same_origin(request)
        station = _station(request, token)
        manager = _manager(request)
        manager.begin(station)
        return manager.status(station)

    @router.post("/d/{token}/api/discard")
    def discard(request: Request, token: str) -> dict[str, Any]:
        """Discard the newest kept episode of this demonstrator (409 when there is none)."""
        check_same_origin(request)
        station = _station(request, token)
        manager = _manager(request)
        if manager.discard_last(station) is None:
            raise HTTPException(409, "you have no episode to discard yet")
        return manager.status(station)

    return router
