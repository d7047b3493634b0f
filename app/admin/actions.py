"""The experimenter's actions on a live session, shared by the admin pages and the API."""

from __future__ import annotations

from typing import Literal

from fastapi import HTTPException, Request
from pydantic import BaseModel, Field

from app.admin.deps import server_of
from study.errors import StateError


class SessionAction(BaseModel):
    """An experimenter action on a session (``reason`` is required for abort and end)."""

    reason: str = Field(default="", max_length=500)


ActionName = Literal["pause", "resume", "abort", "end"]


def session_action(request: Request, session_id: int, action: str, reason: str) -> str:
    """Pause / resume / abort the running trial / end the session; returns what happened."""
    server = server_of(request)
    manager = server.manager
    reason = reason.strip()
    if action == "pause":
        server.flow.pause(session_id, reason=reason)
        manager.changed(session_id)
        return "paused: no new trial starts until resumed (a running trial runs to its end)"
    if action == "resume":
        server.flow.resume(session_id)
        manager.changed(session_id)
        return "resumed"
    if action == "abort":
        if not reason:
            raise StateError("aborting a trial needs a reason")
        return manager.abort(session_id, reason)
    if action == "end":
        if not reason:
            raise StateError("ending a session needs a reason")
        manager.end_session(session_id, reason)
        return "session ended"
    raise HTTPException(404, f"unknown action {action!r}")
