"""The installable app: build the wheel from this checkout's files, install it into a fresh
virtual environment outside the checkout, and run `<venv>/bin/disco serve` in an empty folder:
the admin logs in through the login form, creates a study and a participant link through the
admin forms, and the participant's first page (consent) and the next (the instructions) load.

What the wheel must carry is checked by running it: the templates and static files (the pages),
the migrations (the database is made), the shipped checkpoints (the demo studies' copilot
conditions load them from site-packages: the banner names none unavailable) and the C sources
(compiled at first use into this test's kernel cache).

Dependencies: the fresh venv gets only the wheel (`pip install --no-deps --no-index`, so
nothing is downloaded); the libraries come from the venv running the tests, made visible by
one `.pth` file listing that venv's site-packages. A folder a `.pth` line adds is put on
`sys.path` as it is — the `.pth` files *in* it are not processed — so the project venv's
editable install of the checkout (its `__editable__…pth` finder) never runs, and `import app`
finds the wheel's copy: asserted by `app.__file__` lying under the fresh venv. Installing the
dependencies from an index would test the same files and need the network.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.harness import REPO, WAIT_S, free_ports

pytestmark = pytest.mark.slow

PASSWORD = "wheel-test-password"
HTTP_TIMEOUT_S = 60.0  # a busy 2-core machine (the server warming up) answers late
STUDY_TOML = """task = "intersection"
name = "wheel study"
trials_per_condition = 1
demographics = []
[practice]
duration_s = 0
[[conditions]]
label = "No Copilot"
copilot = "none"
"""


def _checkout_files(dest: Path) -> Path:
    """This checkout's tracked and untracked-not-ignored files, copied to ``dest`` (a clean
    tree: no build/ left over from an earlier build can slip stale files into the wheel)."""
    git = shutil.which("git")
    if git is None or not (REPO / ".git").exists():
        pytest.skip("needs the git checkout to list the project's files")
    listed = subprocess.run(
        [git, "-C", str(REPO), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        check=True,
        capture_output=True,
    ).stdout.split(b"\0")
    for rel in filter(None, (name.decode() for name in listed)):
        src = REPO / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def _run(*cmd: str | Path, cwd: Path | None = None, env: dict[str, str] | None = None) -> str:
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True)
    assert r.returncode == 0, f"{cmd}: {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    return r.stdout


def _clean_env(**extra: str) -> dict[str, str]:
    """The environment without this checkout on the path and without any DISCO_* variable."""
    drop = ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")
    env = {k: v for k, v in os.environ.items() if not k.startswith("DISCO_") and k not in drop}
    return env | extra


def test_the_wheel_installs_and_serves_from_an_empty_folder(tmp_path: Path) -> None:
    src = _checkout_files(tmp_path / "src")
    dist = tmp_path / "dist"
    _run(sys.executable, "-m", "pip", "wheel", src, "--no-deps", "--no-build-isolation",
         "--no-index", "-q", "-w", dist)  # fmt: skip
    (wheel,) = dist.glob("disco_study-*.whl")

    venv = tmp_path / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", venv)
    py = venv / "bin" / "python"
    _run(sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index",
         "-q", wheel)  # fmt: skip
    fresh_site = Path(_run(py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])")
                      .strip())  # fmt: skip
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (fresh_site / "_disco_test_dependencies.pth").write_text("\n".join(sorted(deps)) + "\n")

    empty = tmp_path / "empty"
    empty.mkdir()
    where = _run(py, "-c", "import app, policies; print(app.__file__); print(policies.__file__)",
                 cwd=empty, env=_clean_env()).split()  # fmt: skip
    for path in where:
        assert Path(path).is_relative_to(venv), f"imported from {path}, not the fresh venv"

    port, view_port = free_ports(2)
    kernels = tmp_path / "kernels"
    env = _clean_env(DISCO_ADMIN_PASSWORD=PASSWORD, DISCO_KERNEL_CACHE=str(kernels))
    proc = subprocess.Popen(
        [venv / "bin" / "disco", "serve", "--port", str(port), "--view-port", str(view_port)],
        cwd=empty,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout or ()), daemon=True)
    reader.start()
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + WAIT_S
        while not any("links are shown once" in x for x in lines):
            assert proc.poll() is None and time.monotonic() < deadline, "".join(lines)
            time.sleep(0.1)
        out = "".join(lines)
        assert "unavailable" not in out, out  # the shipped checkpoints were found
        assert "admin password: from $DISCO_ADMIN_PASSWORD" in out
        assert (empty / "disco.db").is_file()  # the default database, in the working folder
        with httpx.Client(base_url=base, timeout=HTTP_TIMEOUT_S, follow_redirects=True) as client:
            deadline = time.monotonic() + WAIT_S
            while True:
                try:
                    if client.get("/healthz").status_code == 200:
                        break
                except httpx.HTTPError:
                    if time.monotonic() > deadline:
                        raise
                time.sleep(0.2)
            # the admin logs in through the form, with its CSRF token
            page = client.get("/admin/login")
            csrf = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)
            r = client.post("/admin/login", data={"csrf": csrf, "password": PASSWORD})
            assert r.status_code == 200 and str(r.url).endswith("/admin"), (r.url, r.text[:300])
            csrf = re.search(r'data-csrf="([^"]+)"', r.text).group(1)
            r = client.post(
                "/admin/studies", data={"csrf": csrf, "toml": STUDY_TOML}, follow_redirects=False
            )
            assert r.status_code == 303, r.text
            study_id = int(r.headers["location"].rstrip("/").rsplit("/", 1)[1])
            r = client.post(
                f"/admin/studies/{study_id}/participants", data={"csrf": csrf, "n": "1"}
            )
            (link,) = re.findall(r'data-copy="(http://[^"]+/p/[^"]+)"', r.text)
            # the participant: consent, then the instructions with the device check
            page = client.get(link)
            assert page.status_code == 200 and 'id="agree"' in page.text
            assert client.get("/static/participant.js").status_code == 200
            r = client.post(f"{link}/consent", data={"agree": "yes"})
            assert r.status_code == 200 and "/instructions" in r.text, r.text[:500]
        built = list(kernels.rglob("*.so"))
        assert built, f"no C kernel was compiled from the wheel's sources into {kernels}"
    finally:
        if proc.poll() is None:
            proc.send_signal(2)  # Ctrl-C
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
