"""The experimenter's pages (``/admin/...``) and JSON API (``/api/admin/...``).

Every route here except the login form needs a valid admin session: pages redirect (303) to
``/admin/login``, everything else gets 401. Every state-changing request also needs the
session's CSRF token (form field ``csrf`` or header ``X-CSRF-Token``): 403 without it.

Pages: the study list; a new study from a form (task and the main options) or pasted TOML;
editing a study with the same form (every field until a participant opens a link, then only
the name: :func:`study.store.update_study`); a study (conditions and whether their copilots can
run, participants and their session state, new participant links — shown once, since only their
hashes are stored —, the trials that ran with a Replay link each, the long-table CSV, the
analysis, pilot bots); a trial replay (:mod:`app.replay`, a viser view with Play / Pause and a
frame slider); live sessions (step, trial, condition, input rate, loop rate, late control
periods, copilot plan latency — newest, p50 / p99 — and stutters; pause / resume, abort the
trial with a reason, end the session).
The live rows of the API also carry the counters ``disco bench web`` reads (accepted input
messages, viewer pose updates, the control loop's tick jitter).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, Header, HTTPException, Query, Request
from fastapi.responses import PlainTextResponse, Response
from pydantic import BaseModel, Field
from sqlalchemy import func, select

from app.auth import AdminSession, NeedLogin
from app.goals import goal_prompt
from app.study_forms import (
    NEW_STUDY_DEFAULTS,
    config_from_form,
    edit_form_values,
    form_context,
)
from app.web import Form, check_same_origin, read_form, redirect, render
from study.db import transaction
from study.errors import StateError, StudyConfigError
from study.models import Condition, Participant, Study, StudySession, Trajectory, Trial
from study.store import add_participant, create_study, get_study, study_config, update_study

MAX_PARTICIPANTS_PER_REQUEST = 200
MAX_BOTS_PER_JOB = 20


# ----------------------------------------------------------------------------- the guard
def _server(request: Request) -> Any:
    return request.app.state.disco


def require_admin(request: Request) -> AdminSession:
    """The request's admin session, else :class:`NeedLogin` (303 for pages, 401 otherwise)."""
    server = _server(request)
    session = server.auth.session(request.cookies.get(server.admin_cookie))
    if session is None:
        page = request.method in ("GET", "HEAD") and request.url.path.startswith("/admin")
        raise NeedLogin(redirect=page, next_path=request.url.path)
    return session


Admin = Annotated[AdminSession, Depends(require_admin)]


def check_csrf(request: Request, admin: AdminSession, form: Form | None = None) -> None:
    """403 unless the request carries this session's CSRF token (and no foreign Origin)."""
    check_same_origin(request)
    token = request.headers.get("x-csrf-token") or (form.get("csrf") if form else None)
    if not _server(request).auth.csrf_ok(admin, token):
        raise HTTPException(403, "missing or wrong CSRF token; reload the page and try again")


# ----------------------------------------------------------------------------- bot jobs
@dataclass
class BotJob:
    """A pilot run of simulated participants in a child process (so it cannot slow trials)."""

    id: int
    study_id: int
    participants: int
    started: float
    process: subprocess.Popen[str] | None = None
    returncode: int | None = None
    output: str = ""
    ended: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "study_id": self.study_id,
            "participants": self.participants,
            "running": self.returncode is None,
            "returncode": self.returncode,
            "seconds": round((self.ended or time.monotonic()) - self.started, 1),
            "output": self.output,
        }


