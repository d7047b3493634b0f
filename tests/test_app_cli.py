"""``disco serve`` as a user runs it: a real process on two ports. First start: the database is
created, a demo study per task with one participant link each, a generated admin password
printed once (stored hashed). Second start: no new demo studies, the password is the stored
one. The view port serves only the viewer. Ctrl-C stops it cleanly; a busy port is one line."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import httpx

from tests.harness import WAIT_S, ServeChild, free_ports

HTTP_TIMEOUT_S = 60.0  # a busy 2-core machine (the server warming trial processes) answers late


def _serve(cwd: Path, port: int, view_port: int, *args: str) -> ServeChild:
    """``disco serve`` on ``port`` and ``view_port`` with a database in ``cwd``."""
    env = {"DISCO_DATABASE_URL": f"sqlite:///{cwd}/serve.db"}
    return ServeChild(cwd, port, "--view-port", str(view_port), *args, env=env)


def test_serve_first_and_second_start(tmp_path: Path) -> None:
    port, view_port = free_ports(2)
    base = f"http://127.0.0.1:{port}"
    first = _serve(tmp_path, port, view_port)
    try:
        first.wait_for(r"links are shown once")
        first.ready()
        out = first.output
        password = re.search(r"admin password \(generated, shown only now\): (\S+)", out).group(1)
        links = re.findall(r"participant link, demo study \d+ \((\S+)\): (\S+)", out)
        assert [task for task, _ in links] == ["intersection", "block-choice", "drawers"]
        assert f"admin: {base}/admin" in out
        # live slots: derived from the machine by default, said in the banner and in /healthz
        from app.capacity import machine_max_live, machine_resources
        from study.trial_process import REALTIME_PRIORITY

        n = machine_max_live(machine_resources(loop_priority=REALTIME_PRIORITY))
        line = first.wait_for(r"^live participants: ")
        assert f"at most {n} participant" in line and "derived from this machine" in line
        assert (
            httpx.get(f"{base}/healthz", timeout=HTTP_TIMEOUT_S).json()["admission"]["max_live"]
            == n
        )
        stored = (tmp_path / "disco-admin.json").read_text()
        assert password not in stored and "$argon2id$" in stored
        for _, link in links:
            r = httpx.get(link, timeout=HTTP_TIMEOUT_S)
            assert r.status_code == 200 and "I agree" in r.text
        assert httpx.get(f"{base}/p/nope", timeout=HTTP_TIMEOUT_S).status_code == 404
        # the second origin serves the viewer only
        assert (
            httpx.get(f"http://127.0.0.1:{view_port}/admin", timeout=HTTP_TIMEOUT_S).status_code
            == 404
        )
        assert (
            httpx.get(
                f"http://127.0.0.1:{view_port}{links[0][1][len(base) :]}", timeout=HTTP_TIMEOUT_S
            ).status_code
            == 404
        )
        # the printed password logs in
        with httpx.Client(base_url=base, timeout=HTTP_TIMEOUT_S) as c:
            assert c.get("/admin").status_code == 303
            form = c.get("/admin/login").text
            csrf = re.search(r'name="csrf" value="([^"]+)"', form).group(1)
            r = c.post("/admin/login", data={"csrf": csrf, "password": password})
            assert r.status_code == 303
            studies = c.get("/api/admin/studies").json()
            assert [s["task"] for s in studies] == ["intersection", "block-choice", "drawers"]
        # a second server on the same port says so in one line
        busy = subprocess.run(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(port)],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=WAIT_S,
        )
        assert busy.returncode == 2
        assert busy.stderr.startswith("error: cannot listen on") and "Traceback" not in busy.stderr
    finally:
        assert first.stop() == 0, first.output
    second = _serve(tmp_path, port, view_port, "--max-live", "0")
    try:
        second.wait_for(r"admin password: the one printed at first start")
        assert "no limit" in second.wait_for(r"^live participants: ")
        second.ready()
        assert (
            httpx.get(f"{base}/healthz", timeout=HTTP_TIMEOUT_S).json()["admission"]["max_live"]
            == 0
        )
        assert not [line for line in second.lines if "participant link" in line]
    finally:
        assert second.stop() == 0, second.output
