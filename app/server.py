"""The study web app: one FastAPI application served by one uvicorn process on two ports.

* the **page origin** (``--port``, default 8000): participant pages ``/p/{token}``, their JSON
  API ``/p/{token}/api/...``, the input websocket ``/input/{token}``, the admin pages
  ``/admin/...`` and the admin JSON API ``/api/admin/...`` (OpenAPI at ``/api/openapi.json``);
* the **view origin** (``--view-port``, default port + 1): only the proxied viser client
  ``/view/{token}/`` and its websocket. The participant page embeds it from there so Chromium
  renders the 3-D view in its own process and it cannot starve the page's input loop (see
  :mod:`app.proxy`). ``--view-port 0`` serves the view from the page origin instead.

:func:`build_server` opens (and upgrades) the database, registers the server's lease (renewed
while the app runs; see :mod:`study.session.owners`: several servers may share one database),
records trials a crashed process left ``running`` as aborted (they are re-run), registers the
shipped checkpoints (:mod:`study.registry`), resolves the admin password and sets up the
supervisor of the training jobs (:mod:`study.job_supervisor`: queued jobs run one at a time in a
low-priority process, paused while a trial is live);
:func:`create_demo_studies` makes one demo study per task on a first start; :func:`serve` binds
both ports and runs until interrupted, stopping live trials cleanly (recorded as aborted), with
the limits of :mod:`app.http_limits` (body size, request-head and keep-alive timeouts, trusted
proxies) set by :func:`uvicorn_config`.
"""

from __future__ import annotations

import logging
import re
import socket
import threading
from collections.abc import Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from sqlalchemy import Engine, func, select
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.admission import DROP_AFTER_S, IDLE_RELEASE_S, Admission
from app.auth import AdminAuth, NeedLogin, PasswordSetup, admin_file_for, setup_password
from app.http_limits import (
    HEAD_TIMEOUT_S,
    KEEP_ALIVE_S,
    MAX_HEAD_BYTES,
    BodyLimit,
    head_timeout_protocol,
    parse_forwarded_allow_ips,
)
from app.input.websocket import input_router
from app.live import LiveManager
from app.proxy import viser_proxy_router
from app.tls import TlsError, TlsFiles, check_pair, ensure_self_signed, local_names, trust_hint
from app.web import public_scheme
from core.settings import tls_dir_for
from policies.realtime import freeze_heap, shorten_switch_interval
from study.db import database_url, transaction
from study.errors import (
    AnswerError,
    NotAwaitingError,
    NotFoundError,
    StateError,
    StudyConfigError,
    StudyError,
    StudyFullError,
    WithdrawnError,
)
from study.models import Study
from study.session.flow import Flow, server_start
from study.training_jobs import jobs_dir_for
from study.trial_process import REALTIME_PRIORITY
from study.trial_process import available as trial_process_available

log = logging.getLogger(__name__)

APP_DIR = Path(__file__).resolve().parent
TEMPLATES_DIR = APP_DIR / "templates"
STATIC_DIR = APP_DIR / "static"
_HOSTNAME = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]{1,253})$")


class ServeError(ValueError):
    """A server that cannot start (a port in use, a bad option): one line for the CLI."""


