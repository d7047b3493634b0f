"""``disco serve`` as a user runs it: a real process on two ports. First start: the database is
created, a demo study per task with one participant link each, a generated admin password
printed once (stored hashed). Second start: no new demo studies, the password is the stored
one. The view port serves only the viewer. Ctrl-C stops it cleanly; a busy port is one line."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

WAIT_S = 120.0

HTTP_TIMEOUT_S = 60.0  # a busy 2-core machine (the server warming trial processes) answers late


def _free_ports(n: int) -> list[int]:
    socks = []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    ports = [int(s.getsockname()[1]) for s in socks]
    for s in socks:
        s.close()
    return ports


class Serve:
    """``python -m app.cli serve`` in ``cwd``; collects what it prints."""

    def __init__(self, cwd: Path, port: int, view_port: int, *args: str) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("DISCO_")}
        env["DISCO_DATABASE_URL"] = f"sqlite:///{cwd}/serve.db"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(port)]
            + ["--view-port", str(view_port), *args],
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, pattern: str) -> str:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            for line in self.lines:
                if re.search(pattern, line):
                    return line
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.1)
        raise AssertionError(f"never printed {pattern!r}:\n" + "\n".join(self.lines))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()


def _ready(url: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"{url} never answered")


def test_serve_first_and_second_start(tmp_path: Path) -> None:
    port, view_port = _free_ports(2)
    base = f"http://127.0.0.1:{port}"
    first = Serve(tmp_path, port, view_port)
    try:
        first.wait_for(r"links are shown once")
        _ready(f"{base}/healthz")
        out = "\n".join(first.lines)
        password = re.search(r"admin password \(generated, shown only now\): (\S+)", out).group(1)
        links = re.findall(r"participant link, demo study \d+ \((\S+)\): (\S+)", out)
        assert [task for task, _ in links] == ["intersection", "block-choice", "drawers"]
        assert f"admin: {base}/admin" in out
        # live slots: derived from the machine by default, said in the banner and in /healthz
        from app.capacity import machine_max_live

        n = machine_max_live()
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
        assert first.stop() == 0, "\n".join(first.lines)
    second = Serve(tmp_path, port, view_port, "--max-live", "0")
    try:
        second.wait_for(r"admin password: the one printed at first start")
        assert "no limit" in second.wait_for(r"^live participants: ")
        _ready(f"{base}/healthz")
        assert (
            httpx.get(f"{base}/healthz", timeout=HTTP_TIMEOUT_S).json()["admission"]["max_live"]
            == 0
        )
        assert not [line for line in second.lines if "participant link" in line]
    finally:
        assert second.stop() == 0, "\n".join(second.lines)
