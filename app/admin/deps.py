"""What every admin route depends on: the shared server, the admin session, the CSRF check."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request

from app.auth import AdminSession, NeedLogin
from app.web import Form, check_same_origin


def server_of(request: Request) -> Any:
    """The :class:`~app.server.DiscoServer` the routes share."""
    return request.app.state.disco


def require_admin(request: Request) -> AdminSession:
    """The request's admin session, else :class:`NeedLogin` (303 for pages, 401 otherwise)."""
    server = server_of(request)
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
    if not server_of(request).auth.csrf_ok(admin, token):
        raise HTTPException(403, "missing or wrong CSRF token; reload the page and try again")


def safe_next(path: str) -> str:
    """Only our own admin pages are redirect targets (after login, after a session action)."""
    if path.startswith("/admin") and not path.startswith("//") and "\\" not in path:
        return path if path != "/admin/login" else "/admin"
    return "/admin"
