"""``disco bench web``: the study app under a live browser, measured from outside.

It starts ``disco serve`` as a child process (free loopback ports, a temporary SQLite database
through ``DISCO_DATABASE_URL``, ``DISCO_ADMIN_PASSWORD`` set), logs in to the admin pages and
creates a study (``--task``, intersection by default: one No Copilot trial, no practice, no
demographics, the default ``[view]``) and a
participant link through the admin forms, then a headless Chromium (Debian's, through
Playwright; a fake gamepad from an init script overriding ``navigator.getGamepads``) opens the
link, starts the trial and drives it for ``seconds`` (:class:`app.bench_view.BrowserPad`: the
car brakes, then creeps along its lane, so its view keeps moving and the trial runs to its time
limit; the arm circles above the table), measured once the view moves steadily.

What it reports (one JSON object), measured between two reads of the admin API
``/api/admin/live`` taken ``seconds`` apart once the trial runs:

* ``input_hz``: input messages the server accepted for the session per second;
* ``scene_updates_per_s``: scene updates *delivered to the browser* per second — websocket
  messages with a body's pose that the participant page's view received, counted in the
  browser's page (:class:`app.bench_view.ViewCounter`), with the gaps between them
  (``scene_update_gap_p50_ms`` / ``_p95_ms`` / ``_max_ms``); ``viewer_batches_applied_per_s``:
  the same on the server's side, pose batches the session's viewer applied (one
  ``server.atomic()`` batch each: the study's ``[view] update_hz``);
* ``control_loop_jitter_p50_ms`` / ``_p99_ms`` / ``_max_ms``: ``|Δt − 100 ms|`` over the trial's
  control periods (:class:`study.runner.TickStats`, recorded by the loop's clock), and
  ``control_loop_late_p99_ms``: how late periods began behind their schedule;
* ``serve_peak_rss_mb``: the peak memory of the serve process tree (the server, the trial
  processes' fork server and the trial process), each page counted once: the largest sampled
  sum of the processes' proportional set sizes; ``serve_rss_hwm_sum_mb``: the sum of each
  process's own peak (``VmHWM``), which counts the libraries they share once per process;
* ``control_loop``: where the loop ran (``process`` / ``thread``), its pid and scheduling;
* ``targets`` / ``meets_targets`` (input ≥ 60 Hz, scene updates ≥ 30/s, jitter p99 ≤ 2 ms,
  RSS ≤ 1 GB) and the settings (``--task``: the study's task, intersection by default);
* with ``--training-job yield|run``: ``training_job``, what a training job started before the
  session did (steps before the trial, steps and paused time during the measurement;
  :mod:`app.bench_training`).
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.bench_view import FAKE_GAMEPAD, BrowserPad, ViewCounter
from core.settings import env_name, get_settings
from study.config import StudyConfig
from study.errors import StudyConfigError

CHROMIUM_ENV = env_name("test_chromium")  # the variable the browser tests read
CHROMIUM_ARGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)
VIEWPORT = {"width": 1100, "height": 650}
TARGETS = {
    "input_hz": 60.0,
    "scene_updates_per_s": 30.0,
    "control_loop_jitter_p99_ms": 2.0,
    "serve_peak_rss_mb": 1024.0,
}
BENCH_TASKS = ("intersection", "block-choice", "drawers")
MAX_SECONDS = 3000.0
WAIT_S = 180.0  # start-up bounds on a busy 2-core machine (imports, software WebGL)


class BenchError(ValueError):
    """The benchmark cannot run (no browser, the server did not start): one line for the CLI."""


# ----------------------------------------------------------------------------- the browser
def chromium_path() -> str:
    """The Chromium the browser tests use: ``$DISCO_TEST_CHROMIUM`` or ``/usr/bin/chromium``."""
    return get_settings().test_chromium


def browser_problems() -> list[str]:
    """What is missing to drive a browser (empty when Chromium and Playwright are there)."""
    problems = []
    path = chromium_path()
    if not (Path(path).is_file() and os.access(path, os.X_OK)):
        problems.append(
            f"{path} is missing: install Debian's chromium "
            "(scripts/install_chromium.sh, or as root: apt-get install -y chromium)"
        )
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        problems.append(
            "the playwright package is missing: pip install playwright (no browser download)"
        )
    return problems


# ----------------------------------------------------------------------------- memory
def _status_kib(pid: int, key: str) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _pss_kib(pid: int) -> int:
    """The process's proportional set size (``/proc/PID/smaps_rollup``), 0 if unreadable."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def descendants(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (from ``/proc/*/stat``; empty off Linux)."""
    parents: dict[int, int] = {}
    try:
        entries = os.listdir("/proc")
    except OSError:
        return []
    for name in entries:
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                stat = f.read()
            parents[int(name)] = int(stat.rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parents.items() if pp == p]
        out.extend(kids)
        todo.extend(kids)
    return out


