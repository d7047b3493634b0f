"""Recruitment and withdrawal pages: the open study link ``/s/{slug}``, the end page's
redirects, and ``/p/{token}/withdraw``.

``GET /s/{slug}?PARAM=...`` finds or makes the visitor's participant (:func:`study.recruitment.
enter_by_link`) and sends them (303) to their own ``/p/{token}`` page. The study's
``participant_id_param`` is required when it names one (400 with why otherwise); values are at
most :data:`~study.recruitment.MAX_PARAM_LENGTH` printable characters. Without an id parameter
the visitor's token is kept in a cookie scoped to the link, so coming back to the link finds
the same participant. An unknown or closed link is a 404 page, a full study a 403 page with
"this study is full", a withdrawn participant the "You have withdrawn" page.

The end page (:func:`end_page_context`) of a link participant redirects: after the last trial
(the session at ``done``, not ended early: the last answer is committed in the transaction that
reached ``done``, and the page is rendered from the database after it) to the study's
completion URL with its code, and, after declining consent or failing the pre-study check (an
``end_reason`` of ``consent declined`` or ``screened out: ...``), to its screen-out URL. The
redirect is a plain link plus a ``<meta http-equiv="refresh">`` after
:data:`REDIRECT_DELAY_S`, so it works without JavaScript; the page's ``form-action 'self'``
policy rules out sending a form's 303 off-site.

Withdrawing: ``GET /p/{token}/withdraw`` asks to confirm (saying what happens to the data),
``POST`` (same-origin check, as every participant form) stops a live trial, ends the session
and withdraws (:func:`study.recruitment.withdraw_participant`); the participant's link then
shows "You have withdrawn".
"""

from __future__ import annotations

import re
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response
from sqlalchemy import select

from app.web import check_same_origin, redirect, render
from study.db import transaction
from study.errors import NotFoundError, StateError, StudyFullError, WithdrawnError
from study.models import Participant, StudySession
from study.recruitment import (
    MAX_PARAM_LENGTH,
    WITHDRAWN_REASON,
    enter_by_link,
    link_settings,
    participant_status,
    withdraw_participant,
    withdrawal_mode,
)
from study.session.check import SCREENED_OUT
from study.session.flow import CONSENT_DECLINED
from study.session.views import SessionView
from study.store import get_study, study_config

REDIRECT_DELAY_S = 5
"""Seconds the end page shows (the completion code) before it redirects by itself."""
_SLUG = re.compile(r"^[A-Za-z0-9_-]{1,40}$")
COOKIE_MAX_AGE_S = 30 * 24 * 3600


def _cookie_name(slug: str) -> str:
    return f"disco_link_{slug}"


def _param(request: Request, name: str) -> str | None:
    values = request.query_params.getlist(name)
    if not values or values[-1] == "":
        return None
    value = values[-1]
    if len(value) > MAX_PARAM_LENGTH or not value.isprintable() or value != value.strip():
        raise HTTPException(
            400,
            f"The link's parameter {name} is not valid (at most {MAX_PARAM_LENGTH} printable "
            "characters). Please open the study again from where you found it.",
        )
    return value


def is_screened_out(view: SessionView) -> bool:
    """The session ended by declining consent or by failing the pre-study check."""
    reason = view.end_reason or ""
    return view.ended_early and (reason == CONSENT_DECLINED or reason.startswith(SCREENED_OUT))


def end_page_context(request: Request, view: SessionView) -> dict[str, Any]:
    """What the end page adds for a link participant: ``completion_code``, ``redirect_url``
    and ``redirect_kind`` (``completion`` / ``screenout``); nothing for others."""
    engine = request.app.state.disco.engine
    with transaction(engine) as db:
        source = db.scalar(
            select(Participant.source).where(
                Participant.study_id == view.study_id, Participant.code == view.participant
            )
        )
        cfg = study_config(get_study(db, view.study_id)).recruitment
    if source != "link":
        return {}
    if not view.ended_early:
        return {
            "completion_code": cfg.completion_code,
            "redirect_url": cfg.completion_target(),
            "redirect_kind": "completion",
            "redirect_delay_s": REDIRECT_DELAY_S,
        }
    if is_screened_out(view) and cfg.screenout_url:
        return {
            "redirect_url": cfg.screenout_url,
            "redirect_kind": "screenout",
            "redirect_delay_s": REDIRECT_DELAY_S,
        }
    return {}