@dataclass
class ServerSettings:
    """How to run the app (the CLI's options; tests pass their own)."""

    host: str = "127.0.0.1"
    port: int = 8000
    view_port: int | None = None  # None: port + 1; 0: the viewer on the page origin
    database_url: str | None = None
    admin_password: str | None = None  # None: $DISCO_ADMIN_PASSWORD, the stored hash, or new
    admin_file: Path | None = None
    countdown_s: float = 3.0
    input_grace_s: float = 3.0
    demo_studies: bool = True
    loop_process: bool = True  # each trial's control loop in its own process (study.trial_process)
    loop_priority: int = REALTIME_PRIORITY  # its SCHED_FIFO priority where allowed (0: normal)
    forwarded_allow_ips: str | None = None  # proxies whose X-Forwarded-* count (None: none)
    head_timeout_s: float = HEAD_TIMEOUT_S  # to send a request head before the server closes
    max_live: int | None = None  # live slots (app.admission); None: app.capacity's; 0: no limit
    slot_idle_s: float = IDLE_RELEASE_S  # a holder with no trial this long gives way to a waiter
    queue_drop_s: float = DROP_AFTER_S  # a waiter not seen this long leaves the queue
    training_jobs: bool = True  # run queued training jobs here (study.job_supervisor)
    training_pause: bool = True  # a job pauses while a trial is live (False: runs at idle prio)
    jobs_dir: Path | None = None  # their files (None: study.training_jobs.jobs_dir_for)
    tls_cert: Path | None = None  # --tls-cert: the certificate (chain) every port presents
    tls_key: Path | None = None  # --tls-key: its key
    tls_self_signed: bool = False  # --tls self-signed: a local CA and a certificate (app.tls)
    tls_regenerate: bool = False  # --tls-regenerate: a new server certificate, the same CA
    tls_dir: Path | None = None  # the self-signed files (None: core.settings.tls_dir_for)
    public_view_port: int | None = None  # the view origin's port in browsers (a reverse proxy's)

    @property
    def browser_view_port(self) -> int | None:
        """The view origin's port as browsers reach it: ``--public-view-port`` behind a reverse
        proxy that listens on another port than the app, else ``view_port``."""
        return self.public_view_port or self.view_port

    @property
    def split_origins(self) -> bool:
        return bool(self.view_port) and self.view_port != self.port

    @property
    def tls(self) -> bool:
        """Whether the server itself speaks TLS on every port it serves."""
        return self.tls_self_signed or self.tls_cert is not None

    @property
    def scheme(self) -> str:
        """``https`` when the server speaks TLS, else ``http``: the scheme of the links it
        prints. (A page's own links follow its request: :func:`app.web.public_scheme`.)"""
        return "https" if self.tls else "http"


@dataclass
class DiscoServer:
    """Everything the routes share (``request.app.state.disco``)."""

    settings: ServerSettings
    engine: Engine
    flow: Flow
    manager: LiveManager
    auth: AdminAuth
    password: PasswordSetup
    url: str
    recovered: list[int] = field(default_factory=list)
    admission_note: str = ""  # the banner's line on live slots (resolve_max_live)
    templates: Jinja2Templates = field(
        default_factory=lambda: Jinja2Templates(directory=str(TEMPLATES_DIR))
    )
    demos: Any = None  # app.demo_live.DemoManager: the demonstrators' stations
    jobs: Any = None  # app.admin.bot_jobs.BotJobs
    replays: Any = None  # app.replay.ReplayManager
    training: Any = None  # study.job_supervisor.JobSupervisor (None: --no-training-jobs)
    jobs_dir: Path | None = None  # the training jobs' files

    def trial_live(self) -> bool:
        """Whether a trial or a demonstration episode of this server is counting down or
        running (training jobs pause while one is)."""
        if any(live.busy for live in self.manager.sessions()):
            return True
        return self.demos is not None and self.demos.busy()

    def after_renewal(self) -> None:
        """Each renewal of this server's lease (a few times per lease length): record as aborted
        (and re-run) the trials of runners that are gone — another server that died, on any
        host — and stop the trials in flight here that were aborted from elsewhere."""
        recovered = self.flow.recover_interrupted()
        if recovered:
            log.warning(
                "recovered %d trial(s) of a runner that is gone: %s", len(recovered), recovered
            )
        self.manager.reconcile()

    @property
    def admin_cookie(self) -> str:
        """Cookies are per host, not per port: name them after the port so two servers on one
        host keep their admin sessions apart."""
        return f"disco_admin_{self.settings.port}"

    def view_port_for(self, token: str) -> int | None:
        """The viewer port behind ``/view/{token}/``: a participant's live view, or a trial
        replay opened by an experimenter (``replay-…`` tokens); ``None`` refuses."""
        if self.replays is not None:
            port = self.replays.port_for(token)
            if port is not None:
                return port
        port = self.manager.viewer_port_for(token)
        if port is None and self.demos is not None:
            port = self.demos.viewer_port_for(token)
        return port

    def channel_for(self, token: str) -> Any:
        """The input channel behind ``/input/{token}``: a participant's or a demonstrator's
        (``None`` refuses the socket)."""
        channel = self.manager.channel_for(token)
        if channel is None and self.demos is not None:
            channel = self.demos.channel_for(token)
        return channel

    def view_url(self, request: Request, token: str) -> str:
        """Where the participant page loads the viewer from (the view origin)."""
        path = f"/view/{token}/"
        if not self.settings.split_origins:
            return path
        host = request.url.hostname or self.settings.host
        if not _HOSTNAME.match(host):
            host = self.settings.host
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"{public_scheme(request)}://{host}:{self.settings.browser_view_port}{path}"