@dataclass
class PeakMemory:
    """Peak resident memory of a process tree: each process's ``VmHWM`` (the kernel's own
    high-water mark) as last read, summed; and the largest sampled sum of ``VmRSS``."""

    pid: int
    hwm_kib: dict[int, int] = field(default_factory=dict)
    peak_rss_sum_kib: int = 0
    peak_pss_sum_kib: int = 0
    processes: int = 0

    def sample(self) -> None:
        """Read the tree once (cheap: a few small /proc files)."""
        pids = [self.pid, *descendants(self.pid)]
        self.processes = max(self.processes, len(pids))
        rss = pss = 0
        for p in pids:
            hwm = _status_kib(p, "VmHWM")
            if hwm:
                self.hwm_kib[p] = max(self.hwm_kib.get(p, 0), hwm)
            rss += _status_kib(p, "VmRSS")
            pss += _pss_kib(p)
        self.peak_rss_sum_kib = max(self.peak_rss_sum_kib, rss)
        self.peak_pss_sum_kib = max(self.peak_pss_sum_kib, pss)

    @property
    def peak_mb(self) -> float:
        """The tree's peak memory, each page counted once: the largest sampled sum of the
        processes' proportional set sizes (a page shared by k processes counts 1/k in each —
        the fork server and the trial processes share the imported libraries), in MiB."""
        return round(self.peak_pss_sum_kib / 1024.0, 1)

    @property
    def hwm_sum_mb(self) -> float:
        """Sum of the processes' own peaks (``VmHWM``; shared pages counted once per process:
        an upper bound), in MiB."""
        return round(max(sum(self.hwm_kib.values()), self.peak_rss_sum_kib) / 1024.0, 1)


# ----------------------------------------------------------------------------- the numbers
@dataclass(frozen=True)
class Sample:
    """One read of the session's counters on the server."""

    t: float  # monotonic seconds
    input_received: int
    viewer_updates: int
    frames: int  # control periods of the trial so far


def sample_from_row(row: dict[str, Any], t: float) -> Sample:
    """A :class:`Sample` from one row of ``/api/admin/live``."""
    run = row.get("run") or {}
    return Sample(
        t=t,
        input_received=int(row.get("input_received", 0)),
        viewer_updates=int(row.get("viewer_updates", 0)),
        frames=int(run.get("frames", 0)),
    )


def _rate(a: Sample, b: Sample, name: str) -> float:
    dt = b.t - a.t
    if dt <= 0:
        raise ValueError(f"samples must be taken in order (dt = {dt})")
    return round((getattr(b, name) - getattr(a, name)) / dt, 2)


