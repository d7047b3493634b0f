"""The pre-study check's page and its report: ``/p/{token}`` at the step ``check`` renders
``p_check.html`` (:func:`check_page`), and ``POST /p/{token}/api/check`` takes what the page
measured (:class:`~study.session.check.CheckReport`, JSON), adds the server's own measurement of
the session's input channel (round trips and clock offset: :mod:`app.input.network`) and lets
:meth:`study.session.flow.Flow.submit_check` judge and store the attempt.

A body that is not that JSON object is a 400 (415 for another content type, 413 when large) with
a message; a session not at the check is a 409.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from app.live import LiveSession
from app.web import check_same_origin, render
from study.db import transaction
from study.errors import NotAwaitingError
from study.session.check import USER_AGENT_MAX, CheckNetwork, CheckReport
from study.store import get_study, study_config

MAX_REPORT_BYTES = 4096  # a report is a few hundred bytes
WAYS = {
    "gamepad": "move your gamepad's sticks",
    "spacemouse": "push your SpaceMouse's cap",
    "keyboard": "hold a control key (for example W)",
}  # what the page asks a participant to do during the check, per allowed device


def check_page(request: Request, live: LiveSession, ctx: dict[str, Any]) -> Response:
    """The check page for a session at the step ``check``."""
    manager = request.app.state.disco.manager
    with transaction(manager.engine) as db:
        cfg = study_config(get_study(db, live.study_id)).check
    status = manager.flow.check_status(live.session_id)
    ways = [WAYS[d] for d in cfg.devices]
    text = ways[0] if len(ways) == 1 else ", ".join(ways[:-1]) + " or " + ways[-1]
    used = len(status["attempts"])
    return render(
        request,
        "p_check.html",
        check=cfg,
        attempts_used=used,
        ways=text,
        user_agent_max=USER_AGENT_MAX,
        **ctx,
    )


def _network(live: LiveSession, seconds: float) -> CheckNetwork:
    net = live.channel.network.recent(seconds)
    return CheckNetwork(net.rtt_p50_ms, net.rtt_p95_ms, net.rtt_samples, net.clock_offset_ms)


async def _report(request: Request) -> CheckReport:
    ctype = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if ctype != "application/json":
        raise HTTPException(415, "expected the check's report as application/json")
    body = bytearray()
    async for chunk in request.stream():
        body.extend(chunk)
        if len(body) > MAX_REPORT_BYTES:
            raise HTTPException(413, f"a check report is at most {MAX_REPORT_BYTES} bytes")
    try:
        data = json.loads(body)
    except (ValueError, UnicodeDecodeError, RecursionError):
        raise HTTPException(400, "the check report is not valid JSON") from None
    if not isinstance(data, dict):
        raise HTTPException(400, "the check report must be a JSON object")
    try:
        return CheckReport.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(x) for x in first.get("loc", ())) or "<root>"
        raise HTTPException(400, f"check report {loc}: {first.get('msg', 'invalid')}") from None


def check_router(live_of: Callable[[Request, str], LiveSession]) -> APIRouter:
    """``POST /p/{token}/api/check``; ``live_of`` resolves a token (404 for an unknown one)."""
    router = APIRouter(tags=["participant"])

    def judge(request: Request, live: LiveSession, report: CheckReport) -> dict[str, Any]:
        manager = request.app.state.disco.manager
        with transaction(manager.engine) as db:
            cfg = study_config(get_study(db, live.study_id)).check
        # the round trips of the page's measuring time (its own figure, bounded by the study's:
        # a shorter one only leaves fewer round trips to judge)
        network = _network(live, max(1.0, min(report.measured_s, cfg.measure_s)))
        try:
            out = manager.flow.submit_check(live.session_id, report, network)
        except NotAwaitingError as exc:
            raise HTTPException(409, str(exc)) from None
        manager.forget_view(live)
        return {
            "passed": out.passed,
            "failures": [{"code": f.code, "message": f.message} for f in out.failures],
            "attempt": out.attempt,
            "attempts_left": out.attempts_left,
            "screened_out": out.screened_out,
            "state": out.state,
            "network": asdict(network),
        }

    @router.post("/p/{token}/api/check")
    async def submit(request: Request, token: str) -> dict[str, Any]:
        """Judge and store one attempt of the pre-study check: ``passed``, ``failures``
        (``code`` and what to do: ``message``), ``attempt``, ``attempts_left``,
        ``screened_out``, ``state`` (the session's step now) and ``network`` (the server's
        measurement). 409 when the session is not at the check."""
        check_same_origin(request)
        # the database work runs on the thread pool: this event loop carries the input sockets
        live = await run_in_threadpool(live_of, request, token)
        report = await _report(request)
        return await run_in_threadpool(judge, request, live, report)

    return router
