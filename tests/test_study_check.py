"""The pre-study check and the per-trial network columns, on SQLite and PostgreSQL: a passing
check moves on, a failing one says what to fix and allows another attempt, screens out with
``on_failure = "screen-out"`` or when the attempts are used up; the server judges the thresholds
itself (a report that claims a good network does not beat the server's measurement); bad posts
are 4xx; bots pass a synthetic check; the network columns are stored per trial and exported
right after the fixed 29 columns, and the analysis reads exports with and without them."""

from __future__ import annotations

import html
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pandas as pd
import pytest
from sqlalchemy import inspect, select, text
from websockets.sync.client import connect

from analysis.columns import AFTER_FIXED_COLUMNS, LONG_TABLE_COLUMNS, NETWORK_COLUMNS
from analysis.load import clean, read_long_table_csv
from app.server import DiscoServer, ServerSettings, build_server, create_app
from study.bots import run_bot_session
from study.db import (
    check_database,
    downgrade,
    head_revision,
    make_engine,
    open_database,
    transaction,
    upgrade,
)
from study.errors import NotAwaitingError
from study.export import long_table, participant_table, write_table
from study.models import Event, Study, StudySession, Trial
from study.runner import ScriptedInput
from study.session.check import (
    MIN_RTT_SAMPLES,
    SCREEN_OUT_PREFIX,
    CheckNetwork,
    CheckReport,
)
from study.session.flow import Flow
from study.session.trials import run_next_trial
from study.store import add_participant, create_study
from study.testing import LineWorld, quick_study
from tests.harness import ThreadedUvicorn

GOOD = CheckReport(
    secure_context=True, device="gamepad", moved=True, frame_rate_hz=60.0, measured_s=5.0
)
FAST = CheckNetwork(rtt_p50_ms=8.0, rtt_p95_ms=20.0, rtt_samples=10, clock_offset_ms=-3.0)
WAIT_S = 60.0


def _at_check(db_url: str, **check: Any) -> tuple[Flow, int]:
    engine = open_database(db_url)
    cfg = quick_study(check={"enabled": True, **check}, demographics=[])
    study_id = create_study(engine, cfg)
    flow = Flow(engine)
    sid = flow.open_session(add_participant(engine, study_id).participant_id).session_id
    flow.consent(sid, True)
    assert flow.view(sid).state == "check"
    return flow, sid


def _stored(flow: Flow, sid: int) -> StudySession:
    with transaction(flow.engine) as db:
        s = db.get(StudySession, sid)
        db.expunge(s)
        return s


def _events(flow: Flow, sid: int) -> list[str]:
    with transaction(flow.engine) as db:
        q = select(Event.kind).where(Event.session_id == sid).order_by(Event.id)
        return list(db.scalars(q))


def test_a_passing_check_is_stored_and_moves_on(db_url: str) -> None:
    flow, sid = _at_check(db_url)
    out = flow.submit_check(sid, GOOD, FAST)
    assert out.passed and out.failures == () and out.attempt == 1 and not out.screened_out
    assert out.state == flow.view(sid).state == "instructions"  # quick_study: no practice
    s = _stored(flow, sid)
    assert s.check_result["passed"] is True
    (attempt,) = s.check_result["attempts"]
    assert attempt["passed"] and attempt["failures"] == [] and not attempt["synthetic"]
    assert attempt["report"]["frame_rate_hz"] == 60.0 and attempt["network"]["rtt_p95_ms"] == 20.0
    assert "check-passed" in _events(flow, sid)
    with pytest.raises(NotAwaitingError, match="not the check"):
        flow.submit_check(sid, GOOD, FAST)  # once past it, the check is closed