def summarize(
    first: Sample,
    last: Sample,
    run: dict[str, Any],
    peak_mb: float,
    settings: dict[str, Any],
    viewer_clients: int | None = None,
    memory: PeakMemory | None = None,
    delivered: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The benchmark's JSON object from two samples, the last live-row ``run``, the peak and
    what the browser's view received over the same window (``delivered``:
    :meth:`app.bench_view.ViewCounter.window`; None: not counted)."""
    ticks = run.get("ticks") or {}
    seen = delivered or {}
    out: dict[str, Any] = {
        "input_hz": _rate(first, last, "input_received"),
        "scene_updates_per_s": seen.get("scene_updates_per_s"),
        "scene_update_gap_p50_ms": seen.get("scene_update_gap_p50_ms"),
        "scene_update_gap_p95_ms": seen.get("scene_update_gap_p95_ms"),
        "scene_update_gap_max_ms": seen.get("scene_update_gap_max_ms"),
        "viewer_batches_applied_per_s": _rate(first, last, "viewer_updates"),
        "control_loop_hz": _rate(first, last, "frames"),
        "control_loop_jitter_p50_ms": ticks.get("jitter_p50_ms"),
        "control_loop_jitter_p99_ms": ticks.get("jitter_p99_ms"),
        "control_loop_jitter_max_ms": ticks.get("jitter_max_ms"),
        "control_loop_late_p99_ms": ticks.get("late_p99_ms"),
        "control_periods": ticks.get("n"),
        "late_frames": run.get("late_frames"),
        "viewer_clients": viewer_clients,
        "serve_peak_rss_mb": peak_mb,
        "serve_rss_hwm_sum_mb": memory.hwm_sum_mb if memory is not None else None,
        "serve_processes": memory.processes if memory is not None else None,
        "control_loop": run.get("loop"),
        "measured_s": round(last.t - first.t, 2),
    }
    out["targets"] = {
        "input_hz": f">= {TARGETS['input_hz']:g}",
        "scene_updates_per_s": f">= {TARGETS['scene_updates_per_s']:g}",
        "control_loop_jitter_p99_ms": f"<= {TARGETS['control_loop_jitter_p99_ms']:g}",
        "serve_peak_rss_mb": f"<= {TARGETS['serve_peak_rss_mb']:g}",
    }
    jitter = out["control_loop_jitter_p99_ms"]
    scene = out["scene_updates_per_s"]
    out["meets_targets"] = {
        "input_hz": out["input_hz"] >= TARGETS["input_hz"],
        "scene_updates_per_s": scene is not None and scene >= TARGETS["scene_updates_per_s"],
        "control_loop_jitter_p99_ms": jitter is not None
        and jitter <= TARGETS["control_loop_jitter_p99_ms"],
        "serve_peak_rss_mb": peak_mb <= TARGETS["serve_peak_rss_mb"],
    }
    out["settings"] = settings
    return out


# ----------------------------------------------------------------------------- the server
def free_port() -> int:
    """A loopback port nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: The trial's condition per ``--copilot``. DiSCo plans at its task defaults (a plan every
#: frame) but blends with β = 1 — the executed action is the pad's — so the creeping car waits
#: out the measurement instead of being driven into a crash. State-Based has no β in a study (the
#: paper's): it drives, and the trial may end before ``seconds`` (``measured_s`` says so).
BENCH_CONDITIONS = {
    "none": 'label = "No Copilot"\ncopilot = "none"\n',
    "state-based": 'label = "State-Based"\ncopilot = "state-based"\n',
    "disco": 'label = "DiSCo"\ncopilot = "disco"\nbeta = 1.0\n',
}


def study_toml(
    time_limit_s: float,
    copilot: str = "none",
    task: str = "intersection",
    update_hz: float | None = None,
) -> str:
    """The benchmark's study: ``task`` (:data:`BENCH_TASKS`), one trial of ``copilot``
    (:data:`BENCH_CONDITIONS`), no practice or demographics, the ``[view]`` at its defaults
    or at ``update_hz``."""
    if copilot not in BENCH_CONDITIONS:
        raise BenchError(f"--copilot must be one of {sorted(BENCH_CONDITIONS)}, got {copilot!r}")
    if task not in BENCH_TASKS:
        raise BenchError(f"--task must be one of {', '.join(BENCH_TASKS)}, got {task!r}")
    return (
        f'task = "{task}"\n'
        'name = "disco bench web"\n'
        "trials_per_condition = 1\n"
        f"time_limit_s = {time_limit_s:g}\n"
        "demographics = []\n"
        "[practice]\nduration_s = 0\n"
        '[corruption]\nkind = "none"\n'
        + ("" if update_hz is None else f"[view]\nupdate_hz = {update_hz:g}\n")
        + "[[conditions]]\n"
        + BENCH_CONDITIONS[copilot]
    )


