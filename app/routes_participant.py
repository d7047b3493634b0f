"""The participant's pages: ``/p/{token}`` renders whatever step the session is at.

consent → demographics → the pre-study check (when the study has one: :mod:`app.routes_check`)
→ practice (free control, a visible countdown of the practice time) →
instructions (+ a device check) → for each trial: the goal in words and colour, the device
check, Start, a 3-2-1 countdown, the live view with a time-left HUD, the outcome → the
questionnaire → … → the end page (with the open link's completion or screen-out redirect:
:mod:`app.routes_recruit`, which also holds the withdrawal pages). The step lives in the
database (:class:`study.session.flow.Flow`), so a refresh or a reconnect lands on the right
page. Every route checks the token (its SHA-256 against the stored hash); an unknown token gets
404 and nothing else, a withdrawn participant's the "You have withdrawn" page (410 on the API).

JSON: ``GET /p/{token}/api/status`` (what the page polls) and ``POST /p/{token}/api/begin``
(start the next trial after the countdown, or, when every live slot is taken, wait in the queue:
the status's ``queue`` then gives the place, and the trial starts by itself when a slot frees).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import Response
from pydantic import BaseModel

from app.goals import CONTROLS, device_kind, goal_prompt
from app.live import LiveManager, LiveSession
from app.routes_check import check_page, check_router
from app.routes_recruit import end_page_context, withdrawn_page
from app.web import Form, check_same_origin, form_id, read_form, redirect, render
from study.db import transaction
from study.errors import NotAwaitingError, NotFoundError, StateError, WithdrawnError
from study.models import Trial
from study.recruitment import participant_status
from study.session.steps import (
    CHECK,
    CONSENT,
    DEMOGRAPHICS,
    DONE,
    INSTRUCTIONS,
    PRACTICE,
    QUESTIONNAIRE,
    TRIAL,
)
from study.store import get_study, study_config

OUTCOME_TEXT = {
    "success": ("Success!", "You reached the goal."),
    "wrong": ("Wrong goal", "That was not the goal you were given."),
    "crash": ("Crash", "The car left the road."),
    "timeout": ("Time is up", "The trial ran out of time."),
}


class RunStatus(BaseModel):
    """The trial in flight (or the last one)."""

    trial_id: int | None
    is_practice: bool
    phase: str
    countdown_s: float
    time_left_s: float | None
    time_limit_s: float
    elapsed_s: float | None
    status: str | None
    outcome: str | None
    reason: str | None
    message: str


class QueueStatus(BaseModel):
    """The session waits for a live slot (see :mod:`app.admission`)."""

    position: int  # 1: next
    waiting_s: float
    max_live: int


class Status(BaseModel):
    """Where the session stands (polled by the page a few times a second)."""

    state: str
    paused: bool
    position: int
    n_trials: int
    trial_id: int | None
    practice_left_s: float
    viewer: bool
    input_connections: int
    queue: QueueStatus | None
    run: RunStatus | None


def _manager(request: Request) -> LiveManager:
    return request.app.state.disco.manager


def _live(request: Request, token: str) -> LiveSession:
    try:
        return _manager(request).attach(token)
    except WithdrawnError:
        raise HTTPException(410, "You have withdrawn from this study.") from None
    except NotFoundError:
        raise HTTPException(
            404, "This link is not valid. Please check it or ask the experimenter."
        ) from None


def _trial_outcome(request: Request, trial_id: int) -> tuple[str | None, str | None, str]:
    with transaction(request.app.state.disco.engine) as db:
        t = db.get(Trial, trial_id)
        if t is None:
            return None, None, ""
        return t.outcome, t.status, t.abort_reason or ""


def _context(request: Request, live: LiveSession, token: str) -> dict[str, Any]:
    server = request.app.state.disco
    return {
        "token": token,
        "base": f"/p/{token}",
        "task": live.task,
        "kind": device_kind(live.task),
        "controls": CONTROLS[device_kind(live.task)],
        "input_path": f"/input/{token}",
        "view_url": server.view_url(request, token),
        "withdraw_url": f"/p/{token}/withdraw",
    }


def participant_router() -> APIRouter:
    """The participant routes (all under ``/p/{token}``)."""
    router = APIRouter(tags=["participant"])
    router.include_router(check_router(_live))  # the pre-study check's report

    @router.get("/p/{token}", include_in_schema=False)
    def page(request: Request, token: str) -> Response:
        manager = _manager(request)
        found = participant_status(manager.engine, token)
        if found is not None and found[2]:
            # withdrawn, perhaps from elsewhere (the CLI, another server) while this server
            # still holds the session: forget it here too
            held = manager.lookup(token)
            if held is not None:
                manager.detach(held.session_id)
            return withdrawn_page(request)
        try:
            live = _live(request, token)
        except HTTPException as exc:
            if exc.status_code == 410:
                return withdrawn_page(request)
            raise
        view = manager.view(live, fresh=True)
        ctx = _context(request, live, token)
        ctx.update(view=view, state=view.state)
        state = view.state
        if state == CONSENT:
            return render(request, "p_consent.html", **ctx)
        if state == DEMOGRAPHICS:
            return render(request, "p_demographics.html", fields=view.demographics, **ctx)
        if state == DONE:
            return render(request, "p_done.html", **ctx, **end_page_context(request, view))
        if state == CHECK:
            return check_page(request, live, ctx)
        if state == QUESTIONNAIRE:
            assert view.trial is not None
            outcome, status, reason = _trial_outcome(request, view.trial.trial_id)
            ctx.update(trial=view.trial, outcome=OUTCOME_TEXT.get(outcome or "", None))
            return render(request, "p_questionnaire.html", **ctx)
        if state == INSTRUCTIONS:
            with transaction(manager.engine) as db:
                cfg = study_config(get_study(db, view.study_id))
            return render(request, "p_instructions.html", instructions=cfg.instructions, **ctx)
        # practice or trial: the live page
        if view.paused and not live.busy:
            return render(request, "p_wait.html", **ctx)
        manager.preview(live)
        run = live.run if live.busy else None
        if state == TRIAL:
            assert view.trial is not None
            goal = view.trial.goal
            title = f"Trial {view.position + 1} of {view.n_trials}"
            trial_id = view.trial.trial_id
        else:
            plan_goal = run.goal if run is not None else _next_goal(manager, live)
            goal = plan_goal or ""
            title = "Practice"
            trial_id = None
        last = live.run if (live.run and not live.busy and live.run.status == "aborted") else None
        ctx.update(
            title=title,
            goal=goal_prompt(live.task, goal) if goal else None,
            trial_id=trial_id,
            practice=state == PRACTICE,
            practice_left_s=max(0.0, view.practice_remaining_s),
            last_aborted=last.reason if last is not None and not last.is_practice else None,
        )
        return render(request, "p_live.html", **ctx)

    @router.post("/p/{token}/consent", include_in_schema=False)
    def consent(
        request: Request, token: str, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_same_origin(request)
        live = _live(request, token)
        answer = form.get("agree")
        if answer not in ("yes", "no"):
            raise HTTPException(400, "answer 'yes' or 'no' to the consent question")
        try:
            _manager(request).flow.consent(live.session_id, answer == "yes")
        except StateError:
            pass  # a repeated or late click: show wherever the session is
        _manager(request).forget_view(live)
        return redirect(f"/p/{token}")

    @router.post("/p/{token}/demographics", include_in_schema=False)
    def demographics(
        request: Request, token: str, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_same_origin(request)
        live = _live(request, token)
        manager = _manager(request)
        view = manager.view(live, fresh=True)
        names = {f.name for f in view.demographics}
        answers = {k: (v if v.strip() else None) for k, v in form.items() if k in names}
        unknown = sorted(set(form) - names)
        if unknown:
            raise HTTPException(400, f"unexpected form fields {unknown}")
        try:
            manager.flow.submit_demographics(live.session_id, answers)
        except NotAwaitingError:
            pass
        except ValueError as exc:  # AnswerError: show the form again with why
            ctx = _context(request, live, token)
            ctx.update(view=view, state=view.state, fields=view.demographics, error=str(exc))
            ctx["values"] = dict(form)
            return render(request, "p_demographics.html", status_code=400, **ctx)
        manager.forget_view(live)
        return redirect(f"/p/{token}")

    @router.post("/p/{token}/instructions", include_in_schema=False)
    def instructions(request: Request, token: str) -> Response:
        check_same_origin(request)
        live = _live(request, token)
        try:
            _manager(request).flow.acknowledge_instructions(live.session_id)
        except StateError:
            pass
        _manager(request).forget_view(live)
        return redirect(f"/p/{token}")

    @router.post("/p/{token}/answers", include_in_schema=False)
    def answers(
        request: Request, token: str, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_same_origin(request)
        live = _live(request, token)
        manager = _manager(request)
        trial_id = form_id(form, "trial_id")
        items = {k: v for k, v in form.items() if k != "trial_id"}
        try:
            manager.flow.submit_answers(live.session_id, trial_id, items)
        except NotAwaitingError:
            pass  # answered already (a double submit) or moved on: show the current step
        except NotFoundError:
            raise HTTPException(404, "no such trial in this session") from None
        except ValueError as exc:  # AnswerError
            view = manager.view(live, fresh=True)
            if view.state != QUESTIONNAIRE or view.trial is None:
                return redirect(f"/p/{token}")
            outcome, _, _ = _trial_outcome(request, view.trial.trial_id)
            ctx = _context(request, live, token)
            ctx.update(
                view=view,
                state=view.state,
                trial=view.trial,
                outcome=OUTCOME_TEXT.get(outcome or ""),
                error=str(exc),
                values=dict(form),
            )
            return render(request, "p_questionnaire.html", status_code=400, **ctx)
        manager.forget_view(live)
        return redirect(f"/p/{token}")

    @router.get("/p/{token}/api/status", response_model=Status)
    def status(request: Request, token: str) -> dict[str, Any]:
        """The session's step and the trial in flight (countdown, time left, outcome)."""
        live = _live(request, token)
        return _manager(request).status(live)

    @router.post("/p/{token}/api/begin", response_model=Status)
    def begin(request: Request, token: str) -> dict[str, Any]:
        """Start the next trial (practice or main) after the countdown; idempotent while one
        is in flight. With every live slot taken the session joins the queue instead (``queue``
        in the answer) and its trial starts by itself when a slot frees. 409 with the reason
        when the session has no trial to start now."""
        check_same_origin(request)
        live = _live(request, token)
        manager = _manager(request)
        manager.begin(live)
        return manager.status(live)

    return router


def _next_goal(manager: LiveManager, live: LiveSession) -> str | None:
    try:
        return manager.flow.prepare(live.session_id).goal
    except (StateError, NotFoundError):
        return None
