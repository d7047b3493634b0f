"""Recruitment links and withdrawal: the open link (one participant per platform id, also for
visits at the same moment; the cap; missing or bad parameters; the stored parameters; the
cookie without an id parameter), ``open_link`` from ``disco study create``, the completion
redirect only once the last answer is stored, the screen-out redirect, withdrawing from the
page (a live trial stopped) and from the CLI in both modes, the audit events, and exports,
analysis and balancing without the withdrawn. The database paths run on SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import io
import json
import re
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import uvicorn
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.server import DiscoServer, ServerSettings, build_server, create_app
from study.config import StudyConfig
from study.db import (
    current_revision,
    downgrade,
    head_revision,
    open_database,
    transaction,
    upgrade,
)
from study.errors import DatabaseError, StudyConfigError, StudyFullError
from study.export import long_table, participant_table
from study.models import (
    Event,
    Participant,
    Response,
    Study,
    StudySession,
    Trajectory,
    Trial,
)
from study.recruitment import enter_by_link, withdraw_participant, withdrawn_marker
from study.runner import ScriptedInput
from study.session.flow import Flow
from study.session.trials import run_next_trial
from study.store import add_participant, create_study, update_study
from study.testing import LineWorld
from tests.harness import ThreadedUvicorn

PROLIFIC = {
    "open_link": True,
    "participant_id_param": "PROLIFIC_PID",
    "store_params": ["STUDY_ID", "SESSION_ID"],
    "completion_url": "https://app.prolific.com/submissions/complete",
    "completion_code": "C0DE42",
    "screenout_url": "https://app.prolific.com/submissions/complete?cc=SCREENED",
}
ECE = {"ease": "4", "control": "3", "effect": "5"}
WAIT_S = 60.0
PASSWORD = "recruit-test-password"
WITHDRAWAL_KINDS = ("participant-withdrawn", "participant-deleted")


def _config(
    withdrawal: str = "delete", time_limit_s: float = 30.0, **recruitment: Any
) -> StudyConfig:
    return StudyConfig.parse(
        {
            "task": "intersection",
            "conditions": [{"label": "A"}],
            "trials_per_condition": 1,
            "time_limit_s": time_limit_s,
            "practice": {"duration_s": 0},
            "demographics": [],
            "corruption": {"kind": "none"},
            "questionnaires": {"nasa_tlx": "never"},
            "consent": {"withdrawal": withdrawal},
            "recruitment": recruitment or PROLIFIC,
            "seed": 3,
        }
    )


def _slug(engine: Any, study_id: int) -> str:
    with transaction(engine) as db:
        slug = db.get(Study, study_id).open_slug
    assert slug
    return slug


@pytest.fixture(scope="module")
def server(module_db_url: str, tmp_path_factory: pytest.TempPathFactory) -> DiscoServer:
    tmp = tmp_path_factory.mktemp("recruit")
    settings = ServerSettings(
        database_url=module_db_url,
        admin_password=PASSWORD,
        admin_file=tmp / "admin.json",
        countdown_s=0.2,
        demo_studies=False,
        view_port=0,
        max_live=0,
    )
    return build_server(settings)


@pytest.fixture(scope="module")
def client(server: DiscoServer) -> Iterator[TestClient]:
    with TestClient(create_app(server), base_url="http://127.0.0.1:8000") as c:
        yield c


def _login(c: TestClient) -> None:
    page = c.get("/admin/login")
    csrf = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)
    r = c.post("/admin/login", data={"csrf": csrf, "password": PASSWORD}, follow_redirects=False)
    assert r.status_code == 303, r.text


def _enter(c: TestClient, slug: str, **params: str) -> str:
    """Visit the open link; returns the participant page it sends to."""
    r = c.get(f"/s/{slug}", params=params, follow_redirects=False)
    assert r.status_code == 303, r.text
    assert r.headers["location"].startswith("/p/")
    return r.headers["location"]


def _to_questionnaire(c: TestClient, server: DiscoServer, page: str) -> int:
    """Consent, instructions and the one trial (LineWorld, a few frames); returns the trial id."""
    assert c.post(f"{page}/consent", data={"agree": "yes"}).status_code == 200
    assert c.post(f"{page}/instructions").status_code == 200
    live = server.manager.lookup(page.removeprefix("/p/"))
    assert live is not None
    run_next_trial(
        server.flow,
        live.session_id,
        ScriptedInput([[1.0, 0.0]]),
        env_factory=lambda task: LineWorld(),
    )
    view = server.flow.view(live.session_id)
    assert view.state == "questionnaire" and view.trial is not None
    return view.trial.trial_id


# ----------------------------------------------------------------------------- config
def test_the_recruitment_config_is_checked_when_it_is_read() -> None:
    r = _config().recruitment
    assert r.completion_target() == "https://app.prolific.com/submissions/complete?cc=C0DE42"
    r = _config(
        open_link=True, completion_url="https://x.org/done?a=1", completion_code="A-1"
    ).recruitment
    assert r.completion_target() == "https://x.org/done?a=1&cc=A-1"
    r = _config(completion_url="https://x.org/end/{code}/", completion_code="Z9").recruitment
    assert r.completion_target() == "https://x.org/end/Z9/"
    assert _config(completion_url="http://localhost:9/ok").recruitment.completion_target()
    bad = [
        ({"completion_url": "http://example.org/done"}, "https://"),
        ({"screenout_url": "javascript:alert(1)"}, "screenout_url"),
        ({"completion_url": "https://x.org/{code}"}, "completion_code is not given"),
        ({"completion_url": "https://x.org/{id}", "completion_code": "A"}, "braces"),
        ({"participant_id_param": "PROLIFIC PID"}, "participant_id_param"),
        ({"store_params": ["ok", "not ok"]}, "not URL parameter names"),
        ({"completion_code": "has space"}, "completion_code"),
        ({"max_participants": 0}, "max_participants"),
        ({"participant_id_param": "P", "store_params": ["P"]}, "must not repeat"),
        ({"open_links": True}, "unknown field"),
    ]
    for fields, message in bad:
        with pytest.raises(StudyConfigError, match=re.escape(message)):
            _config(**fields)


# ----------------------------------------------------------------------------- the open link
def test_the_same_platform_id_returns_the_same_participant_and_session(
    client: TestClient, server: DiscoServer
) -> None:
    study_id = create_study(server.engine, _config())
    slug = _slug(server.engine, study_id)
    page = _enter(client, slug, PROLIFIC_PID="pid-a", STUDY_ID="st1", SESSION_ID="se1", x="y")
    assert "I agree" in client.get(page).text
    assert _enter(client, slug, PROLIFIC_PID="pid-a") == page  # same id: same page
    other = _enter(client, slug, PROLIFIC_PID="pid-b")
    assert other != page
    _login(client)
    admin = client.get(f"/admin/studies/{study_id}").text
    assert f'id="open-link">http://127.0.0.1:8000/s/{slug}<' in admin  # the request's address
    with transaction(server.engine) as db:
        rows = {
            p.external_id: p
            for p in db.scalars(select(Participant).where(Participant.study_id == study_id))
        }
        assert set(rows) == {"pid-a", "pid-b"}
        a = rows["pid-a"]
        assert a.source == "link" and a.recruitment == {"STUDY_ID": "st1", "SESSION_ID": "se1"}
        n = db.scalar(select(func.count()).where(StudySession.study_id == study_id))
        assert n == 1  # pid-b has not opened their page yet
    table = participant_table(server.engine, study_id)
    row = table[table["external_id"] == "pid-a"].iloc[0]
    assert row["source"] == "link" and json.loads(row["recruitment"])["SESSION_ID"] == "se1"


def test_bad_links_and_parameters_get_a_page_that_says_why(
    client: TestClient, server: DiscoServer
) -> None:
    study_id = create_study(server.engine, _config())
    slug = _slug(server.engine, study_id)
    r = client.get(f"/s/{slug}")
    assert r.status_code == 400 and "PROLIFIC_PID" in r.text
    assert client.get(f"/s/{slug}", params={"PROLIFIC_PID": ""}).status_code == 400
    r = client.get(f"/s/{slug}", params={"PROLIFIC_PID": "x" * 201})
    assert r.status_code == 400 and "not valid" in r.text
    assert client.get(f"/s/{slug}", params={"PROLIFIC_PID": "a\x01b"}).status_code == 400
    r = client.get(f"/s/{slug}", params={"PROLIFIC_PID": "ok", "STUDY_ID": " padded"})
    assert r.status_code == 400 and "STUDY_ID" in r.text
    assert client.get("/s/no-such-link").status_code == 404
    assert client.get("/s/" + "a" * 41).status_code == 404
    assert client.get("/s/bad%20slug").status_code == 404
    with transaction(server.engine) as db:
        assert db.scalar(select(func.count()).where(Participant.study_id == study_id)) == 0
    # a study without the link, and a link switched off, are not found
    closed = create_study(server.engine, _config(open_link=False))
    with transaction(server.engine) as db:
        assert db.get(Study, closed).open_slug is None
    update_study(server.engine, study_id, _config(**{**PROLIFIC, "open_link": False}))
    r = client.get(f"/s/{slug}", params={"PROLIFIC_PID": "ok"})
    assert r.status_code == 404 and "no longer open" in r.text
    update_study(server.engine, study_id, _config())  # on again: the same address
    assert _slug(server.engine, study_id) == slug
    _enter(client, slug, PROLIFIC_PID="ok")


def test_a_study_stored_before_recruitment_opens_its_link_with_sessions(db_url: str) -> None:
    """A study stored before ``[check]`` and ``[recruitment]`` existed, with sessions: turning
    its link on is an edit of ``[recruitment]`` only (the sections it lacks read as their
    defaults), not a refused change of ``check``."""
    engine = open_database(db_url)
    cfg = _config(open_link=False)
    study_id = create_study(engine, cfg)
    with transaction(engine) as db:
        study = db.get(Study, study_id)
        study.config = {k: v for k, v in study.config.items() if k not in ("check", "recruitment")}
    Flow(engine).open_session(add_participant(engine, study_id).participant_id)
    changed = update_study(engine, study_id, cfg.model_copy(update={"name": "renamed"}))
    assert changed == ["name"]
    assert update_study(engine, study_id, _config()) == ["name", "recruitment"]
    assert _slug(engine, study_id)


def test_without_an_id_parameter_a_cookie_keeps_the_visitor(
    server: DiscoServer, client: TestClient
) -> None:
    study_id = create_study(server.engine, _config(open_link=True))
    slug = _slug(server.engine, study_id)
    # more browsers (cookie jars) on the module's server; no lifespan: it would stop the server
    one = TestClient(create_app(server), base_url="http://127.0.0.1:8000")
    first = _enter(one, slug)
    assert _enter(one, slug) == first  # the cookie (scoped to the link) brings them back
    cookie = one.get(f"/s/{slug}", follow_redirects=False).headers["set-cookie"].lower()
    assert "httponly" in cookie and f"path=/s/{slug.lower()}" in cookie
    two = TestClient(create_app(server), base_url="http://127.0.0.1:8000")
    assert _enter(two, slug) != first


def test_the_cap_closes_the_link_to_new_participants_only(
    client: TestClient, server: DiscoServer
) -> None:
    study_id = create_study(server.engine, _config(**{**PROLIFIC, "max_participants": 2}))
    slug = _slug(server.engine, study_id)
    add_participant(server.engine, study_id)  # an admin-made participant is not counted
    first = _enter(client, slug, PROLIFIC_PID="c1")
    _enter(client, slug, PROLIFIC_PID="c2")
    r = client.get(f"/s/{slug}", params={"PROLIFIC_PID": "c3"})
    assert r.status_code == 403 and "This study is full" in r.text
    assert _enter(client, slug, PROLIFIC_PID="c1") == first  # those already in keep their place
    withdraw_participant(server.engine, study_id, "c2")  # a withdrawn one frees their place
    _enter(client, slug, PROLIFIC_PID="c3")
    with pytest.raises(StudyFullError):
        enter_by_link(server.engine, slug, "c4", {})


def test_visits_at_the_same_moment_make_one_participant_and_one_session(
    server: DiscoServer,
) -> None:
    """Real HTTP requests on threads, released together, on SQLite and on PostgreSQL."""
    study_id = create_study(server.engine, _config())
    slug = _slug(server.engine, study_id)
    app = create_app(server)  # no lifespan: its end would shut the module's server down
    http = ThreadedUvicorn(app, uvicorn.Config(app, log_level="warning", lifespan="off"))
    n = 6
    barrier = threading.Barrier(n)
    results: list[Any] = [None] * n

    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *args: Any) -> None:
            return None

    opener = urllib.request.build_opener(NoRedirect)

    def get(url: str) -> tuple[int, str]:
        try:
            with opener.open(url, timeout=WAIT_S) as r:
                return r.status, r.headers.get("location", "")
        except urllib.error.HTTPError as exc:
            return exc.code, exc.headers.get("location", "")

    def visit(i: int, url: str) -> None:
        barrier.wait()
        results[i] = get(url)

    try:
        for round_ in ("same-pid", "other"):
            threads = [
                threading.Thread(
                    target=visit, args=(i, f"{http.url}/s/{slug}?PROLIFIC_PID={round_}")
                )
                for i in range(n)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join(WAIT_S)
            assert all(code == 303 for code, _ in results), results
            assert len({loc for _, loc in results}) == 1  # one participant page for one id
        page = results[0][1]
        threads = [threading.Thread(target=visit, args=(i, f"{http.url}{page}")) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(WAIT_S)
        assert all(code == 200 for code, _ in results), results
    finally:
        http.stop()
    with transaction(server.engine) as db:
        ids = list(
            db.scalars(select(Participant.external_id).where(Participant.study_id == study_id))
        )
        sessions = db.scalar(select(func.count()).where(StudySession.study_id == study_id))
    assert sorted(ids) == ["other", "same-pid"]
    assert sessions == 1  # six first openings of one page at once: one session, one slot


def test_disco_study_create_prints_the_open_link(run_cli: Any, tmp_path: Path, db_url: str) -> None:
    online = tmp_path / "online.toml"
    online.write_text(
        'task = "intersection"\n[recruitment]\nopen_link = true\n'
        'participant_id_param = "PROLIFIC_PID"\n',
        encoding="utf-8",
    )
    lab = tmp_path / "lab.toml"
    lab.write_text('task = "intersection"\n', encoding="utf-8")
    code, out, err = run_cli("study", "create", "--config", str(online), "--db", db_url)
    assert code == 0, err
    made = json.loads(out)
    assert re.fullmatch(r"/s/[A-Za-z0-9_-]{16}", made["open_link"])
    assert made["open_link"] == f"/s/{_slug(open_database(db_url), made['study_id'])}"
    code, out, err = run_cli("study", "create", "--config", str(lab), "--db", db_url)
    assert code == 0 and "open_link" not in json.loads(out)


# ----------------------------------------------------------------------------- redirects
def test_the_completion_redirect_comes_only_after_the_last_answer(
    client: TestClient, server: DiscoServer
) -> None:
    study_id = create_study(server.engine, _config())
    page = _enter(client, _slug(server.engine, study_id), PROLIFIC_PID="done-1")
    trial_id = _to_questionnaire(client, server, page)
    target = "https://app.prolific.com/submissions/complete?cc=C0DE42"
    before = client.get(page).text
    assert 'id="questionnaire"' in before
    assert "C0DE42" not in before and "refresh" not in before  # not before the answers
    r = client.post(
        f"{page}/answers", data={"trial_id": str(trial_id), **ECE}, follow_redirects=False
    )
    assert r.status_code == 303 and r.headers["location"] == page  # a form never leaves the site
    done = client.get(page).text
    assert 'id="completion-code">C0DE42<' in done
    assert f'<meta http-equiv="refresh" content="5; url={target}">' in done
    assert f'id="continue" href="{target}"' in done
    with transaction(server.engine) as db:
        answered = db.scalar(select(func.count()).where(Response.trial_id == trial_id))
    assert answered == len(ECE)  # committed before the page that redirects was rendered
    # a participant made on the admin page (a lab session) gets the plain end page
    lab = add_participant(server.engine, study_id).token
    lab_trial = _to_questionnaire(client, server, f"/p/{lab}")
    client.post(f"/p/{lab}/answers", data={"trial_id": str(lab_trial), **ECE})
    plain = client.get(f"/p/{lab}").text
    assert "Thank you" in plain and "C0DE42" not in plain and "refresh" not in plain


def test_declining_consent_or_a_failed_check_redirects_to_the_screenout_url(
    client: TestClient, server: DiscoServer
) -> None:
    study_id = create_study(server.engine, _config())
    slug = _slug(server.engine, study_id)
    screen = "https://app.prolific.com/submissions/complete?cc=SCREENED"
    page = _enter(client, slug, PROLIFIC_PID="decline-1")
    client.post(f"{page}/consent", data={"agree": "no"})
    text = client.get(page).text
    assert f'content="5; url={screen}"' in text and f'href="{screen}"' in text
    assert "C0DE42" not in text
    # the pre-study check ends a session as "screened out: ..."
    page = _enter(client, slug, PROLIFIC_PID="check-1")
    sid = server.manager.attach(page.removeprefix("/p/")).session_id
    server.flow.end_session(sid, reason="screened out: no gamepad found", actor="participant")
    assert f'url={screen}"' in client.get(page).text
    # a session the experimenter ended has no redirect
    page = _enter(client, slug, PROLIFIC_PID="ended-1")
    sid = server.manager.attach(page.removeprefix("/p/")).session_id
    server.flow.end_session(sid, reason="fire alarm")
    text = client.get(page).text
    assert "The session has ended" in text and "refresh" not in text
    # no screenout_url configured: today's page
    other = create_study(server.engine, _config(**{**PROLIFIC, "screenout_url": None}))
    page = _enter(client, _slug(server.engine, other), PROLIFIC_PID="decline-2")
    client.post(f"{page}/consent", data={"agree": "no"})
    assert "refresh" not in client.get(page).text


# ----------------------------------------------------------------------------- withdrawal
def _rows(engine: Any, study_id: int) -> dict[str, int]:
    with transaction(engine) as db:
        sessions = select(StudySession.id).where(StudySession.study_id == study_id)
        trials = select(Trial.id).where(Trial.session_id.in_(sessions))
        return {
            "sessions": db.scalar(select(func.count()).select_from(sessions.subquery())),
            "trials": db.scalar(select(func.count()).select_from(trials.subquery())),
            "trajectories": db.scalar(select(func.count()).where(Trajectory.trial_id.in_(trials))),
            "responses": db.scalar(select(func.count()).where(Response.session_id.in_(sessions))),
        }


@pytest.mark.parametrize("mode", ["delete", "keep"])
def test_a_participant_withdraws_from_the_page(
    client: TestClient, server: DiscoServer, mode: str
) -> None:
    study_id = create_study(server.engine, _config(withdrawal=mode))
    slug = _slug(server.engine, study_id)
    stays = _enter(client, slug, PROLIFIC_PID="stays")
    trial = _to_questionnaire(client, server, stays)
    client.post(f"{stays}/answers", data={"trial_id": str(trial), **ECE})
    page = _enter(client, slug, PROLIFIC_PID="leaves")
    trial = _to_questionnaire(client, server, page)
    client.post(f"{page}/answers", data={"trial_id": str(trial), **ECE})
    assert len(long_table(server.engine, study_id)) == 2
    before = _rows(server.engine, study_id)
    assert before == {"sessions": 2, "trials": 2, "trajectories": 2, "responses": 6}
    assert f'href="{page}/withdraw" id="withdraw"' in client.get(page).text
    form = client.get(f"{page}/withdraw").text
    wording = "everything you have given in this study is deleted" if mode == "delete" else "kept"
    assert wording in form and 'id="confirm-withdraw"' in form
    # the participant's form protection: a cross-site POST is refused
    r = client.post(f"{page}/withdraw", headers={"origin": "https://evil.example"})
    assert r.status_code == 403
    r = client.post(f"{page}/withdraw", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == page
    shown = client.get(page)
    assert shown.status_code == 200 and "You have withdrawn" in shown.text
    assert "Withdraw from the study" not in shown.text
    assert client.get(f"{page}/api/status").status_code == 410
    assert client.post(f"{page}/withdraw").status_code == 200  # again: nothing more to do
    revisit = client.get(f"/s/{slug}", params={"PROLIFIC_PID": "leaves"})
    assert revisit.status_code == 200 and "You have withdrawn" in revisit.text
    after = _rows(server.engine, study_id)
    if mode == "delete":
        assert after == {"sessions": 1, "trials": 1, "trajectories": 1, "responses": 3}
    else:
        assert after == before
    with transaction(server.engine) as db:
        p = db.scalar(
            select(Participant).where(Participant.study_id == study_id, Participant.code == "P002")
        )
        assert p.withdrawn_at is not None
        if mode == "delete":
            assert p.external_id == withdrawn_marker("leaves") and p.recruitment is None
        else:
            assert p.external_id == "leaves"
        events = list(
            db.scalars(
                select(Event).where(Event.study_id == study_id, Event.kind.in_(WITHDRAWAL_KINDS))
            )
        )
    kind = "participant-deleted" if mode == "delete" else "participant-withdrawn"
    assert [(e.kind, e.actor, e.session_id) for e in events] == [(kind, "participant", None)]
    assert events[0].detail["participant"] == "P002" and events[0].detail["mode"] == mode
    # exports and the analysis leave the withdrawn participant out
    trials = long_table(server.engine, study_id, include_pilot=True)
    assert list(trials["participant"]) == ["P001"]
    assert list(participant_table(server.engine, study_id, include_pilot=True)["participant"]) == [
        "P001"
    ]
    _login(client)
    exported = client.get(f"/admin/studies/{study_id}/export.csv", params={"include_pilot": 1})
    assert exported.status_code == 200
    assert [row["participant"] for row in csv.DictReader(io.StringIO(exported.text))] == ["P001"]
    analysis = client.get(f"/admin/studies/{study_id}/analysis", params={"include_pilot": 1})
    assert "1 trial rows in the long table" in analysis.text  # the analysis reads one session
    # balancing: the withdrawn participant's completed session no longer counts
    newcomer = _enter(client, slug, PROLIFIC_PID="newcomer")
    sid = server.manager.attach(newcomer.removeprefix("/p/")).session_id
    with transaction(server.engine) as db:
        assert db.get(StudySession, sid).participant_index == 1


def test_withdrawing_stops_a_live_trial(client: TestClient, server: DiscoServer) -> None:
    study_id = create_study(server.engine, _config())
    page = _enter(client, _slug(server.engine, study_id), PROLIFIC_PID="live-1")
    token = page.removeprefix("/p/")
    client.post(f"{page}/consent", data={"agree": "yes"})
    client.post(f"{page}/instructions")
    live = server.manager.lookup(token)
    assert live is not None
    frame = {"t": 0.0, "axes": [0.0, 0.0, 0.0, 1.0], "buttons": [], "device": "gamepad"}
    with client.websocket_connect(f"/input/{token}") as ws:
        ws.send_text(json.dumps({**frame, "seq": 0}))
        assert client.post(f"{page}/api/begin").status_code == 200
        seq, deadline = 1, time.monotonic() + WAIT_S
        while time.monotonic() < deadline and not (live.run and live.run.frames >= 3):
            ws.send_text(json.dumps({**frame, "seq": seq, "t": float(seq)}))
            seq += 1
            time.sleep(0.02)
        assert live.busy
        assert client.post(f"{page}/withdraw", follow_redirects=False).status_code == 303
        deadline = time.monotonic() + WAIT_S
        while live.busy and time.monotonic() < deadline:
            time.sleep(0.02)
    assert not live.busy and live.run is not None and live.run.status != "completed"
    assert server.manager.lookup(token) is None  # forgotten: the next request asks the database
    assert "You have withdrawn" in client.get(page).text
    assert _rows(server.engine, study_id)["sessions"] == 0  # deleted, the aborted trial too


def test_a_deletion_elsewhere_stops_the_live_trial_here(
    client: TestClient, server: DiscoServer
) -> None:
    """``disco participant delete`` (another process) while the trial runs on this server: the
    rows are gone, not aborted, and the next lease renewal's reconcile stops the trial (long
    before its time limit, which is longer than the wait)."""
    study_id = create_study(server.engine, _config(withdrawal="delete", time_limit_s=600.0))
    page = _enter(client, _slug(server.engine, study_id), PROLIFIC_PID="live-cli")
    token = page.removeprefix("/p/")
    client.post(f"{page}/consent", data={"agree": "yes"})
    client.post(f"{page}/instructions")
    live = server.manager.lookup(token)
    assert live is not None
    frame = {"t": 0.0, "axes": [0.0, 0.0, 0.0, 1.0], "buttons": [], "device": "gamepad"}
    with client.websocket_connect(f"/input/{token}") as ws:
        ws.send_text(json.dumps({**frame, "seq": 0}))
        assert client.post(f"{page}/api/begin").status_code == 200
        seq, deadline = 1, time.monotonic() + WAIT_S
        while time.monotonic() < deadline and not (live.run and live.run.frames >= 3):
            ws.send_text(json.dumps({**frame, "seq": seq, "t": float(seq)}))
            seq += 1
            time.sleep(0.02)
        assert live.busy
        withdraw_participant(server.engine, study_id, "live-cli", actor="admin")
        assert _rows(server.engine, study_id)["sessions"] == 0
        server.after_renewal()
        assert server.manager.lookup(token) is None  # forgotten at once
        deadline = time.monotonic() + WAIT_S
        while live.busy and time.monotonic() < deadline:
            ws.send_text(json.dumps({**frame, "seq": seq, "t": float(seq)}))
            seq += 1
            time.sleep(0.02)
        assert not live.busy, "the deleted participant's trial still runs"
    assert live.run is not None and live.run.status != "completed"
    assert _rows(server.engine, study_id)["sessions"] == 0
    assert "You have withdrawn" in client.get(page).text


def test_a_withdrawal_from_the_cli_shows_on_the_participants_page(
    client: TestClient, server: DiscoServer
) -> None:
    """Withdrawn in another process (``disco participant withdraw``, mode keep) while this server
    holds the session: the participant's page says so, and the server forgets the session."""
    study_id = create_study(server.engine, _config(withdrawal="keep"))
    page = _enter(client, _slug(server.engine, study_id), PROLIFIC_PID="cli-keep")
    assert "consent" in client.get(page).text.lower()
    assert server.manager.lookup(page.removeprefix("/p/")) is not None
    withdraw_participant(server.engine, study_id, "cli-keep", actor="admin")
    assert "You have withdrawn" in client.get(page).text
    assert server.manager.lookup(page.removeprefix("/p/")) is None