def test_a_failure_says_what_to_fix_and_another_attempt_may_pass(db_url: str) -> None:
    flow, sid = _at_check(db_url, min_frame_rate_hz=50.0, max_attempts=3)
    insecure = GOOD.model_copy(update={"secure_context": False, "frame_rate_hz": 22.4})
    out = flow.submit_check(sid, insecure, FAST)
    assert not out.passed and not out.screened_out and out.attempts_left == 2
    by_code = {f.code: f.message for f in out.failures}
    assert set(by_code) == {"secure-context", "frame-rate"}
    assert "https://" in by_code["secure-context"] and "Chrome or Edge" in by_code["secure-context"]
    assert (
        "drew 22 frames per second" in by_code["frame-rate"]
        and "at least 50" in by_code["frame-rate"]
    )
    assert flow.view(sid).state == "check"
    still = GOOD.model_copy(update={"moved": False})
    out = flow.submit_check(sid, still, FAST)
    assert [f.code for f in out.failures] == ["device"] and out.attempts_left == 1
    assert "move a stick" in out.failures[0].message
    out = flow.submit_check(sid, GOOD, FAST)
    assert out.passed and flow.view(sid).state == "instructions"
    (row,) = participant_table(flow.engine, _stored(flow, sid).study_id).to_dict("records")
    assert row["check_passed"] is True and row["check_attempts"] == 3
    assert row["check_failures"] == "" and row["check_rtt_p95_ms"] == 20.0
    attempts = _stored(flow, sid).check_result["attempts"]
    assert [a["failures"] for a in attempts] == [["secure-context", "frame-rate"], ["device"], []]
    assert _events(flow, sid).count("check-failed") == 2


def test_the_server_judges_the_network_itself(db_url: str) -> None:
    flow, sid = _at_check(db_url, max_rtt_ms=100.0, max_clock_offset_ms=500.0)
    slow = CheckNetwork(rtt_p50_ms=90.0, rtt_p95_ms=240.0, rtt_samples=10, clock_offset_ms=0.0)
    out = flow.submit_check(sid, GOOD, slow)  # the page's own report is all good
    assert [f.code for f in out.failures] == ["network"]
    assert "round trip to the study server is 240 ms" in out.failures[0].message
    unmeasured = CheckNetwork(None, None, MIN_RTT_SAMPLES - 1, None)
    out = flow.submit_check(sid, GOOD, unmeasured)
    assert {f.code for f in out.failures} == {"network", "clock"}
    assert "could not be measured" in out.failures[0].message
    skewed = CheckNetwork(rtt_p50_ms=9.0, rtt_p95_ms=12.0, rtt_samples=10, clock_offset_ms=-900.0)
    out = flow.submit_check(sid, GOOD, skewed)
    assert [f.code for f in out.failures] == ["clock"] and "900 ms off" in out.failures[0].message
    assert out.screened_out  # the third failure of three attempts
    s = _stored(flow, sid)
    assert s.state == "done" and s.ended_early
    assert s.end_reason == f"{SCREEN_OUT_PREFIX} (clock)"


def test_screen_out_ends_the_session_at_the_first_failure(db_url: str) -> None:
    flow, sid = _at_check(db_url, on_failure="screen-out", devices=["spacemouse"])
    out = flow.submit_check(sid, GOOD, FAST)  # a gamepad moved; the study wants a SpaceMouse
    assert out.screened_out and out.state == "done" and out.attempts_left == 2
    assert "No SpaceMouse was seen moving (we saw only: gamepad)" in out.failures[0].message
    s = _stored(flow, sid)
    assert s.end_reason == "screened out: pre-study check failed (device)"
    assert flow.check_status(sid)["screened_out"] is True
    assert "session-ended" in _events(flow, sid)
    with pytest.raises(NotAwaitingError):
        flow.submit_check(sid, GOOD, FAST)


def test_a_bot_passes_a_synthetic_check(db_url: str) -> None:
    flow, sid = _at_check(db_url)
    with transaction(flow.engine) as db:  # make it a bot's session
        s = db.get(StudySession, sid)
        s.participant.is_bot = True
    view = run_bot_session(flow, sid)
    assert view.state == "done" and not view.ended_early
    s = _stored(flow, sid)
    assert s.check_result["passed"] and s.check_result["attempts"][0]["synthetic"] is True


