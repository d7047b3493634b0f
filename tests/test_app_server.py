"""The study web app without a browser: admin auth (every admin route refused without a session,
CSRF), studies from the form and from TOML, participant links, exports, the participant's pages
step by step through a live trial, and a control loop that keeps its 10 Hz under garbage, NaN
and flooded input over real websockets. The database paths (studies, links, exports, pausing,
aborting and re-running live trials, recovery on restart) run on SQLite and on PostgreSQL."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import signal
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from websockets.sync.client import connect

from app.auth import setup_password, verify_password
from app.server import DiscoServer, ServerSettings, build_server, create_app
from app.viewer.process import ViewerProcess
from policies.checkpoint_paths import SHIPPED_DIR
from study.config import StudyConfig
from study.db import transaction
from study.models import Condition, DemographicAnswer, Response, Study, Trial
from study.runner import ScriptedInput
from study.session.trials import run_next_trial
from study.store import add_participant, create_study
from study.testing import LineWorld
from tests.harness import ThreadedUvicorn

PASSWORD = "correct horse battery"
WAIT_S = 60.0
ANSWERS = {
    "ease": "4",
    "control": "3",
    "effect": "5",
    "mental_demand": "2",
    "physical_demand": "1",
    "effort": "3",
    "performance": "6",
    "frustration": "7",
}


def _settings(tmp: Path, url: str | None = None, **kw: Any) -> ServerSettings:
    base = dict(
        database_url=url or f"sqlite:///{tmp}/app.db",
        admin_password=PASSWORD,
        admin_file=tmp / "admin.json",
        countdown_s=0.2,
        demo_studies=False,
        view_port=0,
        max_live=0,  # many sessions share this server (admission: test_app_admission.py)
    )
    base.update(kw)
    return ServerSettings(**base)


@pytest.fixture(scope="module")
def server(module_db_url: str, tmp_path_factory: pytest.TempPathFactory) -> DiscoServer:
    """The app on SQLite and on PostgreSQL; tests whose cost is not the database's (auth pages,
    copilot statistics, bots: those run on PostgreSQL in tests/test_study_bots.py) are
    ``SQLITE_ONLY``."""
    return build_server(_settings(tmp_path_factory.mktemp("app"), module_db_url))


SQLITE_ONLY = pytest.mark.parametrize("module_db_url", ["sqlite"], indirect=True)


@pytest.fixture(scope="module")
def client(server: DiscoServer) -> Iterator[TestClient]:
    with TestClient(create_app(server), base_url="http://127.0.0.1:8000") as c:
        yield c


def _login(c: TestClient) -> str:
    """Log ``c`` in; returns the session's CSRF token."""
    page = c.get("/admin/login")
    csrf = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)
    r = c.post("/admin/login", data={"csrf": csrf, "password": PASSWORD}, follow_redirects=False)
    assert r.status_code == 303, r.text
    home = c.get("/admin")
    return re.search(r'data-csrf="([^"]+)"', home.text).group(1)


def _study(server: DiscoServer, **cfg: Any) -> int:
    data = {
        "task": "intersection",
        "conditions": [{"label": "No Copilot"}],
        "trials_per_condition": 1,
        "time_limit_s": 1.5,
        "practice": {"duration_s": 0},
        **cfg,
    }
    return create_study(server.engine, StudyConfig.parse(data))


# ----------------------------------------------------------------------------- auth
def _api_routes(routes: Any, prefix: str = "") -> Iterator[tuple[str, APIRoute]]:
    """Every APIRoute of a route table, through included routers (FastAPI keeps those as
    lazy branches in newer versions, flattened in older ones)."""
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            ctx = getattr(route, "include_context", None)
            yield from _api_routes(inner.routes, prefix + getattr(ctx, "prefix", ""))
        elif isinstance(route, APIRoute):
            yield prefix + route.path, route


def _admin_routes(app: Any) -> list[tuple[str, str]]:
    out = []
    for path, route in _api_routes(app.routes):
        if not (path.startswith("/admin") or path.startswith("/api/admin")):
            continue
        if path == "/admin/login":
            continue
        for method in sorted(route.methods - {"HEAD"}):
            out.append((method, path))
    return out


@SQLITE_ONLY
def test_every_admin_route_is_refused_without_a_session(server: DiscoServer) -> None:
    app = create_app(server)
    routes = _admin_routes(app)
    assert len(routes) >= 15, routes  # the admin pages and API are all there
    fill = {"study_id": "1", "session_id": "1", "action": "pause"}
    anon = TestClient(app, base_url="http://127.0.0.1:8000")  # no lifespan: the server is shared
    if True:
        for method, path in routes:
            url = re.sub(r"\{(\w+)(:\w+)?\}", lambda m: fill.get(m.group(1), "x"), path)
            kw: dict[str, Any] = {"follow_redirects": False}
            if method == "POST":
                kw["data"] = {"csrf": "x", "reason": "r", "n": "1", "task": "intersection"}
            r = anon.request(method, url, **kw)
            if r.status_code == 303:
                assert r.headers["location"].startswith("/admin/login"), (method, path)
            else:
                assert r.status_code == 401, (method, path, r.status_code, r.text[:200])
            # a forged cookie is no session either
            anon.cookies.set(server.admin_cookie, "forged")
            r = anon.request(method, url, **kw)
            assert r.status_code in (303, 401), (method, path)
            anon.cookies.clear()