class BotJobs:
    """Start ``python -m study.cli bots`` for a study and keep what it printed."""

    max_running = 2

    def __init__(self, database_url: str) -> None:
        self.database_url = database_url
        self._jobs: list[BotJob] = []
        self._lock = threading.Lock()

    def start(self, study_id: int, participants: int) -> BotJob:
        with self._lock:
            running = sum(j.returncode is None for j in self._jobs)
            if running >= self.max_running:
                raise StateError(f"{running} bot runs are going already; wait for one to finish")
            job = BotJob(len(self._jobs) + 1, study_id, participants, time.monotonic())
            self._jobs.append(job)
        cmd = [
            sys.executable,
            "-m",
            "study.cli",
            "bots",
            "--study",
            str(study_id),
            "--participants",
            str(participants),
            "--db",
            self.database_url,
        ]
        job.process = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            preexec_fn=lambda: os.nice(10),  # below the live trials
        )
        threading.Thread(target=self._watch, args=(job,), daemon=True).start()
        return job

    def _watch(self, job: BotJob) -> None:
        assert job.process is not None
        out, _ = job.process.communicate()
        job.output = (out or "")[-4000:]
        job.returncode = job.process.returncode
        job.ended = time.monotonic()

    def jobs(self, study_id: int | None = None) -> list[BotJob]:
        with self._lock:
            return [j for j in self._jobs if study_id is None or j.study_id == study_id]

    def shutdown(self) -> None:
        for job in self.jobs():
            if job.returncode is None and job.process is not None:
                job.process.terminate()


# ----------------------------------------------------------------------------- queries
def _studies(request: Request) -> list[dict[str, Any]]:
    with transaction(_server(request).engine) as db:
        counts: dict[int, dict[str, int]] = {}
        for study_id, state, n in db.execute(
            select(StudySession.study_id, StudySession.state, func.count()).group_by(
                StudySession.study_id, StudySession.state
            )
        ):
            counts.setdefault(study_id, {})[state] = n
        people = dict(
            db.execute(
                select(Participant.study_id, func.count()).group_by(Participant.study_id)
            ).all()
        )
        out = []
        for s in db.scalars(select(Study).order_by(Study.id)):
            out.append(
                {
                    "id": s.id,
                    "name": s.name,
                    "task": s.task,
                    "created_at": s.created_at.isoformat(timespec="seconds"),
                    "participants": int(people.get(s.id, 0)),
                    "sessions": counts.get(s.id, {}),
                    "conditions": [c.label for c in s.conditions if not c.is_practice],
                }
            )
        return out


def _condition_rows(study: Study) -> list[dict[str, Any]]:
    from study.config import ConditionConfig
    from study.runner import checkpoint_path

    rows = []
    for c in study.conditions:
        cond = ConditionConfig.model_validate(c.params)
        problem = ""
        if cond.copilot != "none":
            path = checkpoint_path(cond, study.task)
            if not path.is_file():
                problem = f"checkpoint {path} is missing: trials of this condition cannot run"
        rows.append(
            {
                "label": c.label,
                "practice": c.is_practice,
                "copilot": c.copilot,
                "gamma": c.gamma,
                "rho": c.rho,
                "beta": c.beta,
                "seeding": c.seeding,
                "problem": problem,
            }
        )
    return rows


MAX_TRIALS_LISTED = 500


def _run_trials(db: Any, study_id: int) -> list[dict[str, Any]]:
    """The study's trials that ran (stored frames: they can be replayed), newest first."""
    q = (
        select(Trial, Participant.code, Condition.label, Trajectory.n_frames)
        .join(StudySession, StudySession.id == Trial.session_id)
        .join(Participant, Participant.id == StudySession.participant_id)
        .join(Condition, Condition.id == Trial.condition_id)
        .join(Trajectory, Trajectory.trial_id == Trial.id)
        .where(StudySession.study_id == study_id)
        .order_by(Trial.id.desc())
        .limit(MAX_TRIALS_LISTED)
    )
    return [
        {
            "id": t.id,
            "participant": code,
            "practice": bool(t.is_practice),
            "position": t.position,
            "condition": label,
            "goal": t.goal,
            "status": t.status,
            "outcome": t.outcome,
            "n_frames": n,
        }
        for t, code, label, n in db.execute(q)
    ]


