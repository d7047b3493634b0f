"""A participant over HTTPS: `disco serve --tls self-signed` as a user starts it (a real process),
and a real headless Chromium that *trusts* the CA the server made — through its own NSS database
(`certutil`, Debian's libnss3-tools), as a participant PC would after the experimenter's one-line
instruction; certificate errors are not ignored. The page is opened by this machine's host name
where it resolves to a loopback address (else 127.0.0.1), so the secure context comes from the
certificate, not from the `localhost` exemption; without the CA the same URL is refused.

Asserted: `window.isSecureContext` on the participant page; the fake gamepad's frames go over a
`wss:` input socket and reach the trial's loop (the recorded trajectory holds its throttle); the
viser view is loaded from the `https:` view origin and its `wss:` websocket receives the scene.

Without Chromium, Playwright or certutil these tests skip — except under CI=true, where they
fail naming the fix (`make chromium`).
"""

from __future__ import annotations

import ipaddress
import os
import shutil
import socket
import ssl
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import select

from study.config import StudyConfig
from study.db import open_database, transaction
from study.models import StudySession, Trajectory, Trial
from study.store import add_participant, create_study
from study.trajectory import Frames
from tests.harness import WAIT_S, ServeChild, free_ports
from tests.test_app_browser import FAKE_GAMEPAD  # the right stick a little up: throttle

WAIT_MS = 90_000  # generous: software WebGL on two busy cores; never a speed check


def _certutil() -> str:
    path = shutil.which("certutil")
    if path is None:
        why = "certutil is missing: install Debian's libnss3-tools (make chromium)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"HTTPS browser test cannot run under CI=true: {why}", pytrace=False)
        pytest.skip(why)
    return path


def _page_host() -> str:
    """This machine's host name if it resolves to a loopback address (the server listens on
    127.0.0.1 only), else 127.0.0.1: a name that is not `localhost`, so no secure-context
    exemption applies."""
    name = socket.gethostname()
    try:
        addrs = {info[4][0] for info in socket.getaddrinfo(name, None, socket.AF_INET)}
    except OSError:
        return "127.0.0.1"
    if addrs and all(ipaddress.ip_address(a).is_loopback for a in addrs):
        return name.lower()
    return "127.0.0.1"