def resolve_tls(settings: ServerSettings) -> TlsFiles | None:
    """The TLS files ``settings`` ask for, made on first start for ``--tls self-signed``
    (:func:`app.tls.ensure_self_signed`), checked for ``--tls-cert/--tls-key``; ``None`` for
    plain HTTP. A bad combination of options or unusable files is a :class:`ServeError`."""
    s = settings
    try:
        if s.tls_self_signed and (s.tls_cert is not None or s.tls_key is not None):
            raise ServeError("--tls self-signed and --tls-cert/--tls-key exclude each other")
        if (s.tls_cert is None) != (s.tls_key is None):
            raise ServeError("--tls-cert and --tls-key go together: give both")
        if s.tls_regenerate and not s.tls_self_signed:
            raise ServeError("--tls-regenerate applies to --tls self-signed only")
        if s.tls_cert is not None and s.tls_key is not None:
            return check_pair(s.tls_cert, s.tls_key)
        if s.tls_self_signed:
            folder = s.tls_dir or tls_dir_for(database_url(s.database_url))
            return ensure_self_signed(folder, local_names([s.host]), regenerate=s.tls_regenerate)
    except (TlsError, OSError) as exc:
        raise ServeError(str(exc)) from None
    return None


def build_server(settings: ServerSettings) -> DiscoServer:
    """Open and upgrade the database, recover interrupted trials, register the shipped
    checkpoints, set up the admin password."""
    url = database_url(settings.database_url)
    engine, flow, recovered = server_start(url)
    register_shipped_checkpoints(engine)
    warm_up(settings.loop_process and trial_process_available())
    admin_file = settings.admin_file or admin_file_for(url)
    password = setup_password(admin_file, settings.admin_password)
    max_live, admission_note = resolve_max_live(settings)
    manager = LiveManager(
        flow,
        countdown_s=settings.countdown_s,
        grace_s=settings.input_grace_s,
        loop_process=settings.loop_process,
        loop_priority=settings.loop_priority,
        admission=Admission(
            max_live,
            idle_release_s=settings.slot_idle_s,
            drop_after_s=settings.queue_drop_s,
        ),
    )
    server = DiscoServer(
        settings=settings,
        engine=engine,
        flow=flow,
        manager=manager,
        auth=AdminAuth(password.hash),
        password=password,
        url=url,
        recovered=recovered,
        admission_note=admission_note,
    )
    from app.admin.bot_jobs import BotJobs
    from app.demo_live import DemoManager
    from app.replay import ReplayManager

    server.demos = DemoManager(
        engine,
        admission=manager.admission,
        countdown_s=settings.countdown_s,
        grace_s=settings.input_grace_s,
        loop_process=settings.loop_process,
        loop_priority=settings.loop_priority,
    )
    server.jobs = BotJobs(url)
    server.replays = ReplayManager(engine)
    server.jobs_dir = settings.jobs_dir or jobs_dir_for(url)
    if settings.training_jobs and flow.lease is not None and trial_process_available():
        from study.job_supervisor import JobSupervisor

        server.training = JobSupervisor(
            engine,
            flow.lease.id,
            url,
            server.jobs_dir,
            trial_live=server.trial_live if settings.training_pause else None,
        )
    return server


def register_shipped_checkpoints(engine: Engine) -> None:
    """Register the shipped checkpoints (:func:`study.registry.register_shipped`: one SHA-256
    per file once they are; torch is imported only to read a file not registered yet). A
    failure is logged and the server starts anyway: studies then name paths, as before."""
    from study.registry import register_shipped

    try:
        register_shipped(engine)
    except StudyError as exc:
        log.warning("the shipped checkpoints could not be registered: %s", exc)


