"""The study pages: the list, a new study (form or TOML), editing one, a study's page, its
participant links, trial replays, the long-table CSV, the analysis and pilot bot runs."""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import PlainTextResponse, Response

from app.admin.deps import Admin, check_csrf, server_of
from app.admin.queries import check_study, studies_overview, study_detail, study_for_edit
from app.auth import AdminSession
from app.study_forms import NEW_STUDY_DEFAULTS, config_from_form, edit_form_values, form_context
from app.web import Form, RowId, public_base, read_form, redirect, render
from study.errors import StateError, StudyConfigError
from study.registry import engine_checkpoint_roots, list_checkpoints
from study.store import add_participant, create_study, update_study

MAX_PARTICIPANTS_PER_REQUEST = 200
MAX_BOTS_PER_JOB = 20


def studies_router() -> APIRouter:
    """The study pages (``/admin``, ``/admin/studies/...``; the guard is the including router's)."""
    router = APIRouter(prefix="/admin")

    @router.get("")
    def home(request: Request, admin: Admin) -> Response:
        return render(
            request,
            "admin_studies.html",
            admin=admin,
            studies=studies_overview(server_of(request).engine),
            live=len(server_of(request).manager.sessions()),
        )

    @router.get("/studies/new")
    def new_study(request: Request, admin: Admin) -> Response:
        return _new_study_page(request, admin, dict(NEW_STUDY_DEFAULTS))

    @router.get("/studies/{study_id}/edit")
    def edit_study_form(request: Request, admin: Admin, study_id: RowId) -> Response:
        return _edit_page(request, admin, study_id)

    @router.post("/studies/{study_id}/edit")
    def edit_study(
        request: Request, admin: Admin, study_id: RowId, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        try:
            cfg = config_from_form(form)
            update_study(server_of(request).engine, study_id, cfg)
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
            study_id = create_study(server_of(request).engine, cfg)
        except StudyConfigError as exc:
            values = {**{k: "" for k in ("c_none", "c_sb", "c_disco")}, **dict(form)}
            return _new_study_page(request, admin, values, error=str(exc))
        return redirect(f"/admin/studies/{study_id}")

    @router.get("/studies/{study_id}")
    def study(request: Request, admin: Admin, study_id: RowId) -> Response:
        detail = study_detail(server_of(request).engine, study_id)
        jobs = [j.as_dict() for j in server_of(request).jobs.jobs(study_id)]
        open_link = None
        if detail["open_slug"]:  # the address participants reach this server by (TLS or not)
            open_link = f"{public_base(request)}/s/{detail['open_slug']}"
        return render(
            request,
            "admin_study.html",
            admin=admin,
            s=detail,
            jobs=jobs,
            open_link=open_link,
            config_json=json.dumps(detail["config"], indent=2),
        )

    @router.get("/studies/{study_id}/trials/{trial_id}/replay")
    def replay_page(request: Request, admin: Admin, study_id: RowId, trial_id: RowId) -> Response:
        server = server_of(request)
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
        request: Request, admin: Admin, study_id: RowId, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        server = server_of(request)
        n = _form_count(form, MAX_PARTICIPANTS_PER_REQUEST)
        code = form.get("code", "").strip() or None
        if code is not None and n != 1:
            raise HTTPException(400, "a code can be given for one participant at a time")
        pilot = bool(form.get("pilot"))
        check_study(server.engine, study_id)
        creds = [
            add_participant(server.engine, study_id, code=code, is_pilot=pilot) for _ in range(n)
        ]
        base = public_base(request)
        links = [{"code": c.code, "url": f"{base}/p/{c.token}", "pilot": pilot} for c in creds]
        return render(request, "admin_links.html", admin=admin, study_id=study_id, links=links)

    @router.get("/studies/{study_id}/export.csv")
    def export_csv(
        request: Request,
        admin: Admin,
        study_id: RowId,
        include_pilot: bool = False,
        include_practice: bool = False,
    ) -> Response:
        from analysis.csvsafe import safe_frame
        from study.export import long_table

        frame = long_table(server_of(request).engine, study_id, include_pilot, include_practice)
        name = f"study{study_id}-trials{'-with-pilots' if include_pilot else ''}.csv"
        return Response(
            safe_frame(frame).to_csv(index=False),
            media_type="text/csv; charset=utf-8",
            headers={"content-disposition": f'attachment; filename="{name}"'},
        )

    @router.get("/studies/{study_id}/analysis")
    def analysis_page(
        request: Request,
        admin: Admin,
        study_id: RowId,
        include_pilot: bool = False,
        format: Literal["md", "latex", "json", "csv"] = "md",
        download: bool = False,
    ) -> Response:
        from analysis import AnalysisConfig, AnalysisError, analyze_frame
        from analysis.outputs import render as render_result
        from study.export import long_table

        frame = long_table(server_of(request).engine, study_id, include_pilot=True)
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
        request: Request, admin: Admin, study_id: RowId, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        server = server_of(request)
        n = _form_count(form, MAX_BOTS_PER_JOB)
        check_study(server.engine, study_id)
        server.jobs.start(study_id, n)
        return redirect(f"/admin/studies/{study_id}#bots")

    return router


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
        **form_context(list_checkpoints(server_of(request).engine)),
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
    engine = server_of(request).engine
    stored, sessions = study_for_edit(engine, study_id)
    needs_toml = False
    if values is None:
        registered = list_checkpoints(engine)
        values, needs_toml = edit_form_values(stored, registered, engine_checkpoint_roots(engine))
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


def _form_count(form: Form, most: int) -> int:
    """The form's ``n`` (default 1) as a count in 1…``most``; 400 with the reason otherwise."""
    try:
        n = int(form.get("n", "1"))
    except ValueError:
        raise HTTPException(400, "n must be a whole number") from None
    if not 1 <= n <= most:
        raise HTTPException(400, f"n must be 1-{most}")
    return n