@dataclass
class TlsServer:
    child: ServeChild
    base: str  # https://HOST:PORT
    view_port: int
    ca: Path
    db_url: str
    token: str


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsServer]:
    cwd = tmp_path_factory.mktemp("tls-serve")
    db_url = f"sqlite:///{cwd}/disco.db"
    engine = open_database(db_url)
    cfg = {
        "task": "intersection",
        "conditions": [{"label": "No Copilot"}],
        "corruption": {"kind": "none"},
        "practice": {"duration_s": 0},
        "demographics": [],
        "trials_per_condition": 1,
        "time_limit_s": 4.0,
    }
    study_id = create_study(engine, StudyConfig.parse(cfg))
    token = add_participant(engine, study_id).token
    engine.dispose()
    port, view_port = free_ports(2)
    env = {"DISCO_ADMIN_PASSWORD": "tls-test-password"}  # the database: ./disco.db in cwd
    child = ServeChild(
        cwd, port, "--view-port", str(view_port), "--tls", "self-signed", "--no-demo", env=env
    )
    try:
        line = child.wait_for(r"^tls CA: ")
        ca = Path(line.split(": ", 1)[1])
        assert ca == cwd / "disco-tls" / "ca.pem"  # beside the database
        assert f"admin: https://127.0.0.1:{port}/admin" in child.output
        base = f"https://{_page_host()}:{port}"
        deadline = time.monotonic() + WAIT_S
        while True:
            assert child.proc.poll() is None, child.output
            try:
                trust = ssl.create_default_context(cafile=str(ca))
                if httpx.get(f"{base}/healthz", verify=trust, timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                if time.monotonic() > deadline:
                    raise
            time.sleep(0.2)
        yield TlsServer(child, base, view_port, ca, db_url, token)
    finally:
        child.stop()


def _nss_home(root: Path, ca: Path | None) -> Path:
    """A HOME whose NSS database (what Chromium on Linux trusts) holds ``ca`` (or nothing)."""
    certutil = _certutil()
    nssdb = root / ".pki" / "nssdb"
    nssdb.mkdir(parents=True)
    subprocess.run([certutil, "-N", "-d", f"sql:{nssdb}", "--empty-password"], check=True)
    if ca is not None:
        add = [certutil, "-A", "-d", f"sql:{nssdb}", "-t", "C,,", "-n", "disco-study", "-i"]
        subprocess.run([*add, str(ca)], check=True)
    return root


def _chromium(playwright: Any, home: Path) -> Any:
    from app.bench_web import CHROMIUM_ARGS, chromium_path

    env = {**os.environ, "HOME": str(home)}
    return playwright.chromium.launch(
        executable_path=chromium_path(), args=list(CHROMIUM_ARGS), env=env
    )


@pytest.fixture(scope="module")
def playwright(needs_browser: None) -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


def test_without_the_ca_the_certificate_is_refused(
    server: TlsServer, playwright: Any, tmp_path: Path
) -> None:
    from playwright.sync_api import Error as PlaywrightError

    browser = _chromium(playwright, _nss_home(tmp_path / "home", None))
    try:
        page = browser.new_page()
        with pytest.raises(PlaywrightError, match="ERR_CERT_AUTHORITY_INVALID"):
            page.goto(f"{server.base}/p/{server.token}")
    finally:
        browser.close()


def test_a_participant_over_https_trusting_the_ca(
    server: TlsServer, playwright: Any, tmp_path: Path
) -> None:
    browser = _chromium(playwright, _nss_home(tmp_path / "home", server.ca))
    sockets: list[Any] = []
    received: dict[str, int] = {}
    try:
        page = browser.new_page(viewport={"width": 1100, "height": 650})
        page.add_init_script(FAKE_GAMEPAD)

        def on_socket(ws: Any) -> None:
            sockets.append(ws)
            received[ws.url] = 0

            def count(_: Any) -> None:
                received[ws.url] += 1

            ws.on("framereceived", count)

        page.on("websocket", on_socket)
        page.goto(f"{server.base}/p/{server.token}")
        assert page.evaluate("window.isSecureContext") is True
        assert page.evaluate("location.protocol") == "https:"
        page.click("#agree")
        page.wait_for_selector("form[action$='/instructions']", timeout=WAIT_MS)
        page.click("#continue")
        page.wait_for_selector("#goal", timeout=WAIT_MS)
        page.wait_for_selector("#start:not([hidden])", timeout=WAIT_MS)
        page.click("#start")
        page.wait_for_selector("#hud:not([hidden])", timeout=WAIT_MS)
        # the view: from the https view origin, its websocket over wss
        src = page.locator("#viewer").get_attribute("src") or ""
        host = server.base.split("://", 1)[1].rsplit(":", 1)[0]
        assert src.startswith(f"https://{host}:{server.view_port}/view/"), src
        view = next(f for f in page.frames if f is not page.main_frame)
        view_ws = f"wss://{host}:{server.view_port}/view/"
        deadline = time.monotonic() + WAIT_MS / 1000
        while "websocket=" + view_ws not in view.evaluate("location.href"):
            assert time.monotonic() < deadline, view.evaluate("location.href")
            time.sleep(0.1)
        assert view.evaluate("window.isSecureContext") is True
        page.wait_for_selector("#questionnaire", timeout=WAIT_MS)
        urls = [ws.url for ws in sockets]
        assert any(u.startswith(f"wss://{host}:") and "/input/" in u for u in urls), urls
        assert not [u for u in urls if u.startswith("ws:")], urls
        views = [u for u in urls if u.startswith(view_ws)]
        assert views and max(received[u] for u in views) > 0, (urls, received)
    finally:
        browser.close()
    # the gamepad's throttle reached the loop: it is in the recorded trajectory
    engine = open_database(server.db_url)
    try:
        with transaction(engine) as db:
            session = db.scalar(select(StudySession))
            row = db.scalar(
                select(Trajectory)
                .join(Trial, Trial.id == Trajectory.trial_id)
                .where(Trial.session_id == session.id, Trial.is_practice.is_(False))
            )
            frames = Frames.decode(row.data, row.encoding)
    finally:
        engine.dispose()
    assert frames.n >= 10
    assert np.median(frames.raw[:, 1]) > 0.3, "the gamepad's throttle did not reach the loop"