def resolve_max_live(settings: ServerSettings) -> tuple[int, str]:
    """The live slots: ``settings.max_live``, or (``None``) the machine's default
    (:mod:`app.capacity`); with the banner's line saying how many and where that came from."""
    n = settings.max_live
    if n is not None:
        if n < 0:
            raise ServeError(f"--max-live must be >= 0 (0: no limit), got {n}")
        if n == 0:
            return 0, "live participants: no limit (--max-live 0)"
        many = "participant" if n == 1 else "participants"
        return n, f"live participants: at most {n} {many} at once (--max-live); others queue"
    from app.capacity import machine_max_live, machine_resources

    loops_realtime = settings.loop_priority if settings.loop_process else 0
    seen = machine_resources(loop_priority=loops_realtime)
    n = machine_max_live(seen)
    many = "participant" if n == 1 else "participants"
    return n, (
        f"live participants: at most {n} {many} at once, derived from this machine "
        f"({seen.describe()}); others queue (set with --max-live)"
    )


# ----------------------------------------------------------------------------- the app
def create_app(server: DiscoServer) -> FastAPI:
    """The FastAPI application over ``server`` (routes, static files, error pages, guards)."""
    from app.admin.routers import admin_api_router, admin_router, auth_router
    from app.routes_demonstrator import demonstrator_router
    from app.routes_participant import participant_router
    from app.routes_recruit import recruit_router

    @asynccontextmanager
    async def lifespan(app: FastAPI):  # type: ignore[no-untyped-def]
        lease = server.flow.lease
        if lease is not None:
            lease.start(on_renew=server.after_renewal)
        if server.training is not None:
            server.training.start()
        yield
        server.manager.shutdown()  # live trials first: recorded as aborted, to be re-run
        if server.demos is not None:  # episodes in flight are not stored
            server.demos.shutdown()
        if server.training is not None:  # the job in flight saves its state, back to the queue
            server.training.stop()
        if server.jobs is not None:
            server.jobs.shutdown()
        if server.replays is not None:
            server.replays.shutdown()
        if lease is not None:
            try:
                lease.release()
            except Exception:  # the database is gone: the lease lapses by itself
                log.exception("releasing the server's lease failed")

    app = FastAPI(
        title="disco-study",
        summary="Shared-autonomy user studies with diffusion copilots (DiSCo, HRI '26).",
        version="0.1.0",
        docs_url=None,  # the Swagger / ReDoc pages load from a CDN: the schema alone is served
        redoc_url=None,
        openapi_url="/api/openapi.json",
        lifespan=lifespan,
    )
    app.state.disco = server
    app.include_router(participant_router())
    app.include_router(recruit_router())
    app.include_router(demonstrator_router())
    app.include_router(auth_router())
    app.include_router(admin_router())
    app.include_router(admin_api_router())
    app.include_router(input_router(server.channel_for))
    app.include_router(viser_proxy_router(server.view_port_for))
    app.mount("/static", StaticFiles(directory=str(STATIC_DIR)), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> HTMLResponse:
        return HTMLResponse(
            "<!doctype html><meta charset=utf-8><title>disco-study</title>"
            "<link rel=icon href='data:,'>"
            "<p>This is a study server. Participants: open the link you were given. "
            "Experimenters: <a href='/admin'>admin</a>.</p>"
        )

    @app.get("/healthz", include_in_schema=False)
    def healthz() -> dict[str, Any]:
        """Liveness for load balancers and benchmarks: counts only, no participant codes."""
        snap = server.manager.admission.snapshot().as_dict()
        return {"ok": True, "live_sessions": len(server.manager.sessions()), "admission": snap}

    _install_error_handlers(app, server)
    app.add_middleware(BodyLimit)  # an oversized body is refused before any route runs
    app.add_middleware(SecurityHeaders, server=server)  # (the last added runs first)
    app.add_middleware(ViewOriginGuard, server=server)
    return app


def _wants_json(request: Request) -> bool:
    path = request.url.path
    return (
        "/api/" in path
        or path.startswith("/api")
        or request.method not in ("GET", "HEAD")
        and (
            "application/json" in request.headers.get("accept", "")
            or "application/json" in request.headers.get("content-type", "")
        )
    )


def error_response(request: Request, status: int, message: str, json: bool = False) -> Response:
    """An error as JSON (API paths) or as a small HTML page; never a stack trace."""
    if json or _wants_json(request):
        return JSONResponse({"detail": message}, status_code=status)
    server: DiscoServer = request.app.state.disco
    return server.templates.TemplateResponse(
        request, "error.html", {"status": status, "message": message}, status_code=status
    )


def study_error_status(exc: StudyError) -> int:
    """HTTP status for a study-core error."""
    if isinstance(exc, NotFoundError):
        return 404
    if isinstance(exc, WithdrawnError):
        return 410
    if isinstance(exc, StudyFullError):
        return 403
    if isinstance(exc, StateError | NotAwaitingError):
        return 409
    if isinstance(exc, AnswerError | StudyConfigError):
        return 400
    return 400


def _install_error_handlers(app: FastAPI, server: DiscoServer) -> None:
    @app.exception_handler(NeedLogin)
    async def need_login(request: Request, exc: NeedLogin) -> Response:
        if exc.redirect:
            target = "/admin/login" + (f"?next={quote(exc.next_path)}" if exc.next_path else "")
            return Response(status_code=303, headers={"location": target})
        return error_response(request, 401, "login required", json=True)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code in (301, 302, 303, 307, 308) and exc.headers:
            return Response(status_code=exc.status_code, headers=exc.headers)
        message = exc.detail if isinstance(exc.detail, str) else "request refused"
        response = error_response(request, exc.status_code, message)
        for k, v in (exc.headers or {}).items():
            response.headers[k] = v
        return response

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> Response:
        parts = []
        for err in exc.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ()) if x != "body")
            parts.append(f"{loc}: {err.get('msg', 'invalid')}")
        return error_response(request, 422, "invalid request: " + "; ".join(parts))

    @app.exception_handler(StudyError)
    async def study_error(request: Request, exc: StudyError) -> Response:
        return error_response(request, study_error_status(exc), str(exc))

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> Response:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(request, 500, "internal server error (logged on the server)")