class ServeProcess:
    """``disco serve`` in a child process on free ports with a fresh database."""

    def __init__(
        self,
        workdir: Path,
        loop_process: bool = True,
        loop_priority: int | None = None,
        extra_args: tuple[str, ...] = (),
    ) -> None:
        self.workdir = workdir
        self.port, self.view_port = free_port(), free_port()
        while self.view_port == self.port:
            self.view_port = free_port()
        self.password = secrets.token_urlsafe(16)
        self.log_path = workdir / "serve.log"
        env = {
            **os.environ,
            env_name("database_url"): f"sqlite:///{workdir / 'bench.db'}",
            env_name("admin_password"): self.password,
        }
        cmd = [
            sys.executable,
            "-m",
            "app.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--view-port",
            str(self.view_port),
            "--no-demo",
            "--loop-process" if loop_process else "--no-loop-process",
            *(() if loop_priority is None else ("--loop-priority", str(loop_priority))),
            *extra_args,
        ]
        self._log = open(self.log_path, "w")  # noqa: SIM115 (closed in stop)
        self.proc = subprocess.Popen(
            cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
        )
        self.base = f"http://127.0.0.1:{self.port}"

    def log_tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text().splitlines()[-n:])
        except OSError:
            return ""

    def wait_ready(self, client: Any, timeout_s: float = WAIT_S) -> None:
        """Until ``/healthz`` answers; :class:`BenchError` if the process dies or never does."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise BenchError(f"disco serve exited ({self.proc.returncode}): {self.log_tail()}")
            try:
                if client.get("/healthz").status_code == 200:
                    return
            except Exception:
                pass
            time.sleep(0.25)
        raise BenchError(f"disco serve did not answer within {timeout_s:g} s: {self.log_tail()}")

    def stop(self) -> None:
        """Ctrl-C (trials in flight are recorded as aborted), then kill if it hangs."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()


def admin_login(client: Any, password: str) -> str:
    """Log in through the login form; returns the session's CSRF token."""
    page = client.get("/admin/login")
    m = re.search(r'name="csrf" value="([^"]+)"', page.text)
    if m is None:
        raise BenchError(f"no login form at /admin/login ({page.status_code})")
    r = client.post("/admin/login", data={"csrf": m.group(1), "password": password})
    if r.status_code != 303:
        raise BenchError(f"admin login failed ({r.status_code})")
    home = client.get("/admin")
    m = re.search(r'data-csrf="([^"]+)"', home.text)
    if m is None:
        raise BenchError("no CSRF token on the admin page")
    return m.group(1)


def create_links(
    client: Any,
    csrf: str,
    time_limit_s: float,
    copilot: str = "none",
    n: int = 1,
    task: str = "intersection",
    update_hz: float | None = None,
) -> tuple[int, dict[str, str]]:
    """Create the study and ``n`` participants through the admin forms: (study id,
    {participant code: link}) in the order the links page lists them."""
    toml = study_toml(time_limit_s, copilot, task, update_hz)
    r = client.post("/admin/studies", data={"csrf": csrf, "toml": toml})
    if r.status_code != 303:
        raise BenchError(f"creating the study failed ({r.status_code}): {r.text[:300]}")
    study_id = int(r.headers["location"].rstrip("/").rsplit("/", 1)[1])
    r = client.post(f"/admin/studies/{study_id}/participants", data={"csrf": csrf, "n": str(n)})
    rows = re.findall(r'<tr><td>([^<\s]+).*?data-copy="(https?://[^"]+/p/[^"]+)"', r.text, re.S)
    if r.status_code != 200 or len(rows) != n:
        raise BenchError(f"creating {n} participant link(s) failed ({r.status_code})")
    return study_id, dict(rows)


def create_link(
    client: Any,
    csrf: str,
    time_limit_s: float,
    copilot: str = "none",
    task: str = "intersection",
    update_hz: float | None = None,
) -> tuple[int, str]:
    """Create the study and one participant through the admin forms: (study id, link)."""
    study_id, links = create_links(client, csrf, time_limit_s, copilot, 1, task, update_hz)
    return study_id, next(iter(links.values()))


