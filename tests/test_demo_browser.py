"""Recording demonstrations through the real demonstrator page in a real headless Chromium.

The scripted expert is the demonstrator: each page's ``navigator.getGamepads`` is fed, frame by
frame, the gamepad state of the expert's action for the newest observation of the episode in
flight (:mod:`app.bench_demos`), so every frame goes through the page, the input websocket and
the trial process like a person's. The test fills an intersection set (one episode per goal),
checks the page's progress and the stored episodes (balanced goals, labels as sent, frames that
replay), discards the last episode from the page and records it again, then trains a tiny
checkpoint from the set, registers it, creates a study that uses it and runs one bot session.

Without /usr/bin/chromium (or Playwright) this skips, except under CI=true, where it fails.
Bounds are generous waits, never speed checks.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from app.bench_demos import ExpertPad, InProcessServer, drive, open_pages
from app.bench_web import admin_login
from app.replay import load_demo_replay
from study.demo_sets import (
    add_demonstrator,
    create_demo_set,
    episode_frames,
    list_episodes,
    set_info,
)

WAIT_MS = 90_000


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[InProcessServer]:
    tmp = tmp_path_factory.mktemp("demo-browser")
    a = InProcessServer(
        database_url=f"sqlite:///{tmp}/demo.db",
        admin_password="demo-browser-pw",
        admin_file=tmp / "admin.json",
        countdown_s=1.0,
        max_live=0,
    )
    yield a
    a.stop()


def test_a_demonstrator_fills_a_set_through_the_page(
    app: InProcessServer, browser: Any, tmp_path: Path
) -> None:
    engine = app.server.engine
    set_id = create_demo_set(engine, name="crossing", task="intersection", episodes_per_goal=1)
    link = add_demonstrator(engine, set_id)
    (page,) = open_pages(browser, app.base, [link.token])
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.wait_for_selector("#goal:not([hidden])", timeout=WAIT_MS)
    assert "U-TURN" in page.inner_text("#goal")  # the first goal in the task's order
    pad = ExpertPad(page, link.token, app.server)
    drive([pad], set_id, app.server, timeout_s=600)
    info = set_info(engine, set_id)
    assert info.complete and info.kept == {g: 1 for g in info.goals}
    page.wait_for_selector("#complete:not([hidden])", timeout=WAIT_MS)
    assert page.inner_text("#kept-total") == "4"
    assert page.is_hidden("#start")
    episodes = [e for e in list_episodes(engine, set_id) if e.status == "kept"]
    assert sorted(e.goal for e in episodes) == sorted(info.goals)
    for e in episodes:
        ep, frames = episode_frames(engine, e.id)
        assert ep.demonstrator_id == link.demonstrator_id and ep.outcome == "success"
        assert frames.n == e.n_frames > 10
        assert np.abs(frames.raw).max() > 0.1  # the pad drove it
        np.testing.assert_array_equal(frames.raw, frames.executed)  # no noise, no copilot
        assert np.all(np.diff(frames.input_seq) >= 0)
    replay = load_demo_replay(engine, episodes[0].id, set_id)
    assert replay.diverged_at is None and replay.kind == "demo"
    # the demonstrator discards the last episode from the page and records its goal again
    page.wait_for_selector("#discard:not([hidden])", timeout=WAIT_MS)
    last = max(episodes, key=lambda e: e.index)
    page.click("#discard")
    page.wait_for_selector("#start:not([hidden])", timeout=WAIT_MS)
    assert page.inner_text("#kept-total") == "3"
    assert last.goal.upper().replace("-", "") in page.inner_text("#goal").replace("-", "")
    pad.finished = False
    drive([pad], set_id, app.server, timeout_s=300)
    info = set_info(engine, set_id)
    assert info.complete and info.discarded == {last.goal: 1}
    pad.close()
    assert not errors, errors
    # the admin sees the set, its progress and every episode with a replay link
    with httpx.Client(base_url=app.base, timeout=60) as client:
        admin_login(client, "demo-browser-pw")
        body = client.get(f"/admin/demos/{set_id}").text
        assert (
            len(re.findall(r'class="replay" href="/admin/demos/\d+/episodes/\d+/replay"', body))
            == 5
        )
        assert client.get(f"/admin/demos/{set_id}/episodes/{last.id}/replay").status_code == 200
        assert client.get(f"/d/{link.token}x").status_code == 404
        r = client.post(f"/d/{link.token}/api/begin")
        assert r.status_code == 409 and "every episode" in r.json()["detail"]
    _train_register_and_use(app, set_id)


def _train_register_and_use(app: InProcessServer, set_id: int) -> None:
    """From the recorded set: a tiny training job through the admin's form (run by the server's
    job supervisor, in its own low-priority process), its checkpoint registered, a study whose
    DiSCo condition names it (``registry:NAME``), and one bot session of that study."""
    from study.bots import run_bots
    from study.registry import get_checkpoint
    from study.store import study_config
    from study.training_jobs import get_job

    engine = app.server.engine
    with httpx.Client(base_url=app.base, timeout=60) as client:
        csrf = admin_login(client, "demo-browser-pw")
        r = client.post(
            "/admin/training",
            data={
                "csrf": csrf,
                "set_id": str(set_id),
                "policy": "diffusion",
                "steps": "40",
                "seed": "0",
                "prediction_type": "epsilon",
                "size": "custom",
                "widths": "8,16",
            },
        )
        assert r.status_code == 303, r.text
        job_id = int(r.headers["location"].rsplit("job-", 1)[1])
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            job = get_job(engine, job_id)
            if job.status in ("completed", "failed", "cancelled"):
                break
            time.sleep(0.5)
        assert job.status == "completed", job
        entry = get_checkpoint(engine, job.checkpoint_id)
        assert entry.task == "intersection" and entry.source == "trained"
        assert entry.dataset == f"set:{set_id}" and len(entry.dataset_sha256 or "") == 64
        toml = (
            'task = "intersection"\nname = "from demos"\ntrials_per_condition = 1\n'
            "time_limit_s = 8\ndemographics = []\n[practice]\nduration_s = 0\n"
            '[[conditions]]\nlabel = "No Copilot"\n'
            '[[conditions]]\nlabel = "DiSCo"\ncopilot = "disco"\n'
            f'checkpoint = "registry:{entry.name}"\n'
        )
        r = client.post("/admin/studies", data={"csrf": csrf, "toml": toml})
        assert r.status_code == 303, r.text
        study_id = int(r.headers["location"].rstrip("/").rsplit("/", 1)[1])
    from study.db import transaction
    from study.store import get_study

    with transaction(engine) as db:
        cfg = study_config(get_study(db, study_id))
    disco = next(c for c in cfg.conditions if c.copilot == "disco")
    assert Path(disco.checkpoint).name == Path(entry.path).name
    assert disco.checkpoint_sha256 == entry.sha256
    report = run_bots(engine, study_id, participants=1)
    assert list(report.states.values()) == ["done"] and report.trials_run == 2, report