# ----------------------------------------------------------------------------- middleware
class ViewOriginGuard:
    """On the view port, serve only ``/view/...``: the second origin exposes nothing else."""

    def __init__(self, app: ASGIApp, server: DiscoServer) -> None:
        self.app = app
        self.server = server

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        s = self.server.settings
        if scope["type"] in ("http", "websocket") and s.split_origins:
            local = scope.get("server")
            if local and local[1] == s.view_port and not scope["path"].startswith("/view/"):
                if scope["type"] == "http":
                    response = PlainTextResponse("not found on the view origin", 404)
                    await response(scope, receive, send)
                else:
                    await send({"type": "websocket.close", "code": 1008})
                return
        await self.app(scope, receive, send)


class SecurityHeaders:
    """Headers on every HTTP response: no framing of our pages (the viewer may be framed by the
    page origin only), no referrer to other origins (tokens live in paths), scripts from 'self'
    only."""

    def __init__(self, app: ASGIApp, server: DiscoServer) -> None:
        self.app = app
        self.server = server

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path: str = scope["path"]
        headers_in = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
        host = headers_in.get("host", "").rsplit(":", 1)[0] if "host" in headers_in else ""
        s = self.server.settings
        scheme = "https" if scope.get("scheme") == "https" else "http"
        if not _HOSTNAME.match(host or "-"):
            host = s.host

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                extra: list[tuple[bytes, bytes]] = [
                    (b"x-content-type-options", b"nosniff"),
                    (b"referrer-policy", b"same-origin"),
                ]
                if path.startswith("/view/"):
                    # behind a proxy on other ports the page's public port is not known here:
                    # any port of this scheme and host may frame the view
                    port = "*" if s.public_view_port else s.port
                    page = f"{scheme}://{host}:{port}" if s.split_origins else "'self'"
                    csp = f"frame-ancestors 'self' {page}"
                else:
                    view = f"{scheme}://{host}:{s.browser_view_port}" if s.split_origins else ""
                    csp = (
                        "default-src 'self'; script-src 'self'; "
                        "style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
                        f"connect-src 'self'; frame-src 'self' {view}; "
                        "frame-ancestors 'none'; form-action 'self'; base-uri 'none'"
                    )
                    extra.append((b"x-frame-options", b"DENY"))
                    extra.append((b"cache-control", b"no-store"))
                existing = {k.lower() for k, _ in message.get("headers", [])}
                message = dict(message)
                message["headers"] = [
                    *message.get("headers", []),
                    *[(k, v) for k, v in extra if k not in existing],
                    (b"content-security-policy", csp.encode("latin-1")),
                ]
            await send(message)

        await self.app(scope, receive, send_with_headers)


