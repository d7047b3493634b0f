"""Small helpers the page routes share: form bodies, the origin check, templates."""

from __future__ import annotations

from typing import Annotated, Any
from urllib.parse import parse_qsl, urlsplit

from fastapi import HTTPException, Request
from fastapi.responses import Response
from pydantic import Field, TypeAdapter, ValidationError
from starlette.requests import HTTPConnection

from app.http_limits import MAX_BODY_BYTES, body_too_large
from study.models import MAX_ID

RowId = Annotated[int, Field(ge=1, le=MAX_ID)]
"""A database id taken from a request: every ``{..._id}`` path parameter, id query parameter
and id form field is one, so an id the database cannot hold is a 422 (400 for a form field)
with the reason instead of a driver error."""

_ROW_ID = TypeAdapter(RowId)


class Form(dict[str, str]):
    """A urlencoded form: the last value of each name (``all`` keeps every value)."""

    def __init__(self, pairs: list[tuple[str, str]]) -> None:
        super().__init__(pairs)
        self.pairs = pairs

    def all(self, name: str) -> list[str]:
        """Every value submitted under ``name``."""
        return [v for k, v in self.pairs if k == name]


def form_id(form: Form, name: str) -> int:
    """The form field ``name`` as a :data:`RowId`; 400 naming the field otherwise."""
    try:
        return _ROW_ID.validate_python(int(form.get(name, "")))
    except (ValueError, ValidationError):
        raise HTTPException(400, f"{name} must be a whole number from 1 to {MAX_ID}") from None


async def read_form(request: Request) -> Form:
    """The request's ``application/x-www-form-urlencoded`` body (a FastAPI dependency).

    415 for another content type, 413 over :data:`~app.http_limits.MAX_BODY_BYTES` (the app's
    :class:`~app.http_limits.BodyLimit` refuses it first; this keeps a router that is mounted
    without it bounded too), 400 when it does not decode.
    """
    ctype = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if ctype != "application/x-www-form-urlencoded":
        raise HTTPException(415, "expected a form (application/x-www-form-urlencoded)")
    declared = request.headers.get("content-length")
    if declared is not None and (not declared.isdigit() or int(declared) > MAX_BODY_BYTES):
        raise HTTPException(413, body_too_large())
    body = bytearray()
    async for chunk in request.stream():
        body.extend(chunk)
        if len(body) > MAX_BODY_BYTES:
            raise HTTPException(413, body_too_large())
    try:
        text = body.decode("utf-8")
        pairs = parse_qsl(text, keep_blank_values=True, strict_parsing=False, max_num_fields=500)
    except (UnicodeDecodeError, ValueError):
        raise HTTPException(400, "the form could not be decoded") from None
    if any("\x00" in k or "\x00" in v for k, v in pairs):
        raise HTTPException(400, "the form holds a NUL character")
    return Form(pairs)


def check_same_origin(request: Request) -> None:
    """Refuse (403) a state-changing request whose ``Origin`` is another site's."""
    origin = request.headers.get("origin")
    if origin is None:
        return
    if origin == "null":
        raise HTTPException(403, "requests from an opaque origin are refused")
    try:
        netloc = urlsplit(origin).netloc
    except ValueError:
        raise HTTPException(403, "bad Origin header") from None
    if netloc != request.headers.get("host", ""):
        raise HTTPException(403, "cross-origin request refused")


def public_scheme(conn: HTTPConnection) -> str:
    """``https`` or ``http``: how the browser reached this request or websocket — TLS on this
    server (``disco serve --tls ...``), or a trusted reverse proxy's ``X-Forwarded-Proto``
    (``--forwarded-allow-ips``). Every absolute link the pages build follows it."""
    return "https" if conn.url.scheme in ("https", "wss") else "http"


def public_base(request: Request) -> str:
    """``scheme://host[:port]`` of this request as the browser sent it: the prefix of the
    absolute links the admin pages show (participant and demonstrator links)."""
    return f"{public_scheme(request)}://{request.headers.get('host', '')}"


def render(request: Request, name: str, status_code: int = 200, **context: Any) -> Response:
    """Render template ``name`` with ``context``."""
    server = request.app.state.disco
    return server.templates.TemplateResponse(request, name, context, status_code=status_code)


def redirect(url: str) -> Response:
    """A 303 (after a POST: the browser GETs ``url``)."""
    return Response(status_code=303, headers={"location": url})