def test_the_experimenter_withdraws_and_deletes_from_the_cli(run_cli: Any, db_url: str) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, _config(withdrawal="keep"))
    flow = Flow(engine)
    creds = [add_participant(engine, study_id) for _ in range(2)]
    for cred in creds:
        sid = flow.open_session(cred.participant_id).session_id
        flow.consent(sid, True)
        flow.acknowledge_instructions(sid)
        run_next_trial(flow, sid, ScriptedInput([[1.0, 0.0]]), env_factory=lambda t: LineWorld())
        trial = flow.view(sid).trial
        flow.submit_answers(sid, trial.trial_id, {"ease": 4, "control": 3, "effect": 5})
    code, out, err = run_cli(
        "participant", "withdraw", "--study", str(study_id), "P001", "--db", db_url
    )
    assert code == 0, err
    got = json.loads(out)
    assert isinstance(got.pop("session_id"), int)
    assert got == {
        "study_id": study_id,
        "participant": "P001",
        "mode": "keep",  # the study's [consent] withdrawal
        "already_withdrawn": False,
    }
    assert _rows(engine, study_id)["trials"] == 2  # kept
    assert list(long_table(engine, study_id)["participant"]) == ["P002"]
    # delete after keep deletes
    code, out, err = run_cli(
        "participant", "delete", "--study", str(study_id), "P001", "--db", db_url
    )
    assert code == 0 and json.loads(out)["mode"] == "delete", err
    assert _rows(engine, study_id) == {
        "sessions": 1,
        "trials": 1,
        "trajectories": 1,
        "responses": 3,
    }
    code, out, err = run_cli(
        "participant", "delete", "--study", str(study_id), "P001", "--db", db_url
    )
    assert code == 0 and json.loads(out)["already_withdrawn"] is True
    code, out, err = run_cli(
        "participant", "delete", "--study", str(study_id), "P999", "--db", db_url
    )
    assert code == 2 and "no participant with code (or platform id) 'P999'" in err
    assert "Traceback" not in err
    code, out, err = run_cli("participant", "withdraw", "--study", "999", "P001", "--db", db_url)
    assert code == 2 and "no study with id 999" in err
    big = str(2**70)  # no row can have it: a message, not the driver's overflow
    code, out, err = run_cli("participant", "delete", "--study", big, "P001", "--db", db_url)
    assert code == 2 and f"no study with id {big}" in err and "Traceback" not in err
    with transaction(engine) as db:
        events = [
            (e.kind, e.actor, e.detail["participant"], e.detail["mode"])
            for e in db.scalars(
                select(Event)
                .where(Event.study_id == study_id, Event.kind.in_(WITHDRAWAL_KINDS))
                .order_by(Event.id)
            )
        ]
    assert events == [
        ("participant-withdrawn", "admin", "P001", "keep"),
        ("participant-deleted", "admin", "P001", "delete"),
    ]