def split_live(payload: Any) -> tuple[list[dict[str, Any]], Any]:
    """``/api/admin/live``'s rows and its admission queue: a list of rows (no queue: None), or
    an object holding the rows (``sessions`` / ``rows``) beside ``admission``."""
    if isinstance(payload, list):
        return payload, None
    if isinstance(payload, dict):
        rows = payload.get("sessions", payload.get("rows", []))
        return (rows if isinstance(rows, list) else []), payload.get("admission")
    raise BenchError(f"unexpected /api/admin/live answer: {str(payload)[:200]}")


def live_row(client: Any, study_id: int) -> dict[str, Any] | None:
    """The study's row of ``/api/admin/live`` (None before the page attached)."""
    rows, _ = split_live(client.get("/api/admin/live").json())
    return next((r for r in rows if r["study_id"] == study_id), None)


# ----------------------------------------------------------------------------- the run
def _open_trial(page: Any, link: str) -> None:
    wait = int(WAIT_S * 1000)
    page.goto(link)
    page.click("#agree")
    page.wait_for_selector("form[action$='/instructions']", timeout=wait)
    page.click("#continue")
    page.wait_for_selector("#start:not([hidden])", timeout=wait)
    page.click("#start")
    page.wait_for_selector("#hud:not([hidden])", timeout=wait)


