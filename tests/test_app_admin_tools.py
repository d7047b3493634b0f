"""Admin tools, on SQLite and on PostgreSQL: editing a study (GET/POST
``/admin/studies/{id}/edit``) and replaying a stored trial in a viser view
(``/admin/studies/{id}/trials/{trial}/replay``, ``/api/admin/trials/{trial}/replay``): login and
CSRF required, bad values refused with nothing changed, edits locked to the name once sessions
exist, replays re-simulated bit for bit and played frame by frame."""

from __future__ import annotations

import re
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from app.replay import Replay, ReplayData, load_replay
from app.server import DiscoServer, ServerSettings, build_server, create_app
from app.study_forms import config_toml, edit_form_values
from app.viewer.markdown import md_text
from app.viewer.server import VIEWER_SECRET_HEADER, viewer_secret
from study.bots import run_bots
from study.config import StudyConfig
from study.db import transaction
from study.models import Event, Study, Trial
from study.runner import make_trial_env
from study.store import add_participant, create_study

PASSWORD = "admin tools password"
FORM = {
    "task": "block-choice",
    "name": "edit me",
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


@pytest.fixture(scope="module")
def server(module_db_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[DiscoServer]:
    """The app on SQLite and on PostgreSQL (tests whose cost is the simulator, not the
    database, pin it to SQLite)."""
    tmp = tmp_path_factory.mktemp("admin-tools")
    s = build_server(
        ServerSettings(
            database_url=module_db_url,
            admin_password=PASSWORD,
            admin_file=tmp / "admin.json",
            demo_studies=False,
            view_port=0,
        )
    )
    yield s
    s.replays.shutdown()
    s.manager.shutdown()


SQLITE_ONLY = pytest.mark.parametrize("module_db_url", ["sqlite"], indirect=True)


@pytest.fixture(scope="module")
def client(server: DiscoServer) -> Iterator[TestClient]:
    with TestClient(create_app(server), base_url="http://127.0.0.1:8000") as c:
        yield c


@pytest.fixture
def anon(server: DiscoServer) -> TestClient:
    return TestClient(create_app(server), base_url="http://127.0.0.1:8000")  # no lifespan


def _login(c: TestClient) -> str:
    page = c.get("/admin/login")
    csrf = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)
    r = c.post("/admin/login", data={"csrf": csrf, "password": PASSWORD}, follow_redirects=False)
    assert r.status_code == 303, r.text
    return re.search(r'data-csrf="([^"]+)"', c.get("/admin").text).group(1)


def _stored(server: DiscoServer, study_id: int) -> tuple[dict[str, Any], list[str], str]:
    with transaction(server.engine) as db:
        s = db.get(Study, study_id)
        labels = [c.label for c in s.conditions if not c.is_practice]
        return dict(s.config), labels, s.name


def _field(html: str, name: str) -> str:
    m = re.search(rf'name="{name}"[^>]*value="([^"]*)"', html)
    assert m, f"no field {name}"
    return m.group(1)


# ----------------------------------------------------------------------------- edit
def test_editing_needs_a_login_and_the_csrf_token(
    client: TestClient, anon: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    r = client.post("/admin/studies", data={**FORM, "csrf": csrf}, follow_redirects=False)
    study_id = int(r.headers["location"].rsplit("/", 1)[1])
    before = _stored(server, study_id)
    url = f"/admin/studies/{study_id}/edit"
    r = anon.get(url, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/admin/login")
    r = anon.post(url, data={**FORM, "csrf": csrf, "name": "anon"}, follow_redirects=False)
    assert r.status_code == 401
    r = client.post(url, data={**FORM, "name": "no token"}, follow_redirects=False)
    assert r.status_code == 403 and "CSRF" in r.text
    r = client.post(url, data={**FORM, "name": "x", "csrf": "wrong"}, follow_redirects=False)
    assert r.status_code == 403
    assert _stored(server, study_id) == before


def test_an_edit_is_prefilled_persists_and_keeps_the_seed(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    r = client.post("/admin/studies", data={**FORM, "csrf": csrf}, follow_redirects=False)
    study_id = int(r.headers["location"].rsplit("/", 1)[1])
    assert f'href="/admin/studies/{study_id}/edit"' in client.get(f"/admin/studies/{study_id}").text
    page = client.get(f"/admin/studies/{study_id}/edit")
    assert page.status_code == 200
    assert f'action="/admin/studies/{study_id}/edit"' in page.text
    assert _field(page.text, "name") == "edit me"
    assert _field(page.text, "trials_per_condition") == "2"
    assert 'name="c_sb" value="1" >' in page.text or 'name="c_sb" value="1"  >' in page.text
    assert "edit-toml-note" not in page.text  # a form-made study fits the form
    config0, labels0, _ = _stored(server, study_id)
    assert labels0 == ["No Copilot", "DiSCo"]
    edit = {**FORM, "csrf": csrf, "name": "edited", "trials_per_condition": "3", "c_sb": "1"}
    edit["sb_gamma"] = "0.5"
    edit.pop("c_disco")
    r = client.post(f"/admin/studies/{study_id}/edit", data=edit, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == f"/admin/studies/{study_id}"
    config, labels, name = _stored(server, study_id)
    assert name == "edited" and config["trials_per_condition"] == 3
    assert labels == ["No Copilot", "State-Based Copilot"]
    assert config["conditions"][1]["gamma"] == 0.5
    assert config["seed"] == config0["seed"]
    with transaction(server.engine) as db:
        ev = db.scalars(
            select(Event).where(Event.study_id == study_id, Event.kind == "study-edited")
        ).one()
        assert set(ev.detail["changed"]) == {"conditions", "name", "trials_per_condition"}


def test_invalid_values_are_refused_with_a_message_and_nothing_changes(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    r = client.post("/admin/studies", data={**FORM, "csrf": csrf}, follow_redirects=False)
    study_id = int(r.headers["location"].rsplit("/", 1)[1])
    before = _stored(server, study_id)
    url = f"/admin/studies/{study_id}/edit"
    bad_values = [
        ({"disco_gamma": "1.5"}, "gamma"),
        ({"trials_per_condition": "many"}, "whole number"),
        ({"task": "flying"}, "unknown task"),
        ({"c_none": "", "c_disco": ""}, "at least one condition"),
        ({"toml": "task = [unclosed"}, "cannot parse"),
    ]
    for change, message in bad_values:
        r = client.post(url, data={**FORM, "csrf": csrf, "name": "never", **change})
        assert r.status_code == 400, (change, r.status_code)
        assert message in r.text and "Traceback" not in r.text, change
        assert 'id="error-message"' in r.text
    assert _stored(server, study_id) == before
    assert client.get("/admin/studies/999999/edit").status_code == 404


def test_once_a_session_exists_only_the_name_can_change(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    r = client.post("/admin/studies", data={**FORM, "csrf": csrf}, follow_redirects=False)
    study_id = int(r.headers["location"].rsplit("/", 1)[1])
    # a link that was never opened does not lock anything
    cred = add_participant(server.engine, study_id)
    url = f"/admin/studies/{study_id}/edit"
    r = client.post(url, data={**FORM, "csrf": csrf, "practice_s": "30"}, follow_redirects=False)
    assert r.status_code == 303
    server.flow.open_session(cred.participant_id)
    assert "edit-locked" in client.get(url).text
    before = _stored(server, study_id)
    r = client.post(
        url, data={**FORM, "csrf": csrf, "practice_s": "30", "trials_per_condition": "5"}
    )
    assert r.status_code == 409
    assert "only its name" in r.text and "trials_per_condition" in r.text
    assert _stored(server, study_id) == before
    r = client.post(
        url,
        data={**FORM, "csrf": csrf, "practice_s": "30", "name": "renamed"},
        follow_redirects=False,
    )
    assert r.status_code == 303
    config, _, name = _stored(server, study_id)
    assert name == "renamed" and config["name"] == "renamed"


def test_a_config_the_form_cannot_show_is_edited_as_toml(
    client: TestClient, server: DiscoServer
) -> None:
    csrf = _login(client)
    study_id = create_study(
        server.engine,
        StudyConfig.parse(
            {
                "task": "intersection",
                "conditions": [{"label": "A"}, {"label": "B", "copilot": "disco", "gamma": 0.7}],
                "corruption": {"kind": "paper", "negate_prob": 0.25},
                "goals": ["left", "right"],
                "practice": {"duration_s": 0},
            }
        ),
    )
    page = client.get(f"/admin/studies/{study_id}/edit")
    assert "edit-toml-note" in page.text
    toml = re.search(r'<textarea name="toml"[^>]*>(.*?)</textarea>', page.text, re.S).group(1)
    import html

    toml = html.unescape(toml)
    before = _stored(server, study_id)
    assert tomllib.loads(toml)["seed"] == before[0]["seed"]
    url = f"/admin/studies/{study_id}/edit"
    r = client.post(url, data={"csrf": csrf, "toml": toml}, follow_redirects=False)
    assert r.status_code == 303  # saving the page unchanged changes nothing
    assert _stored(server, study_id) == before
    changed = toml.replace("trials_per_condition = 4", "trials_per_condition = 6")
    r = client.post(url, data={"csrf": csrf, "toml": changed}, follow_redirects=False)
    assert r.status_code == 303
    config, labels, _ = _stored(server, study_id)
    assert config["trials_per_condition"] == 6 and labels == ["A", "B"]
    assert config["corruption"]["negate_prob"] == 0.25 and config["goals"] == ["left", "right"]


@pytest.mark.parametrize("task", ["intersection", "block-choice", "drawers"])
def test_config_toml_reads_back_equal(task: str) -> None:
    cfg = StudyConfig.parse(
        {
            "task": task,
            "name": 'quotes " and\nnew lines γ',
            "instructions": "Drive.\tCarefully \\ please",
            "corruption": {"kind": "broken-pedal", "pedal_zero_prob": 0.5},
        }
    ).resolved()
    snap = cfg.snapshot()
    assert StudyConfig.parse(tomllib.loads(config_toml(snap))).snapshot() == snap
    values, needs_toml = edit_form_values(cfg)
    assert needs_toml and values["toml"]  # the override does not fit the form
    plain = StudyConfig(task=task).resolved()
    assert edit_form_values(plain)[1] is False


# ----------------------------------------------------------------------------- replay
def _bot_study(server: DiscoServer, task: str, time_limit_s: float) -> tuple[int, Trial]:
    study_id = create_study(
        server.engine,
        StudyConfig.parse(
            {
                "task": task,
                "conditions": [{"label": "No Copilot"}],
                "trials_per_condition": 1,
                "time_limit_s": time_limit_s,
                "practice": {"duration_s": 0},
            }
        ),
    )
    run_bots(server.engine, study_id, 1)
    with transaction(server.engine) as db:
        trial = db.scalars(
            select(Trial)
            .join(Trial.condition)
            .where(Trial.status == "completed")
            .order_by(Trial.id.desc())
        ).first()
    assert trial is not None and trial.n_frames
    return study_id, trial


@SQLITE_ONLY  # the simulator's cost, not the database's
def test_a_bot_trial_replays_frame_by_frame_in_the_viewer(
    client: TestClient, anon: TestClient, server: DiscoServer
) -> None:
    study_id, trial = _bot_study(server, "intersection", 1.5)
    n = trial.n_frames
    page_url = f"/admin/studies/{study_id}/trials/{trial.id}/replay"
    api_url = f"/api/admin/trials/{trial.id}/replay"
    r = anon.get(page_url, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/admin/login")
    assert anon.get(api_url).status_code == 401
    _login(client)
    study_page = client.get(f"/admin/studies/{study_id}").text
    assert f'href="{page_url}"' in study_page and "Replay" in study_page
    page = client.get(page_url)
    assert page.status_code == 200, page.text
    assert "replay-verified" in page.text
    src = re.search(r'id="viewer"[^>]*src="([^"]+)"', page.text).group(1)
    assert src.startswith("/view/replay-") and f'data-frames="{n + 1}"' in page.text
    assert client.get(src).status_code == 200  # viser's client, through the proxy
    info = client.get(api_url).json()
    assert info["view_path"] == src  # the open replay is reused
    assert info["n_frames"] == n and info["n_poses"] == n + 1
    assert info["diverged_at"] is None and info["max_obs_error"] == 0.0
    assert anon.get(src).status_code == 200  # the token is the capability, like a participant's
    assert client.get("/view/replay-not-a-token/").status_code == 403
    replay = server.replays.get(info["token"])
    assert replay is not None and replay.frame == 0
    shown, updates = replay.shown, replay.viewer.view.updates
    replay.play()
    deadline = time.monotonic() + 30
    while replay.playing and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not replay.playing and replay.frame == n
    assert replay.shown - shown == n, "every stored frame was shown once, at 10 Hz"
    assert replay.viewer.view.updates - updates == n
    replay.seek(3)
    assert replay.frame == 3 and replay._slider.value == 3
    replay.play()
    time.sleep(0.35)
    replay.pause()
    assert 4 <= replay.frame <= 8
    assert client.get(f"/admin/studies/{study_id}/trials/999999/replay").status_code == 404
    other, _ = _bot_study(server, "intersection", 0.5)
    assert client.get(f"/admin/studies/{other}/trials/{trial.id}/replay").status_code == 404


def test_an_unrun_trial_cannot_be_replayed(client: TestClient, server: DiscoServer) -> None:
    _login(client)
    study_id = create_study(
        server.engine,
        StudyConfig.parse(
            {"task": "intersection", "conditions": [{"label": "A"}], "practice": {"duration_s": 0}}
        ),
    )
    cred = add_participant(server.engine, study_id)
    server.flow.open_session(cred.participant_id)
    with transaction(server.engine) as db:
        pending = db.scalars(select(Trial).where(Trial.status == "pending")).first()
    r = client.get(f"/api/admin/trials/{pending.id}/replay")
    assert r.status_code == 409 and "no stored frames" in r.json()["detail"]


@SQLITE_ONLY  # the simulator's cost, not the database's
def test_an_arm_trial_re_simulates_exactly(server: DiscoServer, tmp_path: Path) -> None:
    study_id, trial = _bot_study(server, "block-choice", 2.0)
    data = load_replay(server.engine, trial.id, study_id)
    assert data.n_frames == trial.n_frames and len(data.poses) == trial.n_frames + 1
    assert data.diverged_at is None and data.max_obs_error == 0.0
    arm = [b for b in data.poses[0] if b.startswith("panda")]
    assert arm, "the arm's links are in the poses"
    moved = [b for b in arm if (data.poses[0][b][0] != data.poses[-1][b][0]).any()]
    assert moved, "the replayed arm moves"


def test_a_bot_run_that_cannot_start_frees_its_slot(monkeypatch: pytest.MonkeyPatch) -> None:
    import subprocess

    from app.admin.bot_jobs import BotJobs
    from study.errors import StateError

    def no_spawn(*args: object, **kwargs: object) -> None:
        raise OSError("no such interpreter")

    monkeypatch.setattr(subprocess, "Popen", no_spawn)
    jobs = BotJobs("sqlite:///:memory:")
    for _ in range(jobs.max_running + 1):  # each failure is finished, so none holds a slot
        with pytest.raises(StateError, match="could not start the bots: no such interpreter"):
            jobs.start(1, 1)
    assert all(j.returncode == -1 for j in jobs._jobs)


# ----------------------------------------------------------------------------- replay title
HOSTILE = '<img src=x onerror="window.__xss = 1">'


def _hostile_replay() -> Replay:
    """A replay whose participant code and condition label are markup (the goal is the task's)."""
    env = make_trial_env("intersection", 1.0)
    try:
        env.reset(seed=0, options={"goal": "left"})
        scene, poses = env.scene(), [env.poses(), env.poses()]
    finally:
        env.close()
    data = ReplayData(
        trial_id=7,
        study_id=1,
        task="intersection",
        goal="left",
        participant="P*1*_[x](http://evil.example)",
        condition=HOSTILE + "\n# heading",
        is_practice=False,
        status="completed",
        outcome="success",
        control_dt=0.1,
        n_frames=1,
        scene=scene,
        poses=poses,
        max_obs_error=0.0,
        diverged_at=None,
    )
    return Replay.open(data)


def test_study_text_in_viser_markdown_is_shown_literally() -> None:
    assert md_text("<script>a & b</script>") == r"&lt;script&gt;a &amp; b&lt;\/script&gt;"
    assert md_text("*x* [l](u) `c`\n# h") == r"\*x\* \[l\]\(u\) \`c\` \# h"
    replay = _hostile_replay()
    try:
        title = replay.title.content
    finally:
        replay.close()
    assert "<" not in title and ">" not in title, title  # no tag can open
    assert r"&lt;img src\=x onerror\=&quot;window\.\_\_xss \= 1&quot;&gt;" in title
    assert "](" not in title and "\n" not in title  # no link, no new block


def test_a_hostile_condition_label_runs_no_script_in_the_replay_view(browser: Any) -> None:
    replay = _hostile_replay()
    # straight to the viewer's port, with the secret the app's proxy adds after its token check
    page = browser.new_page(extra_http_headers={VIEWER_SECRET_HEADER: viewer_secret()})
    try:
        page.goto(f"http://127.0.0.1:{replay.port}/")
        # the label is shown as the characters it holds ...
        page.wait_for_function(
            "document.body.innerText.includes('onerror=\"window.__xss = 1\"')", timeout=60_000
        )
        assert page.evaluate("window.__xss") is None  # ... and no element was made of it
        assert page.evaluate("document.querySelectorAll('img[src=\"x\"]').length") == 0
        assert page.evaluate("document.body.innerText.includes('[x](http://evil.example)')")
    finally:
        page.close()
        replay.close()