HUGE_ID = "99999999999999999999"  # past every integer column (and 2**63)


def _message(r: Any) -> str:
    """The error message of a refused request: JSON's detail or the error page's text."""
    if r.headers["content-type"].startswith("application/json"):
        return r.json()["detail"]
    found = re.search(r'id="error-message">([^<]*)<', r.text)
    return found.group(1) if found else ""


def test_every_route_refuses_an_id_the_database_cannot_hold_with_a_4xx(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    routes = [
        (method, path)
        for path, route in _api_routes(client.app.routes)
        if re.search(r"\{\w+_id\}", path)
        for method in sorted(route.methods - {"HEAD"})
    ]
    assert len(set(routes)) >= 12, routes  # every admin page and API route with an id
    anon = TestClient(client.app, base_url="http://127.0.0.1:8000")
    for method, path in routes:
        for huge in (HUGE_ID, str(2**63), "0"):
            url = re.sub(
                r"\{(\w+)(:\w+)?\}",
                lambda m, huge=huge: huge if m.group(1).endswith("_id") else "pause",
                path,
            )
            kw: dict[str, Any] = {"follow_redirects": False, "headers": {"x-csrf-token": csrf}}
            if method == "POST" and path.startswith("/api/"):
                kw["json"] = {}
            elif method == "POST":
                kw["data"] = {"csrf": csrf, "n": "1", "reason": "r", "task": "intersection"}
            r = client.request(method, url, **kw)
            assert 400 <= r.status_code < 500, (method, url, r.status_code, r.text[:300])
            assert "_id" in _message(r), (method, url, r.text[:300])
            # without a session the id is never looked at: the login comes first
            assert anon.request(method, url, follow_redirects=False).status_code in (303, 401)
    r = client.get(f"/api/admin/jobs?study={HUGE_ID}")
    assert r.status_code == 422 and "study" in r.json()["detail"]


def test_huge_trial_ids_and_non_finite_answers_are_refused_with_a_message(
    client: TestClient, server: DiscoServer
) -> None:
    study_id = _study(server)
    token, p, live = _at_trial(client, server, study_id)
    run_next_trial(
        server.manager.flow, live.session_id, ScriptedInput([[1.0, 0.0]]), env_factory=_line
    )
    trial_id = client.get(f"{p}/api/status").json()["trial_id"]
    assert 'id="questionnaire"' in client.get(p).text
    for bad_id in (HUGE_ID, str(2**63), "-1", "0", "1e3", ""):
        r = client.post(f"{p}/answers", data={"trial_id": bad_id, **ANSWERS})
        assert r.status_code == 400 and "trial_id must be a whole number" in _message(r), bad_id
    for value in ("inf", "-inf", "1e400", "NaN"):
        r = client.post(f"{p}/answers", data={"trial_id": str(trial_id), **ANSWERS, "ease": value})
        assert r.status_code == 400, (value, r.status_code)
        assert "ease: answer must be an integer" in r.text, value
        # as JSON the page refuses the body's type (the study core's check is tested on its own)
        body = json.dumps({"trial_id": trial_id, **ANSWERS, "ease": float(value)})
        r = client.post(f"{p}/answers", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 415 and "expected a form" in _message(r), value
    assert 'id="questionnaire"' in client.get(p).text  # nothing was stored
    good = {"trial_id": str(trial_id), **ANSWERS}
    assert client.post(f"{p}/answers", data=good).status_code == 200
    # a late repeat is checked against what is stored (no 500) and shows where the session is
    r = client.post(f"{p}/answers", data={**good, "ease": "inf"})
    assert r.status_code == 200 and "Thank you" in r.text


def test_the_admin_csv_export_neutralises_formula_like_text(
    client: TestClient, server: DiscoServer
) -> None:
    _login(client)
    study_id = _study(server, conditions=[{"label": "=1+1"}])
    _, _, live = _at_trial(client, server, study_id)
    flow = server.manager.flow
    run_next_trial(flow, live.session_id, ScriptedInput([[1.0, 0.0]]), env_factory=_line)
    r = client.get(f"/admin/studies/{study_id}/export.csv")
    (row,) = list(csv.DictReader(io.StringIO(r.text)))
    assert row["condition"] == "'=1+1" and float(row["time_s"]) > 0


def _line(task: str) -> LineWorld:
    return LineWorld()


def test_checkpoints_outside_the_checkpoint_folders_are_refused_and_never_shown_ready(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    toml = (
        'task = "drawers"\n[[conditions]]\nlabel = "N"\n'
        '[[conditions]]\nlabel = "D"\ncopilot = "disco"\ncheckpoint = "{}"\n'
    )
    for bad in ("/etc/passwd", "../../../../../../etc/passwd"):
        r = client.post("/admin/studies", data={"csrf": csrf, "toml": toml.format(bad)})
        assert r.status_code == 400, r.text[:300]
        assert f"conditions[1].checkpoint: checkpoint &#39;{bad}&#39;" in r.text
        assert "is outside the checkpoint folders" in r.text
    # a study stored before the rule (its condition rewritten here) is shown as refused, and the
    # same way whether the file exists or not: no file-existence oracle
    shipped = str(SHIPPED_DIR / "epsilon" / "drawers-diffusion.pt")
    problems = {}
    for bad in ("/etc/passwd", "/etc/no-such-file"):
        study_id = create_study(server.engine, StudyConfig.parse(_drawers_with(shipped)))
        with transaction(server.engine) as db:
            cond = db.scalars(
                select(Condition).where(Condition.study_id == study_id, Condition.label == "D")
            ).one()
            cond.params = {**cond.params, "checkpoint": bad}
        page = client.get(f"/admin/studies/{study_id}").text
        row = re.search(r"<tr><td>D</td>.*?</tr>", page, re.DOTALL).group(0)
        assert "ready" not in row and "missing" not in row, row
        problems[bad] = row.replace(bad, "X")
        assert "is outside the checkpoint folders" in row
    assert problems["/etc/passwd"] == problems["/etc/no-such-file"]


def _drawers_with(checkpoint: str) -> dict[str, Any]:
    conditions = [{"label": "N"}, {"label": "D", "copilot": "disco", "checkpoint": checkpoint}]
    return {"task": "drawers", "conditions": conditions, "practice": {"duration_s": 0}}


@SQLITE_ONLY
def test_login_sets_a_strict_http_only_cookie_and_rejects_bad_passwords(
    server: DiscoServer,
) -> None:
    c = TestClient(create_app(server), base_url="http://127.0.0.1:8000")  # shared: no lifespan
    if True:
        page = c.get("/admin/login")
        csrf = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)
        r = c.post("/admin/login", data={"csrf": csrf, "password": "wrong one!"})
        assert r.status_code == 401 and "wrong password" in r.text
        r = c.post("/admin/login", data={"password": PASSWORD}, follow_redirects=False)
        assert r.status_code == 403, "a login without the form's token must be refused"
        r = c.post(
            "/admin/login", data={"csrf": csrf, "password": PASSWORD}, follow_redirects=False
        )
        assert r.status_code == 303 and r.headers["location"] == "/admin"
        cookie = next(h for h in r.headers.get_list("set-cookie") if "disco_admin" in h)
        assert "HttpOnly" in cookie and "samesite=strict" in cookie.lower()
        assert c.get("/admin", follow_redirects=False).status_code == 200
        home = c.get("/admin")
        token = re.search(r'data-csrf="([^"]+)"', home.text).group(1)
        assert c.post("/admin/logout", data={"csrf": token}).status_code == 200
        assert c.get("/admin", follow_redirects=False).status_code == 303


@SQLITE_ONLY
def test_state_changing_admin_requests_need_the_csrf_token(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    study_id = _study(server)
    form = {"toml": 'task = "intersection"\ntrials_per_condition = 1'}
    posts = [
        ("/admin/studies", form),
        (f"/admin/studies/{study_id}/participants", {"n": "1"}),
        (f"/admin/studies/{study_id}/bots", {"n": "1"}),
        ("/admin/sessions/1/pause", {"reason": "r"}),
        ("/admin/logout", {"x": "1"}),
    ]
    for url, data in posts:
        r = client.post(url, data=data, follow_redirects=False)
        assert r.status_code == 403, (url, r.status_code)
        assert "CSRF" in r.text
        r = client.post(url, data={**data, "csrf": "not-the-token"}, follow_redirects=False)
        assert r.status_code == 403, url
    r = client.post("/api/admin/sessions/1/pause", json={"reason": ""})
    assert r.status_code == 403
    # a foreign Origin is refused even with the token
    r = client.post(
        "/admin/studies",
        data={**form, "csrf": csrf},
        headers={"origin": "http://evil.example"},
        follow_redirects=False,
    )
    assert r.status_code == 403
    # with the token it works
    r = client.post("/admin/studies", data={**form, "csrf": csrf}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/admin/studies/")


def test_admin_creates_studies_links_exports_and_reports_bad_input(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    form = {
        "csrf": csrf,
        "task": "block-choice",
        "name": "pilot block study",
        "trials_per_condition": "2",
        "time_limit_s": "",
        "practice_s": "0",
        "corruption": "paper",
        "order_scheme": "randomized-interleaved",
        "c_none": "1",
        "c_disco": "1",
        "disco_gamma": "0.3",
        "disco_rho": "1",
        "disco_beta": "0.3",
        "disco_seeding": "user",
    }
    r = client.post("/admin/studies", data=form, follow_redirects=False)
    assert r.status_code == 303, r.text
    study_id = int(r.headers["location"].rsplit("/", 1)[1])
    with transaction(server.engine) as db:
        s = db.get(Study, study_id)
        assert s.name == "pilot block study" and s.task == "block-choice"
        labels = [c.label for c in s.conditions if not c.is_practice]
    assert labels == ["No Copilot", "DiSCo"]
    page = client.get(f"/admin/studies/{study_id}")
    assert page.status_code == 200 and "DiSCo" in page.text
    # bad input → 400 with the reason, never a trace
    bad = {**form, "disco_gamma": "1.5"}
    r = client.post("/admin/studies", data=bad)
    assert r.status_code == 400 and "gamma" in r.text and "Traceback" not in r.text
    r = client.post("/admin/studies", data={"csrf": csrf, "toml": "task = [unclosed"})
    assert r.status_code == 400 and "cannot parse" in r.text
    r = client.post("/admin/studies", data={"csrf": csrf, "toml": 'task = "flying"'})
    assert r.status_code == 400 and "unknown task" in r.text
    r = client.post(f"/admin/studies/{study_id}/participants", data={"csrf": csrf, "n": "lots"})
    assert r.status_code == 400
    r = client.get("/admin/studies/999999")
    assert r.status_code == 404 and "no study" in r.text
    assert client.get("/admin/studies/notanumber").status_code == 422
    # links, shown once, open the participant page
    r = client.post(f"/admin/studies/{study_id}/participants", data={"csrf": csrf, "n": "2"})
    assert r.status_code == 200
    links = re.findall(r'data-copy="(http://[^"]+/p/[^"]+)"', r.text)
    assert len(links) == 2
    path = "/p/" + links[0].rsplit("/p/", 1)[1]
    assert client.get(path).status_code == 200
    # exports and analysis
    csv = client.get(f"/admin/studies/{study_id}/export.csv")
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    assert csv.text.splitlines()[0].startswith("study_id,participant,is_pilot,task,condition")
    analysis = client.get(f"/admin/studies/{study_id}/analysis")
    assert analysis.status_code == 200 and 'id="error-message"' in analysis.text
    api = client.get(f"/api/admin/studies/{study_id}")
    assert api.status_code == 200 and api.json()["task"] == "block-choice"
    paths = client.get("/api/openapi.json").json()["paths"]
    assert "/api/admin/studies/{study_id}" in paths
    assert not [p for p in paths if p.startswith("/admin")]  # the pages stay out of the schema


def test_the_admin_password_is_stored_hashed(tmp_path: Path) -> None:
    first = setup_password(tmp_path / "admin.json", env={})
    assert first.source == "generated" and first.generated
    stored = (tmp_path / "admin.json").read_text()
    assert first.generated not in stored and "$argon2id$" in stored
    again = setup_password(tmp_path / "admin.json", env={})
    assert again.source == "file" and again.generated is None
    assert verify_password(again.hash, first.generated)
    env = setup_password(tmp_path / "other.json", env={"DISCO_ADMIN_PASSWORD": "from-env-123"})
    assert env.source == "environment" and verify_password(env.hash, "from-env-123")
    assert not (tmp_path / "other.json").exists()


# ----------------------------------------------------------------------------- participant
def _frame(seq: int, **kw: Any) -> str:
    msg = {"seq": seq, "t": 1000.0 + seq, "axes": [0.0, 0.0, 0.0, 0.0], "buttons": []}
    msg.update(device="gamepad", **kw)
    return json.dumps(msg)


def _at_trial(client: TestClient, server: DiscoServer, study_id: int) -> tuple[str, str, Any]:
    """A new participant of ``study_id`` walked to the trial step: (token, page, live session)."""
    token = add_participant(server.engine, study_id).token
    p = f"/p/{token}"
    client.post(f"{p}/consent", data={"agree": "yes"})
    client.post(f"{p}/demographics", data={"age": ""})
    client.post(f"{p}/instructions")
    live = server.manager.lookup(token)
    assert live is not None
    return token, p, live


def _wait_state(c: TestClient, token: str, state: str) -> dict[str, Any]:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        s = c.get(f"/p/{token}/api/status").json()
        if s["state"] == state and not (s["run"] and s["run"]["phase"] in ("countdown", "running")):
            return s
        time.sleep(0.05)
    raise AssertionError(f"session never reached {state!r}: {s}")


@SQLITE_ONLY
def test_participant_pages_follow_the_session_through_a_trial(
    client: TestClient, server: DiscoServer
) -> None:
    study_id = _study(server)
    token = add_participant(server.engine, study_id).token
    p = f"/p/{token}"
    assert client.get("/p/not-a-token").status_code == 404
    assert client.get("/p/not-a-token/api/status").status_code == 404
    assert client.post("/p/not-a-token/api/begin").status_code == 404
    assert "I agree" in client.get(p).text
    assert client.post(f"{p}/consent", data={"agree": "maybe"}).status_code == 400
    r = client.post(f"{p}/consent", data={"agree": "yes"}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == p
    assert 'id="demographics"' in client.get(p).text
    r = client.post(f"{p}/demographics", data={"age": "7"})
    assert r.status_code == 400 and "outside" in r.text
    r = client.post(f"{p}/demographics", json={"age": 30})
    assert r.status_code == 415
    client.post(f"{p}/demographics", data={"age": "31", "sex": "", "robotics_experience": ""})
    page = client.get(p)
    assert "Instructions" in page.text and 'id="device-check"' in page.text
    # the trial cannot start before the instructions are read
    assert client.post(f"{p}/api/begin").status_code == 409
    client.post(f"{p}/instructions")
    page = client.get(p)
    assert "Turn" in page.text or "Go" in page.text or "Make a" in page.text  # the goal
    assert 'data-step="trial"' in page.text
    # a refresh shows the same step; the session is in the database
    assert 'data-step="trial"' in client.get(p).text
    # the viewer (started with the trial's first frame) is reachable with the token only
    assert client.get(f"/view/{token}/").status_code == 200
    assert client.get("/view/not-a-token/").status_code == 403
    with client.websocket_connect(f"/input/{token}") as ws:
        ws.send_text(_frame(0, axes=[0.0, 0.0, 0.0, -1.0]))
        assert client.post(f"{p}/api/begin").status_code == 200
        again = client.post(f"{p}/api/begin")  # a double click changes nothing
        assert again.status_code == 200
        seq = 1
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            ws.send_text(_frame(seq, axes=[0.0, 0.0, 0.0, -1.0]))
            seq += 1
            s = client.get(f"{p}/api/status").json()
            if s["state"] == "questionnaire":
                break
            time.sleep(0.02)
    s = _wait_state(client, token, "questionnaire")
    page = client.get(p)
    assert 'id="questionnaire"' in page.text and 'id="outcome-banner"' in page.text
    for key in ANSWERS:
        assert f'name="{key}"' in page.text
    bad = {"trial_id": str(s["trial_id"]), **ANSWERS, "ease": "9"}
    r = client.post(f"{p}/answers", data=bad)
    assert r.status_code == 400 and "outside the scale" in r.text
    good = {"trial_id": str(s["trial_id"]), **ANSWERS}
    assert client.post(f"{p}/answers", data=good).status_code == 200
    assert client.post(f"{p}/answers", data=good).status_code == 200  # idempotent
    assert "Thank you" in client.get(p).text
    with transaction(server.engine) as db:
        t = db.scalar(select(Trial).where(Trial.id == s["trial_id"]))
        assert t.status == "completed" and t.n_frames and t.n_frames >= 10
        n = db.scalar(select(func.count()).select_from(Response).where(Response.trial_id == t.id))
        assert n == len(ANSWERS)
        mine = (DemographicAnswer.session_id == t.session_id, DemographicAnswer.item == "age")
        age = db.scalar(select(DemographicAnswer.value).where(*mine))  # the module shares a db
        assert age == "31"


def test_a_viewer_that_dies_during_a_trial_is_replaced_and_the_trial_goes_on(
    client: TestClient, server: DiscoServer
) -> None:
    study_id = _study(server, time_limit_s=8.0)
    token, p, live = _at_trial(client, server, study_id)
    client.get(p)  # the trial page shows the trial's start: the viewer process starts
    first = live.viewer
    assert isinstance(first, ViewerProcess) and first.running and first.pid != os.getpid()
    with client.websocket_connect(f"/input/{token}") as ws:
        brake = {"axes": [0.0, 0.0, 0.0, 1.0]}  # stick down: the car stays in its lane
        ws.send_text(_frame(0, **brake))
        assert client.post(f"{p}/api/begin").status_code == 200
        seq, replaced, deadline = 1, None, time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            ws.send_text(_frame(seq, **brake))
            seq += 1
            run = live.run
            if run is not None and run.phase == "running" and first.running:
                os.kill(first.pid, signal.SIGKILL)  # as the kernel's OOM killer would
            current = live.viewer
            if current is not first and current is not None and current.updates > 0:
                replaced = current
                break
            time.sleep(0.02)
        assert replaced is not None, "no new viewer took the trial's poses"
        assert replaced.running and replaced.pid != first.pid and not first.running
        assert live.run is not None and live.run.viewer_errors >= 1
        assert live.busy  # the trial went on
    live.control.abort("test over")  # type: ignore[union-attr]
    _wait_state(client, token, "trial")


def test_admin_sees_live_sessions_and_can_pause_abort_and_end(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    study_id = _study(server, time_limit_s=30.0, trials_per_condition=2)
    token, p, live = _at_trial(client, server, study_id)
    sid = live.session_id
    with client.websocket_connect(f"/input/{token}") as ws:
        ws.send_text(_frame(0))
        assert client.post(f"{p}/api/begin").status_code == 200
        deadline = time.monotonic() + WAIT_S
        seq = 1
        while time.monotonic() < deadline:
            ws.send_text(_frame(seq))
            seq += 1
            if live.run is not None and live.run.frames >= 3:
                break
            time.sleep(0.02)
        rows = client.get("/api/admin/live").json()["sessions"]
        row = next(r for r in rows if r["session_id"] == sid)
        assert row["run"]["condition"] == "No Copilot" and row["run"]["phase"] == "running"
        loop = row["run"]["loop"]  # the loop runs in its own process, and says how scheduled
        assert loop["where"] == "process" and loop["pid"] != os.getpid()
        assert row["loop_text"].endswith(
            ("process, real-time", "process, normal priority", "normal priority, short slice")
        )
        assert "input_hz" in row and row["state"] == "trial"
        window = client.get("/api/admin/live", params={"ticks_last": 2}).json()["sessions"]
        ticks = next(r for r in window if r["session_id"] == sid)["run"]["ticks"]
        assert ticks["n"] == 2  # the newest periods only (disco bench web's window)
        assert client.get("/api/admin/live", params={"ticks_last": 1}).status_code == 422
        assert "No Copilot" in client.get("/admin/live").text
        # abort needs a reason
        r = client.post(f"/admin/sessions/{sid}/abort", data={"csrf": csrf, "reason": " "})
        assert r.status_code == 409
        r = client.post(
            f"/admin/sessions/{sid}/abort",
            data={"csrf": csrf, "reason": "participant asked"},
            follow_redirects=False,
        )
        assert r.status_code == 303
        deadline = time.monotonic() + WAIT_S
        while live.busy and time.monotonic() < deadline:
            ws.send_text(_frame(seq))
            seq += 1
            time.sleep(0.02)
    assert live.run.status == "aborted" and live.run.reason == "participant asked"
    r = client.post(
        f"/api/admin/sessions/{sid}/pause", json={"reason": "break"}, headers={"x-csrf-token": csrf}
    )
    assert r.status_code == 200
    assert client.get(f"{p}/api/status").json()["paused"] is True
    assert client.post(f"{p}/api/begin").status_code == 409  # paused: nothing starts
    assert "paused" in client.get(p).text
    client.post(f"/admin/sessions/{sid}/resume", data={"csrf": csrf})
    r = client.post(f"/admin/sessions/{sid}/end", data={"csrf": csrf, "reason": "done early"})
    assert r.status_code == 200
    assert "Thank you" in client.get(p).text
    with transaction(server.engine) as db:
        statuses = sorted(db.scalars(select(Trial.status).where(Trial.session_id == sid)))
    assert "aborted" in statuses


def test_a_live_trial_aborted_from_another_server_stops_here(
    client: TestClient, server: DiscoServer
) -> None:
    from study.session.flow import Flow

    study_id = _study(server, time_limit_s=30.0)
    token, p, live = _at_trial(client, server, study_id)
    with client.websocket_connect(f"/input/{token}") as ws:
        ws.send_text(_frame(0))
        assert client.post(f"{p}/api/begin").status_code == 200
        deadline = time.monotonic() + WAIT_S
        seq = 1
        while live.run is None or live.run.frames < 3:
            assert time.monotonic() < deadline, live.run
            ws.send_text(_frame(seq))
            seq += 1
            time.sleep(0.02)
        trial_id = live.run.trial_id
        # Another server's admin page (its own flow on the same database) aborts it ...
        Flow(server.engine).abort_trial(trial_id, "stopped on the other server", actor="admin")
        server.manager.reconcile()  # ... and this server's next lease renewal stops it here
        deadline = time.monotonic() + WAIT_S
        while live.busy:
            assert time.monotonic() < deadline, live.run
            ws.send_text(_frame(seq))
            seq += 1
            time.sleep(0.02)
    assert (live.run.status, live.run.reason) == ("aborted", "superseded")
    assert live.run.outcome is None and live.run.frames < 30.0 / live.run.control_dt  # stopped
    with transaction(server.engine) as db:
        t = db.get(Trial, trial_id)
        assert (t.status, t.abort_reason) == ("aborted", "stopped on the other server")
        assert db.scalar(select(func.count()).where(Trial.retry_of_id == trial_id)) == 1


@SQLITE_ONLY
def test_admin_live_shows_the_copilots_latency_and_stutters(
    client: TestClient, server: DiscoServer
) -> None:
    _login(client)
    disco = {"label": "DiSCo", "copilot": "disco", "gamma": 0.3, "rho": 0.5, "beta": 0.0}
    study_id = _study(server, conditions=[disco], time_limit_s=30.0)
    token, p, live = _at_trial(client, server, study_id)
    sid = live.session_id
    with client.websocket_connect(f"/input/{token}") as ws:
        ws.send_text(_frame(0, axes=[0.0, 0.0, 0.0, -0.5]))
        assert client.post(f"{p}/api/begin").status_code == 200
        deadline = time.monotonic() + WAIT_S
        seq, row = 1, None
        while time.monotonic() < deadline:  # until a plan has played for a few frames
            ws.send_text(_frame(seq, axes=[0.0, 0.0, 0.0, -0.5]))
            seq += 1
            if live.run is not None and live.run.copilot_stats.plans >= 2:
                row = next(
                    r
                    for r in client.get("/api/admin/live").json()["sessions"]
                    if r["session_id"] == sid
                )
                break
            time.sleep(0.05)
        assert row is not None, live.run
        run = row["run"]
        assert run["condition"] == "DiSCo" and run["copilot"] == "disco"
        stats = run["copilot_stats"]
        assert stats["latency_ms"] > 0 and stats["plans"] >= 2
        assert 0 < stats["latency_p50_ms"] <= stats["latency_p99_ms"]
        assert stats["stutters"] >= 0 and stats["warmup_frames"] >= 1  # D frames before a plan
        assert stats["plans_used"] >= 2 and stats["frames"] >= stats["warmup_frames"]
        assert row["copilot_text"].endswith(")") and " ms (p50 " in row["copilot_text"]
        page = client.get("/admin/live").text
        assert "<th>copilot</th>" in page and " ms (p50 " in page and "warm-up" in page
        r = client.post(
            f"/api/admin/sessions/{sid}/abort",
            json={"reason": "test over"},
            headers={"x-csrf-token": _login(client)},
        )
        assert r.status_code == 200
        deadline = time.monotonic() + WAIT_S
        while live.busy and time.monotonic() < deadline:
            ws.send_text(_frame(seq))
            seq += 1
            time.sleep(0.02)
    assert live.run.status == "aborted"
    assert live.run.stutters == live.run.copilot_stats.stutters


def test_copilot_stats_count_each_plan_once() -> None:
    from app.live import CopilotStats
    from study.runner import CopilotFrame

    stats = CopilotStats(window=3)
    assert stats.summary()["latency_ms"] is None and stats.summary()["latency_p50_ms"] is None
    stats.record(CopilotFrame(warmup=True, counters={"warmup_frames": 1, "stutters": 0}))
    for frame, (latency, plan) in enumerate([(10.0, 0), (10.0, 0), (30.0, 6), (20.0, 12)]):
        counters = {"warmup_frames": 1, "stutters": frame // 3, "plans_used": plan // 6 + 1}
        stats.record(CopilotFrame(latency_ms=latency, plan_frame=plan, counters=counters))
    s = stats.summary()
    assert s["plans"] == 3 and s["latency_ms"] == 20.0 and s["latency_p50_ms"] == 20.0
    assert s["frames"] == 5 and s["warmup_frames"] == 1 and s["stutters"] == 1
    stats.record(CopilotFrame(latency_ms=40.0, plan_frame=18))  # the window keeps 3
    assert stats.summary()["latency_p50_ms"] == 30.0
    bare = CopilotStats()  # a copilot without counters: the flags are counted
    for stutter in (True, False, True):
        bare.record(CopilotFrame(latency_ms=1.0, stutter=stutter))
    assert bare.summary()["stutters"] == 2 and bare.summary()["plans"] == 3


# ----------------------------------------------------------------------------- flood
GARBAGE = [
    "not json at all",
    '{"seq": 1, "t": NaN, "axes": [NaN, 0], "buttons": [], "device": "gamepad"}',
    '{"seq": 2, "t": 1, "axes": [Infinity], "buttons": [], "device": "gamepad"}',
    '{"seq": 3, "t": 1, "axes": [5, -7], "buttons": [], "device": "gamepad"}',
    '{"seq": "x", "t": 1, "axes": [], "buttons": [], "device": "gamepad"}',
    '{"seq": 4, "t": 1, "axes": [], "buttons": [], "device": "joystick"}',
    "[" * 5000,
    "x" * 10_000,
    "{}",
    "null",
]


def test_garbage_nan_and_floods_leave_the_loop_at_10_hz(tmp_path: Path) -> None:
    server = build_server(_settings(tmp_path, countdown_s=0.1, input_grace_s=30.0))
    # the view at one batch a period: this test is about the input path, and on two cores shared
    # with another test file the 40 Hz viewer's CPU would be measured too (the frames counted
    # here are those that reached the server, whose threads share the cores with everything)
    study_id = _study(server, time_limit_s=4.0, view={"update_hz": 10})
    token = add_participant(server.engine, study_id).token
    http = ThreadedUvicorn(create_app(server))
    stop = threading.Event()
    sent = [0]

    def flood(kind: int) -> None:
        try:
            with connect(f"ws://127.0.0.1:{http.port}/input/{token}", max_size=None) as ws:
                i = 0
                while not stop.is_set():
                    if kind == 0:
                        ws.send(GARBAGE[i % len(GARBAGE)])
                    elif kind == 1:
                        ws.send(_frame(i))  # valid, far too fast
                    else:
                        ws.send(b"\x00\xff" * 1500)  # binary junk
                    i += 1
                    sent[0] += 1
        except Exception:
            pass  # the server may close a flooding socket: that is allowed

    try:
        with TestClient(create_app(server), base_url="http://127.0.0.1:8000") as c:
            p = f"/p/{token}"
            c.post(f"{p}/consent", data={"agree": "yes"})
            c.post(f"{p}/demographics", data={"age": ""})
            c.post(f"{p}/instructions")
            threads = [threading.Thread(target=flood, args=(k % 3,)) for k in range(4)]
            for t in threads:
                t.start()
            time.sleep(0.3)
            live = server.manager.lookup(token)
            assert live is not None
            assert live.channel.connections >= 1
            assert c.post(f"{p}/api/begin").status_code == 200
            deadline = time.monotonic() + WAIT_S
            while (live.run.frames < 3) and time.monotonic() < deadline:
                time.sleep(0.01)
            f0, t0 = live.run.frames, time.monotonic()
            time.sleep(2.0)
            f1, t1 = live.run.frames, time.monotonic()
            stop.set()
            for t in threads:
                t.join(10)
            deadline = time.monotonic() + WAIT_S
            while live.busy and time.monotonic() < deadline:
                time.sleep(0.05)
    finally:
        stop.set()
        http.stop()
        server.manager.shutdown()
    rate = (f1 - f0) / (t1 - t0)
    stats = live.channel.stats()
    print(
        f"control periods/s under flood: {rate:.2f}; frames sent {sent[0]}, accepted "
        f"{stats.received}, dropped {stats.dropped}; late periods {live.run.late_frames}, "
        f"max gap {live.run.max_gap_s:.3f} s"
    )
    assert sum(stats.dropped.values()) > 100, stats  # the garbage was seen and dropped
    assert rate >= 8.0, f"the loop ran at {rate:.2f} control periods/s under flood"
    assert live.run.status == "completed", live.run
    with transaction(server.engine) as db:
        t = db.scalar(select(Trial).where(Trial.is_practice.is_(False)))
        assert t.status == "completed", (t.status, t.abort_reason)


def test_a_lost_connection_aborts_the_trial_and_it_is_rerun_later(
    client: TestClient, server: DiscoServer
) -> None:
    study_id = _study(server, time_limit_s=30.0)
    token, p, live = _at_trial(client, server, study_id)
    first = client.get(f"{p}/api/status").json()["trial_id"]
    # The pad holds the brake (right stick down) so the car stops and the trial cannot end by
    # itself (a crash, a goal) before the disconnect is noticed, however slow the machine is.
    brake = [0.0, 0.0, 0.0, 1.0]
    with client.websocket_connect(f"/input/{token}") as ws:
        ws.send_text(_frame(0, axes=brake))
        client.post(f"{p}/api/begin")
        deadline = time.monotonic() + WAIT_S
        seq = 1
        while (live.run is None or live.run.frames < 3) and time.monotonic() < deadline:
            ws.send_text(_frame(seq, axes=brake))
            seq += 1
            time.sleep(0.02)
    # the page is gone: after the grace period the trial is recorded as aborted
    deadline = time.monotonic() + WAIT_S
    while live.busy and time.monotonic() < deadline:
        time.sleep(0.05)
    assert live.run.status == "aborted" and live.run.reason == "disconnect", live.run
    s = client.get(f"{p}/api/status").json()
    assert s["state"] == "trial" and s["trial_id"] != first, (first, s)  # the re-run is next
    page = client.get(p).text
    assert "will be repeated" in page, page[-1500:]
    with transaction(server.engine) as db:
        rerun = db.get(Trial, s["trial_id"])
        assert rerun.retry_of_id == first and rerun.status == "pending"


def test_a_restart_records_trials_a_dead_process_left_running(db_url: str, tmp_path: Path) -> None:
    import subprocess
    import sys

    from study.session.flow import Flow

    first = build_server(_settings(tmp_path, db_url))
    study_id = _study(first, practice={"duration_s": 0})
    cred = add_participant(first.engine, study_id)
    flow: Flow = first.flow
    sid = flow.open_session(cred.participant_id).session_id
    flow.consent(sid, True)
    flow.submit_demographics(sid, {})
    flow.acknowledge_instructions(sid)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    plan = flow.start(sid, flow.prepare(sid), runner=f"{socket.gethostname()}:{dead}")
    first.engine.dispose()
    again = build_server(_settings(tmp_path, db_url))
    assert again.recovered == [plan.trial_id]
    with transaction(again.engine) as db:
        t = db.get(Trial, plan.trial_id)
        assert t.status == "aborted" and t.abort_reason == "server crash"


@SQLITE_ONLY
def test_admin_runs_bots_as_a_pilot_and_analyses_their_data(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    study_id = _study(
        server,
        conditions=[{"label": "No Copilot"}, {"label": "No Copilot again"}],
        trials_per_condition=2,
        time_limit_s=2.0,
    )
    r = client.post(f"/admin/studies/{study_id}/bots", data={"csrf": csrf, "n": "2"})
    assert r.status_code == 200
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        jobs = client.get(f"/api/admin/jobs?study={study_id}").json()
        if jobs and not jobs[0]["running"]:
            break
        time.sleep(0.2)
    assert jobs[0]["returncode"] == 0, jobs[0]["output"]
    detail = client.get(f"/api/admin/studies/{study_id}").json()
    bots = [p for p in detail["participants"] if p["is_bot"]]
    assert len(bots) == 2 and all(p["state"] == "done" for p in bots)
    assert "bot" in client.get(f"/admin/studies/{study_id}").text
    csv = client.get(f"/admin/studies/{study_id}/export.csv?include_pilot=true").text
    assert len(csv.strip().splitlines()) == 1 + 2 * 4
    page = client.get(f"/admin/studies/{study_id}/analysis?include_pilot=true")
    assert page.status_code == 200 and 'id="report"' in page.text, page.text[-2000:]
    assert "Kruskal" in page.text
    md = client.get(f"/admin/studies/{study_id}/analysis?include_pilot=true&download=true")
    assert md.headers["content-disposition"].startswith("attachment")