# ----------------------------------------------------------------------------- demo studies
@dataclass(frozen=True)
class DemoStudy:
    """A demo study made on first start, with its one participant link."""

    study_id: int
    task: str
    link_path: str
    note: str = ""


def copilot_problems(task: str, conditions: Any) -> dict[str, str]:
    """``{condition label: why its copilot cannot run}`` (a missing or unusable checkpoint)."""
    from study.runner import make_copilot

    problems: dict[str, str] = {}
    for cond in conditions:
        if cond.copilot == "none":
            continue
        try:
            copilot = make_copilot(cond, task, 0, "wall")
        except StudyError as exc:
            problems[cond.label] = str(exc)
            continue
        except Exception as exc:  # a broken checkpoint must not stop the server
            problems[cond.label] = f"{type(exc).__name__}: {exc}"
            continue
        close = getattr(copilot, "close", None)
        if close is not None:
            close()
    return problems


def create_demo_studies(
    server: DiscoServer, echo: Callable[[str], None] = print
) -> list[DemoStudy]:
    """On a database without studies: one demo study per task (default config; No Copilot
    only where a copilot checkpoint is missing, saying why) with one participant each."""
    from sim.tasks import TASK_NAMES
    from study.config import ConditionConfig, StudyConfig
    from study.store import add_participant, create_study

    with transaction(server.engine) as db:
        if int(db.scalar(select(func.count()).select_from(Study)) or 0) > 0:
            return []
    made: list[DemoStudy] = []
    for task in TASK_NAMES:
        cfg = StudyConfig(task=task, name=f"Demo: {task}")
        problems = copilot_problems(task, cfg.conditions)
        note = ""
        if problems:
            cfg = cfg.model_copy(
                update={"conditions": (ConditionConfig(label="No Copilot", copilot="none"),)}
            )
            first = next(iter(problems.values()))
            note = f"No Copilot only: {', '.join(problems)} unavailable ({first})"
            echo(f"demo study {task}: {note}")
        study_id = create_study(server.engine, cfg, actor="system")
        cred = add_participant(server.engine, study_id, code="DEMO1", actor="system")
        made.append(DemoStudy(study_id, task, f"/p/{cred.token}", note))
    return made


