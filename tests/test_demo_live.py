"""The demonstrators' live stations against the real app (in-process server, real trial
processes, input over the real websocket; no browser): live slots are given back after every
episode, two demonstrators starting together get different goals, and an episode that times out
is stored as discarded."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import websockets.sync.client as ws_client

from app.bench_demos import InProcessServer
from study.demo_sets import add_demonstrator, create_demo_set, list_episodes, set_info

WAIT_S = 120.0


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[InProcessServer]:
    tmp = tmp_path_factory.mktemp("demo-live")
    a = InProcessServer(
        database_url=f"sqlite:///{tmp / 'live.db'}",
        admin_password="demo-live-pw",
        admin_file=tmp / "admin.json",
        countdown_s=0.5,
        max_live=1,  # one live slot: a demonstrator that kept it would lock the other out
    )
    yield a
    a.stop()


class Feeder:
    """A socket on ``/input/TOKEN`` sending a centred gamepad at 50 Hz (as a page would)."""

    def __init__(self, base: str, token: str) -> None:
        self.sock = ws_client.connect(base.replace("http", "ws", 1) + f"/input/{token}")
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        seq = 0
        while not self.stop.is_set():
            seq += 1
            frame = {"seq": seq, "t": seq * 20.0, "axes": [0, 0, 0, 0], "buttons": [],
                     "device": "gamepad"}  # fmt: skip
            try:
                self.sock.send(json.dumps(frame))
            except Exception:
                return
            time.sleep(0.02)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


def _status(client: httpx.Client, token: str) -> dict:
    return client.get(f"/d/{token}/api/status").json()


def _wait_finished(client: httpx.Client, token: str) -> dict:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        s = _status(client, token)
        if s["run"] and s["run"]["phase"] in ("finished", "error"):
            return s
        time.sleep(0.1)
    raise AssertionError("the episode never ended")


def test_slots_goals_and_a_timed_out_episode(app: InProcessServer, tmp_path: Path) -> None:
    engine = app.server.engine
    set_id = create_demo_set(
        engine, name="two", task="block-choice", episodes_per_goal=1, time_limit_s=1.5
    )
    d1, d2 = add_demonstrator(engine, set_id), add_demonstrator(engine, set_id)
    with httpx.Client(base_url=app.base, timeout=WAIT_S) as client:
        assert client.get(f"/d/{d1.token}").status_code == 200
        assert client.get(f"/d/{d2.token}").status_code == 200
        feeders = [Feeder(app.base, d.token) for d in (d1, d2)]
        try:
            r = client.post(f"/d/{d1.token}/api/begin")
            assert r.status_code == 200 and r.json()["run"]["goal"] == "red"
            # the only slot is taken: the second demonstrator is told to try again, not queued
            r = client.post(f"/d/{d2.token}/api/begin")
            assert r.status_code == 409 and "live place" in r.json()["detail"]
            s = _wait_finished(client, d1.token)
            assert s["last"]["outcome"] == "timeout" and not s["last"]["kept"]
            # the slot came back with the episode's end: the other demonstrator starts now, and
            # gets the same goal (the timeout was not kept)
            r = client.post(f"/d/{d2.token}/api/begin")
            assert r.status_code == 200, r.text
            assert r.json()["run"]["goal"] == "red"
            _wait_finished(client, d2.token)
        finally:
            for f in feeders:
                f.close()
    episodes = list_episodes(engine, set_id)
    assert [e.status for e in episodes] == ["discarded", "discarded"]
    assert sorted(e.demonstrator for e in episodes) == ["D01", "D02"]
    assert len({e.seed for e in episodes}) == 2  # every episode its own start
    assert set_info(engine, set_id).kept == {}
    assert app.server.manager.admission.snapshot().as_dict()["live"] == 0


def test_two_starts_at_once_get_different_goals(tmp_path: Path) -> None:
    app = InProcessServer(
        database_url=f"sqlite:///{tmp_path / 'race.db'}",
        admin_password="demo-live-pw",
        admin_file=tmp_path / "admin.json",
        countdown_s=0.5,
        max_live=0,
    )
    try:
        _race(app)
    finally:
        app.stop()


def _race(app: InProcessServer) -> None:
    engine = app.server.engine
    manager = app.server.demos
    set_id = create_demo_set(
        engine, name="race", task="block-choice", episodes_per_goal=1, time_limit_s=1.0
    )
    tokens = [add_demonstrator(engine, set_id).token for _ in range(2)]
    stations = [manager.attach(t) for t in tokens]
    goals: list[str] = []
    errors: list[Exception] = []

    def start(st: object) -> None:
        try:
            goals.append(manager.begin(st).goal)  # type: ignore[arg-type]
        except Exception as exc:  # noqa: BLE001 - collected and checked below
            errors.append(exc)

    threads = [threading.Thread(target=start, args=(s,)) for s in stations]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    assert not errors and sorted(goals) == ["blue", "red"]
    for s in stations:  # no input: each runs out of time (1 s) and is stored as discarded
        assert s.thread is not None
        s.thread.join(WAIT_S)
    episodes = list_episodes(engine, set_id)
    assert sorted(e.goal for e in episodes) == ["blue", "red"]
    assert {e.status for e in episodes} == {"discarded"}


def test_a_server_crash_loses_at_most_the_episode_in_flight(tmp_path: Path) -> None:
    """``disco serve`` killed (SIGKILL) mid-episode: the episodes committed before stay, the one
    in flight is not stored, and after a restart the same link carries on from the stored
    progress with a start of its own."""
    import os
    import signal
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from harness import ServeChild, free_ports

    from study.db import open_database

    url = f"sqlite:///{tmp_path / 'crash.db'}"
    engine = open_database(url)
    set_id = create_demo_set(
        engine, name="crash", task="block-choice", episodes_per_goal=2, time_limit_s=1.0
    )
    link = add_demonstrator(engine, set_id)
    engine.dispose()
    env = {"DISCO_ADMIN_PASSWORD": "crash-test-password"}
    args = ("--view-port", "0", "--db", url, "--no-demo")

    def serve() -> ServeChild:
        server = ServeChild(tmp_path, free_ports(1)[0], *args, env=env)
        server.ready()
        return server

    first = serve()
    try:
        with httpx.Client(base_url=first.base, timeout=WAIT_S) as client:
            assert client.get(f"/d/{link.token}").status_code == 200  # attaches the station
            feeder = Feeder(first.base, link.token)
            try:
                assert client.post(f"/d/{link.token}/api/begin").status_code == 200
                _wait_finished(client, link.token)  # a timeout: stored, discarded
                assert client.post(f"/d/{link.token}/api/begin").status_code == 200
                deadline = time.monotonic() + WAIT_S
                while _status(client, link.token)["run"]["phase"] != "running":
                    assert time.monotonic() < deadline
                    time.sleep(0.05)
                os.kill(first.proc.pid, signal.SIGKILL)  # mid-episode
                first.proc.wait(30)
            finally:
                feeder.close()
    finally:
        first.stop()
    engine = open_database(url)
    assert [e.status for e in list_episodes(engine, set_id)] == ["discarded"]
    second = serve()
    try:
        with httpx.Client(base_url=second.base, timeout=WAIT_S) as client:
            assert client.get(f"/d/{link.token}").status_code == 200
            s = _status(client, link.token)
            assert s["set"]["goals"][0]["discarded"] == 1 and s["next_goal"] == "red"
            feeder = Feeder(second.base, link.token)
            try:
                assert client.post(f"/d/{link.token}/api/begin").status_code == 200
                _wait_finished(client, link.token)
            finally:
                feeder.close()
    finally:
        second.stop()
    episodes = list_episodes(engine, set_id)
    assert len(episodes) == 2 and len({e.seed for e in episodes}) == 2
    assert sorted(e.seed for e in episodes) == [0, 2]  # the killed episode's start is not reused
