"""The demonstration pages: the sets (``/admin/demos``), a new set, one set's page (progress
per goal, demonstrator links, every episode with replay / keep / discard / delete) and its
exports (``.npz``, LeRobotDataset v3 as a ``.zip``)."""

from __future__ import annotations

import io
import tempfile
import zipfile
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import Response

from app.admin.deps import Admin, check_csrf, server_of
from app.web import Form, RowId, public_base, read_form, redirect, render
from sim.tasks import TASK_NAMES, task_spec
from study.demo_sets import (
    DemoSetError,
    add_demonstrator,
    create_demo_set,
    delete_episode,
    delete_set,
    list_demonstrators,
    list_episodes,
    list_sets,
    set_episode_status,
    set_info,
    set_to_demos,
)

NEW_SET_DEFAULTS = {"task": "block-choice", "episodes_per_goal": "10", "noise": "0", "seed": "0"}


def _number(form: Form, name: str, cast: type, default: Any = None) -> Any:
    raw = (form.get(name) or "").strip()
    if not raw:
        if default is None:
            raise HTTPException(400, f"{name.replace('_', ' ')} is required")
        return default
    try:
        return cast(raw)
    except ValueError:
        raise HTTPException(
            400, f"{name.replace('_', ' ')} must be a number, got {raw!r}"
        ) from None


def demos_router() -> APIRouter:
    """The demo set pages (``/admin/demos/...``; the guard is the including router's)."""
    router = APIRouter(prefix="/admin/demos")

    def page(
        request: Request, admin: Any, values: dict, error: str = "", code: int = 200
    ) -> Response:
        return render(
            request,
            "admin_demos.html",
            status_code=code,
            admin=admin,
            sets=[s.as_dict() for s in list_sets(server_of(request).engine)],
            tasks=TASK_NAMES,
            limits={t: task_spec(t).time_limit_s for t in TASK_NAMES},
            values=values,
            error=error,
        )

    @router.get("")
    def sets(request: Request, admin: Admin) -> Response:
        return page(request, admin, dict(NEW_SET_DEFAULTS))

    @router.post("")
    def create(
        request: Request, admin: Admin, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        task = form.get("task", "")
        try:
            if task not in TASK_NAMES:
                raise DemoSetError(f"unknown task {task!r}")
            limit = _number(form, "time_limit_s", float, default=task_spec(task).time_limit_s)
            set_id = create_demo_set(
                server_of(request).engine,
                name=form.get("name", ""),
                task=task,
                episodes_per_goal=_number(form, "episodes_per_goal", int),
                time_limit_s=limit,
                noise=_number(form, "noise", float, default=0.0),
                seed=_number(form, "seed", int, default=0),
            )
        except (DemoSetError, HTTPException) as exc:
            text = exc.detail if isinstance(exc, HTTPException) else str(exc)
            return page(request, admin, dict(form), error=str(text), code=400)
        return redirect(f"/admin/demos/{set_id}")

    @router.get("/{set_id}")
    def one(request: Request, admin: Admin, set_id: RowId) -> Response:
        engine = server_of(request).engine
        info = set_info(engine, set_id)
        live = [s for s in server_of(request).demos.snapshot() if s["set_id"] == set_id]
        return render(
            request,
            "admin_demo_set.html",
            admin=admin,
            s=info.as_dict(),
            demonstrators=list_demonstrators(engine, set_id),
            episodes=[e.as_dict() for e in list_episodes(engine, set_id)],
            live=live,
        )

    @router.post("/{set_id}/demonstrators")
    def new_link(
        request: Request, admin: Admin, set_id: RowId, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        code = (form.get("code") or "").strip() or None
        link = add_demonstrator(server_of(request).engine, set_id, code)
        base = public_base(request)
        info = set_info(server_of(request).engine, set_id)
        return render(
            request,
            "admin_demo_link.html",
            admin=admin,
            s=info.as_dict(),
            code=link.code,
            url=f"{base}/d/{link.token}",
        )

    @router.post("/{set_id}/episodes/{episode_id}")
    def episode_action(
        request: Request,
        admin: Admin,
        set_id: RowId,
        episode_id: RowId,
        form: Annotated[Form, Depends(read_form)],
    ) -> Response:
        check_csrf(request, admin, form)
        engine = server_of(request).engine
        action = form.get("action", "")
        if action in ("kept", "discarded"):
            set_episode_status(engine, episode_id, action, set_id=set_id)
        elif action == "delete":
            delete_episode(engine, episode_id, set_id=set_id)
        else:
            raise HTTPException(400, "action must be kept, discarded or delete")
        return redirect(f"/admin/demos/{set_id}#episodes")

    @router.get("/{set_id}/episodes/{episode_id}/replay")
    def replay(request: Request, admin: Admin, set_id: RowId, episode_id: RowId) -> Response:
        server = server_of(request)
        r = server.replays.open(episode_id, set_id, kind="demo")
        return render(
            request,
            "admin_replay.html",
            admin=admin,
            r=r.data.summary,
            token=r.token,
            view_url=server.view_url(request, r.token),
        )

    @router.post("/{set_id}/delete")
    def remove(
        request: Request, admin: Admin, set_id: RowId, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        if form.get("confirm") != set_info(server_of(request).engine, set_id).name:
            raise HTTPException(400, "type the set's name to delete it")
        delete_set(server_of(request).engine, set_id)
        return redirect("/admin/demos")

    @router.get("/{set_id}/export.npz")
    def export_npz(request: Request, admin: Admin, set_id: RowId) -> Response:
        demos = set_to_demos(server_of(request).engine, set_id)
        with tempfile.TemporaryDirectory() as tmp:
            path = demos.save(Path(tmp) / "demos.npz")
            data = path.read_bytes()
        name = f"demo-set-{set_id}.npz"
        return Response(
            data,
            media_type="application/octet-stream",
            headers={"content-disposition": f'attachment; filename="{name}"'},
        )

    @router.get("/{set_id}/export-lerobot.zip")
    def export_lerobot(request: Request, admin: Admin, set_id: RowId) -> Response:
        from sim.lerobot import write_lerobot

        demos = set_to_demos(server_of(request).engine, set_id)
        buf = io.BytesIO()
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp) / f"demo-set-{set_id}"
            write_lerobot(demos, root)
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
                for f in sorted(root.rglob("*")):
                    if f.is_file():
                        zf.write(f, f.relative_to(root.parent).as_posix())
        return Response(
            buf.getvalue(),
            media_type="application/zip",
            headers={
                "content-disposition": f'attachment; filename="demo-set-{set_id}-lerobot.zip"'
            },
        )

    return router