# ----------------------------------------------------------------------------- running
def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` (``ServeError`` when it cannot be bound)."""
    if not 0 <= port <= 65535:
        raise ServeError(f"port must be in 0-65535, got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as exc:
        raise ServeError(f"cannot resolve host {host!r}: {exc}") from None
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(addr)
        sock.listen(128)
    except OSError as exc:
        sock.close()
        raise ServeError(f"cannot listen on {host}:{port}: {exc.strerror}") from None
    sock.set_inheritable(True)
    return sock


def bind_sockets(settings: ServerSettings) -> list[socket.socket]:
    """Bind the page port and (unless ``view_port`` is 0) the view port; writes the bound
    port numbers back into ``settings``."""
    page = bind_socket(settings.host, settings.port)
    settings.port = int(page.getsockname()[1])
    if settings.view_port == 0:
        return [page]
    want = settings.port + 1 if settings.view_port is None else settings.view_port
    try:
        view = bind_socket(settings.host, want)
    except ServeError as exc:
        page.close()
        raise ServeError(f"{exc} (the viewer's port; choose one with --view-port)") from None
    settings.view_port = int(view.getsockname()[1])
    return [page, view]


def warm_up(loop_process: bool = True) -> None:
    """Import the simulator stack now, so the first trial does not wait for it. With
    ``loop_process`` the copilots (torch) are imported by the trial processes' fork server,
    started here in the background, and not by this process (a bot run from the admin page
    imports them when it starts); without, they are imported here."""
    import sim.panda  # noqa: F401  (MuJoCo, mink: the viewer's meshes)

    if loop_process:
        from study.trial_process import warm_up as start_fork_server

        threading.Thread(target=start_fork_server, name="fork-server", daemon=True).start()
    else:
        import policies.copilots  # noqa: F401  (torch)


def display_host(host: str) -> str:
    """The host to print in links (a wildcard address becomes this machine's name)."""
    if host in ("0.0.0.0", "::", ""):
        return socket.gethostname()
    return f"[{host}]" if ":" in host else host


def trusted_proxies(settings: ServerSettings) -> list[str]:
    """The peers whose ``X-Forwarded-For`` / ``-Proto`` are believed (``ServeError`` for a bad
    ``--forwarded-allow-ips``); empty: the socket's peer is the client."""
    try:
        return parse_forwarded_allow_ips(settings.forwarded_allow_ips)
    except ValueError as exc:
        raise ServeError(str(exc)) from None


def uvicorn_config(app: ASGIApp, settings: ServerSettings, tls: TlsFiles | None = None) -> Any:
    """The ``uvicorn.Config`` :func:`serve` runs ``app`` with: the request-head deadline, head
    size and keep-alive of :mod:`app.http_limits`, forwarded headers trusted only from
    ``settings.forwarded_allow_ips`` (uvicorn's own default trusts 127.0.0.1, and its
    ``FORWARDED_ALLOW_IPS`` variable is never consulted: the list is always passed), and with
    ``tls`` (:func:`resolve_tls`) TLS on every socket it serves: the pages, the input
    websocket and the view origin."""
    import uvicorn

    trusted = trusted_proxies(settings)
    ssl: dict[str, Any] = {}
    if tls is not None:
        ssl = {"ssl_certfile": str(tls.cert), "ssl_keyfile": str(tls.key)}
    return uvicorn.Config(
        app,
        log_level="warning",
        ws_max_size=1 << 20,
        http=head_timeout_protocol(settings.head_timeout_s),
        h11_max_incomplete_event_size=MAX_HEAD_BYTES,
        timeout_keep_alive=KEEP_ALIVE_S,
        proxy_headers=bool(trusted),
        forwarded_allow_ips=trusted,
        **ssl,
    )


def serve(settings: ServerSettings, echo: Callable[[str], None] = print) -> None:
    """Bind, start, print the banner, run until interrupted."""
    import uvicorn

    trusted = trusted_proxies(settings)  # a bad option fails before anything starts
    tls = resolve_tls(settings)
    sockets = bind_sockets(settings)
    try:
        server = build_server(settings)
        demos = create_demo_studies(server, echo) if settings.demo_studies else []
        app = create_app(server)
        freeze_heap()
        if server.manager.loop_process:  # a loop on a server thread fares worse with it
            shorten_switch_interval()
        base = f"{settings.scheme}://{display_host(settings.host)}:{settings.port}"
        if server.recovered:
            echo(f"recovered {len(server.recovered)} interrupted trial(s): recorded as aborted")
        echo(f"database: {server.engine.url.render_as_string(hide_password=True)}")
        echo(f"admin: {base}/admin")
        echo(server.password.describe())
        echo(server.admission_note)
        if settings.split_origins:
            echo(f"3-D views are served from port {settings.view_port}")
        for d in demos:
            echo(f"participant link, demo study {d.study_id} ({d.task}): {base}{d.link_path}")
        if demos:
            echo("(links are shown once; create more on the admin page)")
        if tls is not None:
            echo(f"tls: {tls.cert}" + (" (issued now)" if tls.made else ""))
        if tls is not None and tls.ca is not None:
            echo(f"tls CA: {tls.ca}")
            echo(trust_hint(tls.ca))
        if tls is None and settings.host not in ("127.0.0.1", "localhost", "::1"):
            echo(
                "note: browsers allow the Gamepad API only in a secure context (https or "
                "localhost); serve with --tls self-signed or a TLS proxy for remote participants "
                "(docs/deployment.md)"
            )
        if trusted:
            echo(f"X-Forwarded-For / -Proto trusted from: {', '.join(trusted)}")
        config = uvicorn_config(app, settings, tls)
        try:
            uvicorn.Server(config).run(sockets=sockets)
        except KeyboardInterrupt:  # uvicorn re-raises Ctrl-C after its clean shutdown
            pass
        echo("stopped (trials that were running are recorded as aborted and re-run later)")
    finally:
        for sock in sockets:
            sock.close()