def _study_detail(request: Request, study_id: int) -> dict[str, Any]:
    with transaction(_server(request).engine) as db:
        study = get_study(db, study_id)
        n_trials = dict(
            db.execute(
                select(Trial.session_id, func.count())
                .join(StudySession, StudySession.id == Trial.session_id)
                .where(StudySession.study_id == study_id, Trial.is_practice.is_(False))
                .group_by(Trial.session_id)
            ).all()
        )
        participants = []
        q = (
            select(Participant, StudySession)
            .outerjoin(StudySession, StudySession.participant_id == Participant.id)
            .where(Participant.study_id == study_id)
            .order_by(Participant.id)
        )
        for p, s in db.execute(q):
            participants.append(
                {
                    "code": p.code,
                    "is_pilot": p.is_pilot,
                    "is_bot": p.is_bot,
                    "session_id": s.id if s else None,
                    "state": s.state if s else "not opened",
                    "position": s.position if s else None,
                    "n_trials": n_trials.get(s.id, 0) if s else None,
                    "paused": bool(s.paused) if s else False,
                    "ended_early": bool(s.ended_early) if s else False,
                }
            )
        return {
            "id": study.id,
            "name": study.name,
            "task": study.task,
            "seed": study.seed,
            "trials": _run_trials(db, study_id),
            "created_at": study.created_at.isoformat(timespec="seconds"),
            "code_version": study.code_version,
            "config": study.config,
            "conditions": _condition_rows(study),
            "participants": participants,
        }


# ----------------------------------------------------------------------------- actions
class SessionAction(BaseModel):
    """An experimenter action on a session (``reason`` is required for abort and end)."""

    reason: str = Field(default="", max_length=500)


ActionName = Literal["pause", "resume", "abort", "end"]


def session_action(request: Request, session_id: int, action: str, reason: str) -> str:
    """Pause / resume / abort the running trial / end the session; returns what happened."""
    server = _server(request)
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


def _copilot_texts(row: dict[str, Any]) -> tuple[str, str]:
    """The live table's copilot cell (latest plan latency, p50 / p99) and stutters cell (this
    trial's stutters and warm-up frames, then the finished trials' total)."""
    run = row.get("run") or {}
    stats = run.get("copilot_stats") or {}
    latest = stats.get("latency_ms")
    if latest is None:
        latency = "–"
    else:
        latency = (
            f"{latest:.1f} ms (p50 {stats['latency_p50_ms']:.1f} · "
            f"p99 {stats['latency_p99_ms']:.1f})"
        )
    total = f"{row.get('stutters_total', 0)} in finished trials"
    if not stats:
        return latency, total
    trial = f"{stats['stutters']} (warm-up {stats['warmup_frames']})"
    return latency, f"{trial} · {total}"


def _loop_text(row: dict[str, Any]) -> str:
    """The live table's loop cell: periods per second, and where the loop runs at what
    scheduling (``10.0 · process, real-time``) — a loop without real-time priority shows it."""
    run = row.get("run")
    if not run:
        return ""
    hz = run.get("loop_hz")
    loop = run.get("loop") or {}
    priority = str(loop.get("priority", ""))
    sched = "real-time" if priority.startswith("SCHED_FIFO") else "normal priority"
    return f"{'–' if hz is None else hz} · {loop.get('where', 'thread')}, {sched}"


def _form_count(form: Form, most: int) -> int:
    """The form's ``n`` (default 1) as a count in 1…``most``; 400 with the reason otherwise."""
    try:
        n = int(form.get("n", "1"))
    except ValueError:
        raise HTTPException(400, "n must be a whole number") from None
    if not 1 <= n <= most:
        raise HTTPException(400, f"n must be 1-{most}")
    return n


def _live_rows(request: Request) -> list[dict[str, Any]]:
    manager = _server(request).manager
    rows = []
    for live in manager.sessions():
        row = manager.snapshot(live)
        run = row.get("run")
        if run and run.get("goal"):
            run["goal_text"] = goal_prompt(live.task, run["goal"]).plain
        rows.append(row)
    with transaction(manager.engine) as db:
        last = dict(
            db.execute(
                select(Trial.session_id, func.sum(Trial.stutters))
                .where(Trial.session_id.in_([r["session_id"] for r in rows] or [-1]))
                .group_by(Trial.session_id)
            ).all()
        )
    for r in rows:
        r["stutters_total"] = int(last.get(r["session_id"]) or 0)
        r["copilot_text"], r["stutters_text"] = _copilot_texts(r)
        r["loop_text"] = _loop_text(r)
    return rows