def test_network_columns_are_stored_and_exported_after_the_fixed_29(
    db_url: str, tmp_path: Path, run_cli: Any
) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study(corruption={"kind": "none"}, demographics=[]))
    flow = Flow(engine)
    sid = flow.open_session(add_participant(engine, study_id).participant_id).session_id
    flow.consent(sid, True)
    flow.acknowledge_instructions(sid)
    measured = {
        "input_rtt_p50_ms": 12.5,
        "input_rtt_p95_ms": 31.0,
        "input_msgs_per_s": 99.4,
        "input_late_frames": 3,
    }
    run_next_trial(
        flow,
        sid,
        ScriptedInput([[1.0, 0.0]]),
        env_factory=lambda t: LineWorld(),
        network=lambda: measured,
    )
    with transaction(engine) as db:
        t = db.scalar(select(Trial).where(Trial.session_id == sid, Trial.status == "completed"))
        assert {k: getattr(t, k) for k in NETWORK_COLUMNS} == measured
    table = long_table(engine, study_id)
    n = len(LONG_TABLE_COLUMNS)
    assert n == 29 and tuple(table.columns[:n]) == LONG_TABLE_COLUMNS
    assert tuple(table.columns[n : n + len(AFTER_FIXED_COLUMNS)]) == NETWORK_COLUMNS
    row = table.iloc[0]
    assert row["input_rtt_p95_ms"] == 31.0 and row["input_late_frames"] == 3
    assert pd.isna(table.iloc[-1]["input_rtt_p50_ms"]) or len(table) == 1
    # the analysis reads the export with the columns and without them (an older export)
    with_net = write_table(table, tmp_path / "with.csv", "csv")
    without = tmp_path / "without.csv"
    table.drop(columns=list(NETWORK_COLUMNS)).to_csv(without, index=False)
    for path in (with_net, without):
        cleaned = clean(read_long_table_csv(path))
        assert len(cleaned) == 1 and tuple(cleaned.columns[:n]) == LONG_TABLE_COLUMNS
        code, out, err = run_cli("analyze", "--csv", str(path), "--format", "json")
        assert code == 0 and json.loads(out), err


# ----------------------------------------------------------------------------- HTTP
@pytest.fixture(scope="module")
def server(module_db_url: str, tmp_path_factory: pytest.TempPathFactory) -> DiscoServer:
    tmp = tmp_path_factory.mktemp("check-app")
    return build_server(
        ServerSettings(
            database_url=module_db_url,
            admin_password="check-test-password",
            admin_file=tmp / "admin.json",
            countdown_s=0.2,
            demo_studies=False,
            view_port=0,
            max_live=0,
        )
    )


@pytest.fixture(scope="module")
def served(server: DiscoServer) -> Iterator[ThreadedUvicorn]:
    http = ThreadedUvicorn(create_app(server))  # a real server: the websocket needs timeouts
    yield http
    http.stop()


@pytest.fixture(scope="module")
def client(served: ThreadedUvicorn) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=served.url, timeout=WAIT_S) as c:
        yield c


def _participant(server: DiscoServer, client: httpx.Client, **check: Any) -> str:
    check = {"enabled": True, "measure_s": 2.0, **check}
    cfg = quick_study(check=check, demographics=[])
    token = add_participant(server.engine, create_study(server.engine, cfg)).token
    client.post(f"/p/{token}/consent", data={"agree": "yes"})
    return token


def _post(client: httpx.Client, token: str, body: Any, **kw: Any) -> Any:
    headers = {"content-type": "application/json", **kw.pop("headers", {})}
    data = body if isinstance(body, str | bytes) else json.dumps(body)
    return client.post(f"/p/{token}/api/check", content=data, headers=headers, **kw)


