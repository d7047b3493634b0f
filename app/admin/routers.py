"""The three routers the app includes: the login (no session), the admin pages (``/admin``,
out of the OpenAPI schema) and the admin JSON API (``/api/admin``). The pages' router puts
every route of its parts behind :func:`~app.admin.deps.require_admin`, in one place."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from app.admin.deps import require_admin
from app.admin.routes_api import admin_api_router
from app.admin.routes_auth import auth_router, logout_router
from app.admin.routes_checkpoints import checkpoints_router
from app.admin.routes_demos import demos_router
from app.admin.routes_live import live_router
from app.admin.routes_studies import studies_router
from app.admin.routes_training import training_router

__all__ = ["admin_api_router", "admin_router", "auth_router"]


def admin_router() -> APIRouter:
    """The admin pages (every one needs a session)."""
    router = APIRouter(
        tags=["admin"], include_in_schema=False, dependencies=[Depends(require_admin)]
    )
    router.include_router(logout_router())
    router.include_router(studies_router())
    router.include_router(live_router())
    router.include_router(demos_router())
    router.include_router(checkpoints_router())
    router.include_router(training_router())
    return router