# ----------------------------------------------------------------------------- routers
def auth_router() -> APIRouter:
    """``/admin/login`` (the only admin route without a session)."""
    router = APIRouter(tags=["admin"], include_in_schema=False)

    def login_cookie(request: Request) -> str:
        return f"disco_login_{_server(request).settings.port}"

    @router.get("/admin/login")
    def login_form(request: Request, next: str = "/admin") -> Response:
        import secrets

        token = secrets.token_urlsafe(24)
        response = render(request, "admin_login.html", csrf=token, next=_safe_next(next))
        response.set_cookie(
            login_cookie(request),
            token,
            httponly=True,
            samesite="strict",
            secure=request.url.scheme == "https",
            path="/admin",
            max_age=3600,
        )
        return response

    @router.post("/admin/login")
    def login(request: Request, form: Annotated[Form, Depends(read_form)]) -> Response:
        import secrets

        check_same_origin(request)
        server = _server(request)
        expected = request.cookies.get(login_cookie(request), "")
        given = form.get("csrf", "")
        if not expected or not given or not secrets.compare_digest(expected, given):
            raise HTTPException(403, "the login form expired; reload it and try again")
        client = request.client.host if request.client else "?"
        if server.auth.throttled(client):
            raise HTTPException(429, "too many failed logins; wait a minute")
        session = server.auth.login(client, form.get("password", ""))
        nxt = _safe_next(form.get("next", "/admin"))
        if session is None:
            return render(
                request,
                "admin_login.html",
                status_code=401,
                csrf=expected,
                next=nxt,
                error="wrong password",
            )
        response = redirect(nxt)
        response.set_cookie(
            server.admin_cookie,
            session.id,
            httponly=True,
            samesite="strict",
            secure=request.url.scheme == "https",
            path="/",
        )
        response.delete_cookie(login_cookie(request), path="/admin")
        return response

    return router


def _safe_next(path: str) -> str:
    """Only our own admin pages are redirect targets after login."""
    if path.startswith("/admin") and not path.startswith("//") and "\\" not in path:
        return path if path != "/admin/login" else "/admin"
    return "/admin"