def test_the_check_page_and_bad_reports(server: DiscoServer, client: httpx.Client) -> None:
    token = _participant(server, client)
    page = client.get(f"/p/{token}")
    assert page.status_code == 200 and "Checking your setup" in page.text
    assert 'id="run-check"' in page.text and 'id="device-check"' in page.text
    ways = "move your gamepad's sticks, push your SpaceMouse's cap or hold a control key"
    assert ways in html.unescape(page.text)
    good = GOOD.model_dump()
    assert _post(client, "not-a-token", good).status_code == 404
    r = client.post(f"/p/{token}/api/check", data={"secure_context": "true"})
    assert r.status_code == 415
    for bad, why in (
        ("{not json", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        ({**good, "frame_rate_hz": "60"}, "frame_rate_hz"),
        ({**good, "frame_rate_hz": -1}, "frame_rate_hz"),
        ({**good, "device": "joystick"}, "device"),
        ({**good, "rtt_ms": 1}, "rtt_ms"),
        ('{"secure_context": true, "frame_rate_hz": NaN}', "check report"),
    ):
        r = _post(client, token, bad)
        assert r.status_code == 400 and why in r.json()["detail"], (bad, r.text)
    r = _post(client, token, "x" * 5000)
    assert r.status_code == 413
    r = _post(client, token, good, headers={"origin": "http://evil.example"})
    assert r.status_code == 403
    # no input socket, so the server measured no round trips: the network is not judged good
    r = _post(client, token, good)
    assert r.status_code == 200, r.text
    j = r.json()
    assert not j["passed"] and [f["code"] for f in j["failures"]] == ["network"]
    assert j["network"]["rtt_samples"] == 0 and j["attempts_left"] == 2
    assert "Attempt 2 of 3" in client.get(f"/p/{token}").text


def test_a_check_with_the_servers_own_round_trips_passes(
    server: DiscoServer, client: httpx.Client, served: ThreadedUvicorn
) -> None:
    token = _participant(server, client, measure_s=5.0)  # the round trips of the last 5 s
    pongs = 0
    with connect(f"ws://127.0.0.1:{served.port}/input/{token}") as ws:
        seq = 0
        deadline = time.monotonic() + WAIT_S
        while pongs < MIN_RTT_SAMPLES:
            assert time.monotonic() < deadline, "the server never pinged"
            frame = {"seq": seq, "t": time.time() * 1000, "axes": [0.0], "device": "gamepad"}
            ws.send(json.dumps(frame))
            seq += 1
            try:
                msg = json.loads(ws.recv(timeout=0.05))
            except TimeoutError:
                continue
            if msg["type"] == "ping":
                ws.send(json.dumps({"pong": msg["n"], "t": time.time() * 1000}))
                pongs += 1
        live = server.manager.lookup(token)
        assert live is not None
        while live.channel.stats().pongs < MIN_RTT_SAMPLES:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        r = _post(client, token, GOOD.model_dump())
    j = r.json()
    assert r.status_code == 200 and j["passed"], j
    assert j["network"]["rtt_samples"] >= MIN_RTT_SAMPLES and j["state"] == "instructions"
    assert _post(client, token, GOOD.model_dump()).status_code == 409  # past the check
    assert "Instructions" in client.get(f"/p/{token}").text


def test_a_screened_out_participant_lands_on_the_end_page(
    server: DiscoServer, client: httpx.Client
) -> None:
    token = _participant(server, client, on_failure="screen-out")
    r = _post(client, token, {**GOOD.model_dump(), "secure_context": False})
    j = r.json()
    assert r.status_code == 200 and j["screened_out"] and j["state"] == "done"
    assert client.get(f"/p/{token}/api/status").json()["state"] == "done"


def test_migration_0005_adds_the_check_and_the_network_columns(db_url: str) -> None:
    engine = make_engine(db_url)
    assert upgrade(engine, "0004") == "0004"
    study_id = create_study(engine, quick_study(check={"enabled": True}, demographics=[]))
    assert "check_result" not in {c["name"] for c in inspect(engine).get_columns("study_session")}
    assert upgrade(engine) == head_revision()
    trial_columns = {c["name"] for c in inspect(engine).get_columns("trial")}
    assert set(NETWORK_COLUMNS) <= trial_columns
    flow = Flow(engine)
    sid = flow.open_session(add_participant(engine, study_id).participant_id).session_id
    flow.consent(sid, True)
    assert flow.view(sid).state == "check"  # the new state passes the CHECK constraint
    assert downgrade(engine, "0004") == "0004"  # a session at the check goes on at instructions
    with engine.connect() as conn:
        assert conn.execute(text(f"SELECT state FROM study_session WHERE id = {sid}")).scalar() == (
            "instructions"
        )
    assert not set(NETWORK_COLUMNS) & {c["name"] for c in inspect(engine).get_columns("trial")}
    assert upgrade(engine) == head_revision()
    check_database(engine)


def test_a_link_participant_failing_the_check_lands_on_the_screenout_url(
    server: DiscoServer, client: httpx.Client
) -> None:
    screen = "https://app.prolific.com/submissions/complete?cc=SCREENED"
    recruitment = {"open_link": True, "participant_id_param": "PROLIFIC_PID"}
    cfg = quick_study(
        check={"enabled": True, "measure_s": 2.0, "on_failure": "screen-out"},
        demographics=[],
        recruitment={**recruitment, "screenout_url": screen},
    )
    study_id = create_study(server.engine, cfg)
    with transaction(server.engine) as db:
        slug = db.get(Study, study_id).open_slug
    r = client.get(f"/s/{slug}", params={"PROLIFIC_PID": "pid-check-1"}, follow_redirects=False)
    assert r.status_code == 303, r.text
    token = r.headers["location"].removeprefix("/p/")
    client.post(f"/p/{token}/consent", data={"agree": "yes"})
    assert "Checking your setup" in client.get(f"/p/{token}").text
    r = _post(client, token, {**GOOD.model_dump(), "secure_context": False})
    assert r.status_code == 200 and r.json()["screened_out"], r.text
    end = html.unescape(client.get(f"/p/{token}").text)
    assert f"url={screen}" in end and f'href="{screen}"' in end
