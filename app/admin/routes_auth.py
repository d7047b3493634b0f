"""Logging in and out: ``/admin/login`` (the only admin route without a session; its form
carries a one-off token in a cookie) and ``/admin/logout``."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import Response

from app.admin.deps import Admin, check_csrf, safe_next, server_of
from app.auth import LoginRefused
from app.web import Form, check_same_origin, read_form, redirect, render


def auth_router() -> APIRouter:
    """``/admin/login`` (the only admin route without a session)."""
    router = APIRouter(tags=["admin"], include_in_schema=False)

    def login_cookie(request: Request) -> str:
        return f"disco_login_{server_of(request).settings.port}"

    @router.get("/admin/login")
    def login_form(request: Request, next: str = "/admin") -> Response:
        token = secrets.token_urlsafe(24)
        response = render(request, "admin_login.html", csrf=token, next=safe_next(next))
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
    async def login(request: Request, form: Annotated[Form, Depends(read_form)]) -> Response:
        # async: the password is checked on the auth's own pool (app.auth), so a burst of
        # logins holds none of the threads that serve the participants' routes
        check_same_origin(request)
        server = server_of(request)
        expected = request.cookies.get(login_cookie(request), "")
        given = form.get("csrf", "")
        if not expected or not given or not secrets.compare_digest(expected, given):
            raise HTTPException(403, "the login form expired; reload it and try again")
        client = request.client.host if request.client else "?"
        try:
            session = await server.auth.login(client, form.get("password", ""))
        except LoginRefused as exc:
            raise HTTPException(429, str(exc)) from None
        nxt = safe_next(form.get("next", "/admin"))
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


def logout_router() -> APIRouter:
    """``/admin/logout`` (the guard is the including router's)."""
    router = APIRouter(prefix="/admin")

    @router.post("/logout")
    def logout(
        request: Request, admin: Admin, form: Annotated[Form, Depends(read_form)]
    ) -> Response:
        check_csrf(request, admin, form)
        server = server_of(request)
        server.auth.logout(admin.id)
        response = redirect("/admin/login")
        response.delete_cookie(server.admin_cookie, path="/")
        return response

    return router