def test_migrating_below_0004_refuses_while_withdrawn_data_is_kept(db_url: str) -> None:
    """The schema before 0004 cannot mark a participant withdrawn: their kept session would be
    back in exports and analyses, so the downgrade refuses until it is deleted."""
    engine = open_database(db_url)
    study_id = create_study(engine, _config(withdrawal="keep"))
    flow = Flow(engine)
    for _ in range(2):
        flow.open_session(add_participant(engine, study_id).participant_id)
    withdraw_participant(engine, study_id, "P001")
    with pytest.raises(
        DatabaseError, match=r"withdrawn participant\(s\).*P001.*participant delete"
    ):
        downgrade(engine, "0003")
    assert current_revision(engine) == head_revision()  # nothing changed
    assert list(participant_table(engine, study_id)["participant"]) == ["P002"]
    withdraw_participant(engine, study_id, "P001", mode="delete")
    assert downgrade(engine, "0003") == "0003"
    assert upgrade(engine) == head_revision()


# ----------------------------------------------------------------------------- a real browser
def test_in_a_browser_declining_consent_lands_on_the_screenout_url(
    browser: Any, tmp_path: Path
) -> None:
    from app.bench_demos import InProcessServer

    app = InProcessServer(
        database_url=f"sqlite:///{tmp_path}/browser.db",
        admin_password="recruit-browser-pw",
        admin_file=tmp_path / "admin.json",
        max_live=0,
    )
    try:
        # the screen-out target: a page of this same server (http is allowed for 127.0.0.1)
        target = f"{app.base}/healthz?screened=yes"
        cfg = _config(**{**PROLIFIC, "screenout_url": target})
        study_id = create_study(app.server.engine, cfg)
        slug = _slug(app.server.engine, study_id)
        page = browser.new_page()
        page.goto(f"{app.base}/s/{slug}?PROLIFIC_PID=browser-1&STUDY_ID=s&SESSION_ID=t")
        assert "/p/" in page.url
        page.click("#decline")
        page.wait_for_selector("#continue")  # the end page, with its link to the target
        page.wait_for_url(target, timeout=WAIT_S * 1000)  # the meta refresh, no script
        assert "ok" in page.content()
        page.close()
    finally:
        app.stop()