def admin_router() -> APIRouter:
    """The admin pages (every one needs a session)."""
    router = APIRouter(
        prefix="/admin",
        tags=["admin"],
        include_in_schema=False,
        dependencies=[Depends(require_admin)],
    )

    @router.post("/logout")
    def logout(
        request: Request, admin: Admin, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        server = _server(request)
        server.auth.logout(admin.id)
        response = redirect("/admin/login")
        response.delete_cookie(server.admin_cookie, path="/")
        return response

    @router.get("")
    def home(request: Request, admin: Admin) -> Response:
        return render(
            request,
            "admin_studies.html",
            admin=admin,
            studies=_studies(request),
            live=len(_server(request).manager.sessions()),
        )

    @router.get("/studies/new")
    def new_study(request: Request, admin: Admin) -> Response:
        return _new_study_page(request, admin, dict(NEW_STUDY_DEFAULTS))

    def _new_study_page(
        request: Request,
        admin: AdminSession,
        values: dict[str, str],
        error: str = "",
        status_code: int | None = None,
        **edit: Any,
    ) -> Response:
        return render(
            request,
            "admin_study_new.html",
            status_code=status_code or (400 if error else 200),
            admin=admin,
            values=values,
            **form_context(),
            error=error,
            **edit,
        )

    def _edit_page(
        request: Request,
        admin: AdminSession,
        study_id: int,
        values: dict[str, str] | None = None,
        error: str = "",
        status_code: int | None = None,
    ) -> Response:
        with transaction(_server(request).engine) as db:
            study = get_study(db, study_id)
            stored = study_config(study)
            sessions = int(
                db.scalar(select(func.count()).where(StudySession.study_id == study_id)) or 0
            )
        needs_toml = False
        if values is None:
            values, needs_toml = edit_form_values(stored)
        return _new_study_page(
            request,
            admin,
            values,
            error=error,
            status_code=status_code,
            study_id=study_id,
            sessions=sessions,
            needs_toml=needs_toml,
        )

    @router.get("/studies/{study_id}/edit")
    def edit_study_form(request: Request, admin: Admin, study_id: int) -> Response:
        return _edit_page(request, admin, study_id)

    @router.post("/studies/{study_id}/edit")
    def edit_study(
        request: Request, admin: Admin, study_id: int, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        try:
            cfg = config_from_form(form)
            update_study(_server(request).engine, study_id, cfg)
        except (StudyConfigError, StateError) as exc:
            values = {**{k: "" for k in ("c_none", "c_sb", "c_disco")}, **dict(form)}
            code = 409 if isinstance(exc, StateError) else 400
            return _edit_page(request, admin, study_id, values, str(exc), status_code=code)
        return redirect(f"/admin/studies/{study_id}")

    @router.post("/studies")
    def create(
        request: Request, admin: Admin, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        try:
            cfg = config_from_form(form)
            study_id = create_study(_server(request).engine, cfg)
        except StudyConfigError as exc:
            values = {**{k: "" for k in ("c_none", "c_sb", "c_disco")}, **dict(form)}
            return _new_study_page(request, admin, values, error=str(exc))
        return redirect(f"/admin/studies/{study_id}")

    @router.get("/studies/{study_id}")
    def study(request: Request, admin: Admin, study_id: int) -> Response:
        detail = _study_detail(request, study_id)
        jobs = [j.as_dict() for j in _server(request).jobs.jobs(study_id)]
        return render(
            request,
            "admin_study.html",
            admin=admin,
            s=detail,
            jobs=jobs,
            config_json=json.dumps(detail["config"], indent=2),
        )

    @router.get("/studies/{study_id}/trials/{trial_id}/replay")
    def replay_page(request: Request, admin: Admin, study_id: int, trial_id: int) -> Response:
        server = _server(request)
        replay = server.replays.open(trial_id, study_id)
        return render(
            request,
            "admin_replay.html",
            admin=admin,
            r=replay.data.summary,
            token=replay.token,
            view_url=server.view_url(request, replay.token),
        )

    @router.post("/studies/{study_id}/participants")
    def participants(
        request: Request, admin: Admin, study_id: int, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        server = _server(request)
        n = _form_count(form, MAX_PARTICIPANTS_PER_REQUEST)
        code = form.get("code", "").strip() or None
        if code is not None and n != 1:
            raise HTTPException(400, "a code can be given for one participant at a time")
        pilot = bool(form.get("pilot"))
        with transaction(server.engine) as db:
            get_study(db, study_id)
        creds = [
            add_participant(server.engine, study_id, code=code, is_pilot=pilot) for _ in range(n)
        ]
        base = f"{request.url.scheme}://{request.headers.get('host', '')}"
        links = [{"code": c.code, "url": f"{base}/p/{c.token}", "pilot": pilot} for c in creds]
        return render(request, "admin_links.html", admin=admin, study_id=study_id, links=links)

    @router.get("/studies/{study_id}/export.csv")
    def export_csv(
        request: Request,
        admin: Admin,
        study_id: int,
        include_pilot: bool = False,
        include_practice: bool = False,
    ) -> Response:
        from study.export import long_table

        frame = long_table(_server(request).engine, study_id, include_pilot, include_practice)
        name = f"study{study_id}-trials{'-with-pilots' if include_pilot else ''}.csv"
        return Response(
            frame.to_csv(index=False),
            media_type="text/csv; charset=utf-8",
            headers={"content-disposition": f'attachment; filename="{name}"'},
        )

    @router.get("/studies/{study_id}/analysis")
    def analysis_page(
        request: Request,
        admin: Admin,
        study_id: int,
        include_pilot: bool = False,
        format: Literal["md", "latex", "json", "csv"] = "md",
        download: bool = False,
    ) -> Response:
        from analysis import AnalysisConfig, AnalysisError, analyze_frame
        from analysis.outputs import render as render_result
        from study.export import long_table

        frame = long_table(_server(request).engine, study_id, include_pilot=True)
        error, text = "", ""
        try:
            result = analyze_frame(frame, AnalysisConfig(include_pilot=include_pilot))
            text = render_result(result, format)
        except AnalysisError as exc:
            error = str(exc)
        if download and not error:
            ext = {"md": "md", "latex": "tex", "json": "json", "csv": "csv"}[format]
            return PlainTextResponse(
                text,
                headers={
                    "content-disposition": f'attachment; filename="study{study_id}-analysis.{ext}"'
                },
            )
        return render(
            request,
            "admin_analysis.html",
            admin=admin,
            study_id=study_id,
            text=text,
            error=error,
            include_pilot=include_pilot,
            format=format,
            rows=len(frame),
        )

    @router.post("/studies/{study_id}/bots")
    def bots(
        request: Request, admin: Admin, study_id: int, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        server = _server(request)
        n = _form_count(form, MAX_BOTS_PER_JOB)
        with transaction(server.engine) as db:
            get_study(db, study_id)
        server.jobs.start(study_id, n)
        return redirect(f"/admin/studies/{study_id}#bots")

    @router.get("/live")
    def live(request: Request, admin: Admin) -> Response:
        return render(request, "admin_live.html", admin=admin, rows=_live_rows(request))

    @router.post("/sessions/{session_id}/{action}")
    def act(
        request: Request,
        admin: Admin,
        session_id: int,
        action: ActionName,
        form: Annotated[Form, Depends(read_form)],
    ) -> Response:
        check_csrf(request, admin, form)
        session_action(request, session_id, action, form.get("reason", ""))
        back = form.get("back", "/admin/live")
        return redirect(_safe_next(back))

    return router


def admin_api_router() -> APIRouter:
    """The admin JSON API (in the OpenAPI schema; every route needs a session)."""
    router = APIRouter(prefix="/api/admin", tags=["admin"], dependencies=[Depends(require_admin)])

    @router.get("/studies")
    def api_studies(request: Request) -> list[dict[str, Any]]:
        """Every study with its participant and session counts."""
        return _studies(request)

    @router.get("/studies/{study_id}")
    def api_study(request: Request, study_id: int) -> dict[str, Any]:
        """One study: config, conditions (and whether their copilots can run), participants,
        the trials that ran (newest first, at most 500; each can be replayed)."""
        return _study_detail(request, study_id)

    @router.get("/live")
    def api_live(request: Request) -> list[dict[str, Any]]:
        """Live sessions: step, trial in flight, condition, input rate and count, viewer pose
        updates, loop rate, tick jitter (``run.ticks``), copilot plan latency, stutters and
        warm-up frames (``run.copilot_stats``), stutters of finished trials."""
        return _live_rows(request)

    @router.get("/trials/{trial_id}/replay")
    def api_replay(request: Request, trial_id: int) -> dict[str, Any]:
        """Open (or reuse) the replay of a stored trial: its viewer path and facts (frames,
        whether the re-simulation matches the stored observations)."""
        server = _server(request)
        replay = server.replays.open(trial_id)
        return {
            **replay.data.summary,
            "token": replay.token,
            "view_path": f"/view/{replay.token}/",
            "view_url": server.view_url(request, replay.token),
        }

    @router.get("/jobs")
    def api_jobs(request: Request, study: Annotated[int | None, Query()] = None) -> list[dict]:
        """Pilot bot runs started from the admin page."""
        return [j.as_dict() for j in _server(request).jobs.jobs(study)]

    @router.post("/sessions/{session_id}/{action}")
    def api_act(
        request: Request,
        admin: Admin,
        session_id: int,
        action: ActionName,
        body: Annotated[SessionAction, Body()] = SessionAction(),
        x_csrf_token: Annotated[str | None, Header()] = None,
    ) -> dict[str, str]:
        """Pause / resume / abort the running trial (reason) / end the session (reason)."""
        check_csrf(request, admin)
        return {"result": session_action(request, session_id, action, body.reason)}

    return router