@contextlib.contextmanager
def participant_page(link: str, view: ViewCounter | None = None) -> Iterator[Any]:
    """A headless Chromium page (the fake gamepad installed) that has opened the participant
    ``link``, agreed, read the instructions and pressed Start; closed on exit. ``view`` counts
    what the page's 3-D view receives from the start."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_path(), args=list(CHROMIUM_ARGS))
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.add_init_script(FAKE_GAMEPAD)
            if view is not None:
                view.attach(page)
            _open_trial(page, link)
            yield page
        finally:
            browser.close()


def _wait_running(client: Any, study_id: int, min_frames: int) -> dict[str, Any]:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        row = live_row(client, study_id)
        run = (row or {}).get("run") or {}
        if run.get("phase") == "running" and run.get("frames", 0) >= min_frames:
            return row  # type: ignore[return-value]
        if run.get("phase") in ("finished", "error"):
            raise BenchError(f"the trial ended before the measurement: {run}")
        time.sleep(0.1)
    raise BenchError("the trial never started running")


def bench_web(
    seconds: float = 20.0,
    progress: bool = False,
    copilot: str = "none",
    loop_process: bool = True,
    loop_priority: int | None = None,
    training_job: str = "none",
    task: str = "intersection",
    update_hz: float | None = None,
) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); returns the JSON object. ``copilot``: the
    trial's condition; ``loop_process``: ``disco serve --loop-process`` or not;
    ``loop_priority``: ``disco serve --loop-priority`` (None: serve's default);
    ``training_job``: ``none``, or a training job on a scripted-expert set started before the
    session — ``yield`` (it pauses while the trial is live: the server's default) or ``run``
    (``--no-training-pause``: it trains through the trial at idle priority) — whose steps and
    paused time are reported beside the loop's jitter (``training_job``); ``task``: the
    study's task (:data:`BENCH_TASKS`); ``update_hz``: its ``[view] update_hz`` (None: the
    default)."""
    from app.bench_training import TRAINING_MODES

    if not (0 < seconds <= MAX_SECONDS):
        raise BenchError(f"--seconds must be in (0, {MAX_SECONDS:g}], got {seconds:g}")
    if training_job not in TRAINING_MODES:
        raise BenchError(f"--training-job must be one of {', '.join(TRAINING_MODES)}")
    try:  # refuses an unknown copilot, task or rate before anything starts
        study = StudyConfig.parse(tomllib.loads(study_toml(1.0, copilot, task, update_hz)))
    except StudyConfigError as exc:
        raise BenchError(f"--update-hz: {exc}") from None
    problems = browser_problems()
    if problems:
        raise BenchError("; ".join(problems))
    import httpx

    def say(msg: str) -> None:
        if progress:
            print(msg, file=sys.stderr, flush=True)

    time_limit_s = float(seconds) + 20.0  # the car settles to its creep, then outlasts the window
    job: dict[str, Any] | None = None
    with tempfile.TemporaryDirectory(prefix="disco-bench-web-") as tmp:
        set_id = None
        if training_job != "none":
            from app.bench_training import prepare_web_job

            say("recording a scripted-expert set for the training job ...")
            set_id = prepare_web_job(Path(tmp))
        serve = ServeProcess(
            Path(tmp),
            loop_process=loop_process,
            loop_priority=loop_priority,
            extra_args=("--no-training-pause",) if training_job == "run" else (),
        )
        memory = PeakMemory(serve.proc.pid)
        stop_sampling = threading.Event()

        def sample_memory() -> None:
            while not stop_sampling.is_set():
                memory.sample()
                stop_sampling.wait(0.25)

        sampler = threading.Thread(target=sample_memory, daemon=True)
        sampler.start()
        try:
            with httpx.Client(base_url=serve.base, timeout=30.0) as client:
                say(f"starting disco serve on ports {serve.port} / {serve.view_port} ...")
                serve.wait_ready(client)
                csrf = admin_login(client, serve.password)
                study_id, link = create_link(client, csrf, time_limit_s, copilot, task, update_hz)
                job_id = before = job_first = None
                if set_id is not None:
                    from app.bench_training import start_web_job, web_job

                    job_id = start_web_job(client, csrf, set_id)
                    say(f"training job {job_id}: waiting until it trains ...")
                    _poll("the training job trains", lambda: web_job(client, job_id)["step"] >= 10)
                    before = web_job(client, job_id)
                say("browser: consent, instructions, start ...")
                view = ViewCounter()
                with participant_page(link, view) as page:
                    row = _wait_running(client, study_id, min_frames=10)
                    started = time.monotonic() - row["run"]["frames"] * 0.1
                    pad = BrowserPad(task, view, started)
                    pad.drive(page, until=started + pad.settle_s)
                    row = live_row(client, study_id) or row
                    first = sample_from_row(row, time.monotonic())
                    if job_id is not None:
                        job_first = web_job(client, job_id)
                    last, run, clients = first, row["run"], row.get("viewer_clients")
                    say(f"measuring for {seconds:g} s ...")
                    end = first.t + seconds
                    while time.monotonic() < end:
                        pad.drive(page, until=min(end, time.monotonic() + 1.0))
                        row = live_row(client, study_id) or {}
                        if (row.get("run") or {}).get("phase") != "running":
                            break
                        last = sample_from_row(row, time.monotonic())
                        run, clients = row["run"], row.get("viewer_clients")
                    if last.t <= first.t:
                        raise BenchError("the trial ended before a second sample")
                    pad.drive(page, until=time.monotonic() + 0.2)  # events still on their way
                    delivered = view.window(first.t, last.t)
                    memory.sample()
                    if job_id is not None:
                        from app.bench_training import web_job, web_job_report

                        job = web_job_report(before, job_first, web_job(client, job_id))
        finally:
            stop_sampling.set()
            sampler.join(5)
            serve.stop()
    settings = {
        "seconds": float(seconds),
        "task": task,
        "view_update_hz": study.view.update_hz,
        "copilot": copilot,
        "loop_process": loop_process,
        "loop_priority": loop_priority,
        "corruption": "none",
        "control_period_ms": 100.0,
        "trial_time_limit_s": time_limit_s,
        "view_origin": "second port (split origins)",
        "input": "fake gamepad (init script), page sends at 100 Hz",
        "browser": chromium_path(),
        "browser_args": list(CHROMIUM_ARGS),
        "viewport": f"{VIEWPORT['width']}x{VIEWPORT['height']}",
        "cpus": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "training_job": training_job,
    }
    out = summarize(
        first,
        last,
        run,
        memory.peak_mb,
        settings,
        viewer_clients=clients,
        memory=memory,
        delivered=delivered,
    )
    out["view_sockets"] = view.sockets
    out["view_decode_errors"] = view.decode_errors
    if job is not None:
        out["training_job"] = job
    return out


def _poll(what: str, cond: Any, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.5)
    raise BenchError(f"gave up waiting: {what}")