def withdrawn_page(request: Request, status_code: int = 200) -> Response:
    """The page of a participant who has withdrawn (not an error: 200)."""
    return render(request, "p_withdrawn.html", status_code=status_code)


def recruit_router() -> APIRouter:
    """The open link and the withdrawal pages."""
    router = APIRouter(tags=["recruitment"])

    @router.get("/s/{slug}", include_in_schema=False)
    def open_link(request: Request, slug: str) -> Response:
        engine = request.app.state.disco.engine
        if not _SLUG.match(slug):
            raise HTTPException(404, "This study link is not valid. Please check it.")
        try:
            _, cfg = link_settings(engine, slug)
        except NotFoundError:
            raise HTTPException(
                404, "This study link is not valid or no longer open. Please check it."
            ) from None
        external_id = None
        if cfg.participant_id_param is not None:
            external_id = _param(request, cfg.participant_id_param)
            if external_id is None:
                raise HTTPException(
                    400,
                    f"This link needs your participant id (the {cfg.participant_id_param} "
                    "parameter), which the recruitment platform adds. Please open the study "
                    "from the platform's page.",
                )
        params = {}
        for name in cfg.store_params:
            value = _param(request, name)
            if value is not None:
                params[name] = value
        remembered = None
        if external_id is None:
            remembered = request.cookies.get(_cookie_name(slug))
            if remembered is not None and len(remembered) > 128:
                remembered = None
        try:
            visit = enter_by_link(engine, slug, external_id, params, known_token=remembered)
        except WithdrawnError:
            return withdrawn_page(request)
        except StudyFullError:
            return render(
                request,
                "p_notice.html",
                status_code=403,
                title="This study is full",
                message="Thank you for your interest: every place in this study has been "
                "taken. You may close this page.",
            )
        response = redirect(f"/p/{visit.token}")
        if external_id is None:
            response.set_cookie(
                _cookie_name(slug),
                visit.token,
                max_age=COOKIE_MAX_AGE_S,
                path=f"/s/{slug}",
                httponly=True,
                samesite="lax",
                secure=request.url.scheme == "https",
            )
        return response

    @router.get("/p/{token}/withdraw", include_in_schema=False)
    def withdraw_form(request: Request, token: str) -> Response:
        found = participant_status(request.app.state.disco.engine, token)
        if found is None:
            raise HTTPException(
                404, "This link is not valid. Please check it or ask the experimenter."
            )
        study_id, _, withdrawn = found
        if withdrawn:
            return redirect(f"/p/{token}")
        mode = withdrawal_mode(request.app.state.disco.engine, study_id)
        return render(request, "p_withdraw.html", base=f"/p/{token}", mode=mode)

    @router.post("/p/{token}/withdraw", include_in_schema=False)
    def withdraw(request: Request, token: str) -> Response:
        check_same_origin(request)
        server = request.app.state.disco
        found = participant_status(server.engine, token)
        if found is None:
            raise HTTPException(
                404, "This link is not valid. Please check it or ask the experimenter."
            )
        study_id, code, withdrawn = found
        if not withdrawn:
            manager = server.manager
            with transaction(server.engine) as db:
                session_id = db.scalar(
                    select(StudySession.id)
                    .join(Participant, Participant.id == StudySession.participant_id)
                    .where(Participant.study_id == study_id, Participant.code == code)
                )
            if session_id is not None:
                try:  # stops a live trial here first (one on another server: on its renewal)
                    manager.end_session(session_id, WITHDRAWN_REASON, actor="participant")
                except (StateError, NotFoundError):
                    pass  # done already, or deleted by a withdrawal meanwhile (a double click)
            withdraw_participant(server.engine, study_id, code, actor="participant")
            if session_id is not None:
                manager.detach(session_id)
        return redirect(f"/p/{token}")

    return router
