"""``disco bench web --participants N``: N live sessions at once through one real server.

It starts ``disco serve`` as :mod:`app.bench_web` does (free loopback ports, a temporary SQLite
database, the admin password through the environment; ``--max-live N`` where serve offers it,
``--loop-priority`` when given), creates an intersection study with one trial of the
``--copilot`` condition and N participant links through the admin forms, then runs N headless
participants (:mod:`app.bench_clients`: the HTTP pages, the input websocket at 100 Hz with a
scripted pad, a viser websocket client receiving the scene; optionally participant 1 is a real
headless Chromium instead). Every participant presses Start once its view has the scene; when
all N trials run, it measures ``seconds``.

What it reports (one JSON object), between two reads taken ``seconds`` apart:

* ``sessions``: one object per session — ``input_hz`` (input messages the server accepted per
  second), ``scene_updates_per_s`` (viewer messages with a pose the participant's viser client
  *received* per second; for the Chromium participant the pose batches the server pushed),
  ``control_loop_jitter_p50_ms`` / ``_p99_ms`` / ``_max_ms`` over the window's control periods
  (``|Δt − 100 ms|``, the loop's own clock), ``stutters`` and ``late_frames`` in the window,
  ``scheduling`` (where the loop ran, its pid, its and the planner's scheduling), and the
  whole trial's jitter beside it (``trial_jitter_p99_ms``: it includes the other sessions'
  start-up);
* ``serve_pss_mb``: the peak memory of the serve process tree (server, fork server, every trial
  process), each page counted once (the largest sampled sum of proportional set sizes; sampled
  every few seconds and at the window's start and end, not inside it: a PSS read walks every
  process's page tables);
* ``cpu``: CPU per process of the tree over the window (utime + stime from ``/proc/PID/stat``,
  in % of one core), the benchmark's own clients, and the machine's busy share;
* ``admission``: the server's admission queue as ``/api/admin/live`` reports it (null when the
  server has none);
* ``targets`` (:data:`TARGETS`) and ``meets_targets``.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
from websockets.exceptions import WebSocketException

from app.bench_clients import POLL_S, CreepPad, Participant, ParticipantError, send_inputs
from app.bench_web import (
    MAX_SECONDS,
    WAIT_S,
    BenchError,
    PeakMemory,
    ServeProcess,
    admin_login,
    browser_problems,
    chromium_path,
    create_links,
    participant_page,
    split_live,
    study_toml,
)

#: The targets of a load run: (comparison, value). Per session (every one must meet them):
#: loop jitter p99, stutters, input rate, scene updates delivered; for the server: memory; and
#: how many sessions were live at once.
TARGETS: dict[str, tuple[str, float]] = {
    "live_sessions": (">=", 8),
    "control_loop_jitter_p99_ms": ("<=", 2.0),
    "stutters": ("<=", 0),
    "input_hz": (">=", 60.0),
    "scene_updates_per_s": (">=", 10.0),
    "serve_pss_mb": ("<=", 3072.0),
}
SCENE_RATE = TARGETS["scene_updates_per_s"][1]
SCENE_DELAY_UPDATES = 1
"""How the scene-update target is checked: a window of ``w`` seconds holds at least
``floor(SCENE_RATE * w)`` pushes at one per control period, whatever its phase; the updates
delivered in it may fall short of that by this many — a delivery delay that grew by up to one
period between the window's start and its end — and still be one per period."""
SESSION_TARGETS = ("control_loop_jitter_p99_ms", "stutters", "input_hz", "scene_updates_per_s")
MAX_PARTICIPANTS = 64
CONTROL_DT_S = 0.1  # the intersection's control period (sim.tasks)
MEMORY_SAMPLE_S = 5.0  # PSS reads walk every process's page tables: not often, and not
# during the measured window (its start and end are sampled instead)
POLL_ADMIN_S = 5.0  # the admin list during the window (only with a browser participant)


# ----------------------------------------------------------------------------- /proc
def cpu_ticks(pid: int) -> tuple[int, int] | None:
    """``(utime + stime, threads)`` of ``pid`` in clock ticks (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12]), int(fields[17])
    except (OSError, ValueError, IndexError):
        return None


def machine_ticks() -> tuple[int, int]:
    """``(busy, total)`` clock ticks of all CPUs since boot (``/proc/stat``)."""
    try:
        with open("/proc/stat") as f:
            values = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
    total = sum(values[:8])  # without guest time (already counted in user)
    return total - idle, total


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def process_role(
    pid: int, root: int, trial_pids: dict[int, str], viewer_pids: dict[int, str] | None = None
) -> tuple[str, str | None]:
    """What process ``pid`` of the serve tree is: (role, participant code of its trial or
    viewer)."""
    if pid == root:
        return "server", None
    if pid in trial_pids:
        return "trial", trial_pids[pid]
    if viewer_pids and pid in viewer_pids:
        return "viewer", viewer_pids[pid]
    cmd = _cmdline(pid)
    if "forkserver" in cmd:
        return "fork server", None
    if "resource_tracker" in cmd:
        return "resource tracker", None
    return "other", None


def cpu_report(
    before: dict[int, tuple[int, int]],
    after: dict[int, tuple[int, int]],
    seconds: float,
    root: int,
    trial_pids: dict[int, str],
    viewer_pids: dict[int, str] | None = None,
) -> list[dict[str, Any]]:
    """CPU per process over ``seconds`` (% of one core) for the processes read both times."""
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    out = []
    for pid in sorted(set(before) & set(after)):
        role, code = process_role(pid, root, trial_pids, viewer_pids)
        used = (after[pid][0] - before[pid][0]) / hz
        out.append(
            {
                "pid": pid,
                "role": role,
                "participant": code,
                "threads": after[pid][1],
                "cpu_percent": round(100.0 * used / seconds, 1),
            }
        )
    return out


def _tree_ticks(root: int) -> dict[int, tuple[int, int]]:
    from app.bench_web import descendants

    out = {}
    for pid in [root, *descendants(root)]:
        t = cpu_ticks(pid)
        if t is not None:
            out[pid] = t
    return out


# ----------------------------------------------------------------------------- the numbers
def _pct(values: list[float], q: float) -> float | None:
    import numpy as np

    return round(float(np.percentile(values, q)), 1) if values else None


def _check(name: str, value: Any) -> bool:
    op, target = TARGETS[name]
    if value is None:
        return False
    return value >= target if op == ">=" else value <= target


def _delta(last: dict[str, Any], first: dict[str, Any], *keys: str) -> int | None:
    a, b = first, last
    for k in keys[:-1]:
        a, b = (a or {}).get(k) or {}, (b or {}).get(k) or {}
    if keys[-1] not in b:
        return None
    return int(b.get(keys[-1]) or 0) - int(a.get(keys[-1]) or 0)


def session_summary(
    first: dict[str, Any],
    last: dict[str, Any],
    window_s: float,
    trial_ticks: dict[str, Any] | None = None,
    delivered: tuple[int, float | None] | None = None,
    client: str = "protocol",
    inputs_sent: int | None = None,
    client_window_s: float | None = None,
) -> dict[str, Any]:
    """One session's object from its two ``/api/admin/live`` rows ``window_s`` apart (``last``
    read with the window's ticks), the whole trial's ticks, and what its clients did in their
    own window (``client_window_s``, default ``window_s``): ``inputs_sent``, ``delivered`` =
    (scene updates received, the largest gap between two in ms)."""
    cw = window_s if client_window_s is None else client_window_s
    run = last.get("run") or {}
    ticks = run.get("ticks") or {}
    stats = run.get("copilot_stats") or {}
    pushed = _delta(last, first, "viewer_updates") or 0
    out: dict[str, Any] = {
        "participant": last.get("participant"),
        "session_id": last.get("session_id"),
        "client": client,
        "input_hz": round((_delta(last, first, "input_received") or 0) / window_s, 2),
        "input_sent_hz": None if inputs_sent is None else round(inputs_sent / cw, 2),
        "scene_updates_per_s": None,
        "scene_updates_pushed_per_s": round(pushed / window_s, 2),
        "scene_update_gap_max_ms": None,
        "control_loop_hz": round((_delta(last, first, "run", "frames") or 0) / window_s, 2),
        "control_loop_jitter_p50_ms": ticks.get("jitter_p50_ms"),
        "control_loop_jitter_p99_ms": ticks.get("jitter_p99_ms"),
        "control_loop_jitter_max_ms": ticks.get("jitter_max_ms"),
        "control_loop_late_p99_ms": ticks.get("late_p99_ms"),
        "control_periods": ticks.get("n"),
        "stutters": _delta(last, first, "run", "copilot_stats", "stutters"),
        "warmup_frames": _delta(last, first, "run", "copilot_stats", "warmup_frames"),
        "late_frames": _delta(last, first, "run", "late_frames"),
        "plan_latency_p99_ms": stats.get("latency_p99_ms"),
        "scheduling": run.get("loop"),
        "viewer_pid": last.get("viewer_pid"),
        "trial_jitter_p99_ms": (trial_ticks or {}).get("jitter_p99_ms"),
        "trial_jitter_max_ms": (trial_ticks or {}).get("jitter_max_ms"),
        "trial_control_periods": (trial_ticks or {}).get("n"),
        "input_dropped": last.get("input_dropped"),
    }
    if delivered is not None:
        n, gap = delivered
        counted, counted_s = n, cw
        out["scene_update_gap_max_ms"] = None if gap is None else round(gap, 1)
    else:  # a browser: what the server pushed to its view
        counted, counted_s = pushed, window_s
    out["scene_updates_per_s"] = round(counted / counted_s, 2)
    meets = {}
    for name in SESSION_TARGETS:
        value = out[name]
        if name == "scene_updates_per_s":
            meets[name] = counted + SCENE_DELAY_UPDATES >= math.floor(SCENE_RATE * counted_s)
            continue
        meets[name] = _check(name, value)
    out["meets_targets"] = all(meets.values())
    out["misses"] = [k for k, ok in meets.items() if not ok]
    return out


def summarize_load(
    sessions: list[dict[str, Any]],
    pss_mb: float,
    participants: int,
    live_sessions: int,
) -> dict[str, Any]:
    """The run's ``worst`` values, ``targets`` and ``meets_targets`` from its sessions."""

    def worst(key: str, fn: Any) -> Any:
        values = [s[key] for s in sessions if s.get(key) is not None]
        return fn(values) if values else None

    w = {
        "control_loop_jitter_p99_ms": worst("control_loop_jitter_p99_ms", max),
        "control_loop_jitter_max_ms": worst("control_loop_jitter_max_ms", max),
        "stutters": worst("stutters", sum),
        "late_frames": worst("late_frames", sum),
        "input_hz": worst("input_hz", min),
        "scene_updates_per_s": worst("scene_updates_per_s", min),
    }
    meets = {
        "live_sessions": _check("live_sessions", live_sessions),
        **{
            name: bool(sessions) and all(name not in s["misses"] for s in sessions)
            for name in SESSION_TARGETS
        },
        "serve_pss_mb": _check("serve_pss_mb", pss_mb),
    }
    meets["all"] = all(meets.values())
    return {
        "participants": participants,
        "live_sessions": live_sessions,
        "worst": w,
        "targets": {k: f"{op} {v:g}" for k, (op, v) in TARGETS.items()},
        "meets_targets": meets,
    }


# ----------------------------------------------------------------------------- the run
def serve_offers(option: str) -> bool:
    """Whether ``disco serve`` has ``--option`` (e.g. ``max-live``, added by another change)."""
    from app.cli import serve

    return option.replace("-", "_") in inspect.signature(serve).parameters


def _rows(
    client: Any, ticks_last: int | None = None
) -> tuple[dict[str, dict[str, Any]], Any, float]:
    """The live rows by participant code, the admission queue, and when the server read its
    counters (the middle of the request, monotonic seconds)."""
    params = {} if ticks_last is None else {"ticks_last": ticks_last}
    sent = time.monotonic()
    r = client.get("/api/admin/live", params=params)
    at = 0.5 * (sent + time.monotonic())
    if r.status_code != 200:
        raise BenchError(f"/api/admin/live answered {r.status_code}: {r.text[:200]}")
    rows, admission = split_live(r.json())
    return {row["participant"]: row for row in rows}, admission, at


def _running(row: dict[str, Any] | None, min_frames: int = 0) -> bool:
    run = (row or {}).get("run") or {}
    return run.get("phase") == "running" and run.get("frames", 0) >= min_frames


def links_code(links: dict[str, str], link: str) -> str:
    """The participant code of ``link``."""
    return next(code for code, url in links.items() if url == link)


async def _until_running(client: Any, code: str, deadline: float) -> None:
    """Until participant ``code``'s trial runs; :class:`BenchError` if it ends or does not by
    ``deadline`` (monotonic seconds)."""
    while time.monotonic() < deadline:
        rows, _, _ = await asyncio.to_thread(_rows, client)
        run = (rows.get(code) or {}).get("run") or {}
        if run.get("phase") == "running":
            return
        if run.get("phase") in ("finished", "error"):
            keys = ("phase", "status", "outcome", "reason", "message", "detail", "frames")
            why = {k: run.get(k) for k in keys}
            raise BenchError(f"the trial of {code} ended before it ran: {why}")
        await asyncio.sleep(0.25)
    raise BenchError(f"the trial of {code} did not start running in time")


class _Chromium:
    """Participant 1 as a real headless Chromium (sync Playwright on its own thread)."""

    def __init__(self, link: str) -> None:
        self.link = link
        self.ready = threading.Event()
        self.stop = threading.Event()
        self.error: str | None = None
        self.thread = threading.Thread(target=self._run, daemon=True, name="bench-chromium")

    def _run(self) -> None:
        try:
            with participant_page(self.link):
                self.ready.set()
                self.stop.wait()
        except Exception as exc:  # reported by the run, which then stops
            self.error = f"{type(exc).__name__}: {exc}"
            self.ready.set()


async def _drive(
    client: Any,
    links: dict[str, str],
    chromium: _Chromium | None,
    pad: CreepPad,
    seconds: float,
    wait_s: float,
    root: int,
    say: Any,
    memory: PeakMemory,
    quiet: threading.Event,
) -> dict[str, Any]:
    """Open every participant, start every trial, measure ``seconds`` once all run (``memory``
    sampled just before and after, ``quiet`` set in between for the background sampler)."""
    codes = list(links)
    protocol = [
        Participant(c, links[c], pad)
        for c in codes
        if chromium is None or links[c] != chromium.link
    ]
    stop = asyncio.Event()
    ticker: asyncio.Task[int] | None = None
    try:
        say(f"{len(protocol)} protocol participants: pages, input, view ...")
        try:
            await asyncio.gather(*(p.open() for p in protocol))
            await asyncio.gather(*(p.connect() for p in protocol))
            ticker = asyncio.create_task(send_inputs(protocol, stop))
            await asyncio.wait_for(
                asyncio.gather(*(p.scene_ready.wait() for p in protocol)), timeout=WAIT_S
            )
            # Start one after another, each once the one before runs, as participants arrive:
            # every trial process builds its copilot on start (DiSCo: seconds of CPU), and N at
            # once on two cores can outlast the server's ready timeout
            deadline = time.monotonic() + wait_s
            for i, p in enumerate(protocol):
                say(f"participant {p.code}: start ({i + 1} of {len(protocol)}) ...")
                await p.begin()
                await _until_running(client, p.code, deadline)
        except (ParticipantError, httpx.HTTPError, WebSocketException) as exc:
            raise BenchError(f"a participant failed: {exc!r}") from None
        except TimeoutError:
            errors = {p.code: p.error for p in protocol if not p.scene_ready.is_set()}
            raise BenchError(f"views without their scene after {WAIT_S:g} s: {errors}") from None
        if chromium is not None:
            say("chromium: consent, instructions, start ...")
            chromium.thread.start()
            await asyncio.to_thread(chromium.ready.wait, WAIT_S)
            if chromium.error or not chromium.ready.is_set():
                raise BenchError(f"the browser participant failed: {chromium.error}")
        say(f"waiting for all {len(codes)} trials to run ...")
        # measure once every car cruises (braked and stopped, a car's pose is not sent)
        settled = int(pad.settle_s / CONTROL_DT_S)
        while True:
            rows, _, _ = await asyncio.to_thread(_rows, client)
            if all(_running(rows.get(c), min_frames=settled) for c in codes):
                break
            ended = [
                c
                for c in codes
                if ((rows.get(c) or {}).get("run") or {}).get("phase") in ("finished", "error")
            ]
            if ended:
                keys = ("phase", "status", "outcome", "reason", "detail", "frames")
                runs = {c: {k: (rows[c].get("run") or {}).get(k) for k in keys} for c in ended}
                raise BenchError(f"trials ended before the measurement: {runs}")
            if time.monotonic() > deadline:
                waiting = [c for c in codes if not _running(rows.get(c), settled)]
                raise BenchError(f"not every trial ran within {wait_s:g} s: waiting {waiting}")
            await asyncio.sleep(0.5)
        say(f"all {len(codes)} running; measuring for {seconds:g} s ...")
        await asyncio.to_thread(memory.sample)
        quiet.set()
        t0 = time.monotonic()  # the clients' and the CPU window: their counters now and at t1
        c0 = {p.code: p.counts.inputs_sent for p in protocol}
        ticks0, machine0 = _tree_ticks(root), machine_ticks()
        own0 = cpu_ticks(os.getpid())
        first, admission0, s0 = await asyncio.to_thread(_rows, client)
        end = t0 + seconds
        live = len(codes)
        next_admin = t0 + POLL_ADMIN_S
        browser_running = chromium is not None  # it ran when the window began (all trials did)
        while time.monotonic() < end:
            # a trial that ends (State-Based may drive to an exit) ends the window: the clients'
            # own status polls say so; the admin list (a read of every session) only for the
            # browser, and rarely — it is load the measurement would add
            await asyncio.sleep(min(POLL_S, max(0.0, end - time.monotonic())))
            running = sum((p.status.get("run") or {}).get("phase") == "running" for p in protocol)
            if chromium is not None and time.monotonic() >= next_admin:
                next_admin += POLL_ADMIN_S
                rows, _, _ = await asyncio.to_thread(_rows, client)
                browser_running = _running(rows.get(links_code(links, chromium.link)))
            running += browser_running  # as last read, between the rare admin reads
            live = min(live, running)
            if live < len(codes):
                break
        periods = max(2, int((time.monotonic() - s0) / CONTROL_DT_S))
        t1 = time.monotonic()
        c1 = {p.code: p.counts.inputs_sent for p in protocol}
        ticks1, machine1 = _tree_ticks(root), machine_ticks()
        own1 = cpu_ticks(os.getpid())
        last, admission, s1 = await asyncio.to_thread(_rows, client, periods)
        window, server_window = t1 - t0, s1 - s0
        whole, _, _ = await asyncio.to_thread(_rows, client)
        quiet.clear()
        await asyncio.to_thread(memory.sample)
    finally:
        stop.set()
        late_ticks = await ticker if ticker is not None else 0
        await asyncio.gather(*(p.close() for p in protocol), return_exceptions=True)

    sessions = []
    by_code = {p.code: p for p in protocol}
    for code in codes:
        if code not in first or code not in last:
            raise BenchError(f"participant {code} has no live row")
        p = by_code.get(code)
        delivered = sent = None
        if p is not None:
            times = [t for t in p.counts.update_times if t0 <= t <= t1]
            gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
            delivered = (len(times), 1e3 * max(gaps) if gaps else None)
            sent = c1[code] - c0[code]
        trial_ticks = ((whole.get(code) or {}).get("run") or {}).get("ticks")
        s = session_summary(
            first[code],
            last[code],
            server_window,
            trial_ticks,
            delivered,
            client="protocol" if p is not None else "chromium",
            inputs_sent=sent,
            client_window_s=window,
        )
        if p is not None:
            s["view_messages"] = p.counts.view_messages
            s["view_closed"] = p.view_closed
            s["view_decode_errors"] = p.counts.decode_errors
            s["client_error"] = p.error
            lat = [1e3 * d for t, d in p.counts.poll_latencies if t0 <= t <= t1]
            s["status_polls_per_s"] = round(len(lat) / window, 2)
            s["status_latency_p50_ms"] = _pct(lat, 50.0)
            s["status_latency_p99_ms"] = _pct(lat, 99.0)
            s["status_poll_errors"] = p.counts.poll_errors
        sessions.append(s)
    trial_pids = {
        int(s["scheduling"]["pid"]): s["participant"]
        for s in sessions
        if (s.get("scheduling") or {}).get("where") == "process"
    }
    viewer_pids = {int(s["viewer_pid"]): s["participant"] for s in sessions if s.get("viewer_pid")}
    hz = os.sysconf("SC_CLK_TCK")
    processes = cpu_report(ticks0, ticks1, window, root, trial_pids, viewer_pids)
    busy = machine1[0] - machine0[0]
    total = machine1[1] - machine0[1]
    cpu = {
        "window_s": round(window, 2),
        "processes": processes,
        "serve_total_percent": round(sum(p["cpu_percent"] for p in processes), 1),
        "bench_clients_percent": (
            round(100.0 * (own1[0] - own0[0]) / hz / window, 1) if own0 and own1 else None
        ),
        "machine_busy_percent": (
            round(100.0 * (os.cpu_count() or 1) * busy / total, 1) if total > 0 else None
        ),
        "cpus": os.cpu_count(),
    }
    return {
        "sessions": sessions,
        "live_sessions": live,
        "measured_s": round(window, 2),
        "cpu": cpu,
        "admission": admission if admission is not None else admission0,
        "client_ticks_late": late_ticks,
    }


def bench_load(
    participants: int,
    seconds: float = 20.0,
    copilot: str = "none",
    loop_process: bool = True,
    loop_priority: int | None = None,
    browser: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the load benchmark (see the module docstring); returns the JSON object.
    ``browser``: participant 1 is a real headless Chromium."""
    if not (1 <= participants <= MAX_PARTICIPANTS):
        raise BenchError(f"--participants must be in [1, {MAX_PARTICIPANTS}], got {participants}")
    if not (0 < seconds <= MAX_SECONDS):
        raise BenchError(f"--seconds must be in (0, {MAX_SECONDS:g}], got {seconds:g}")
    study_toml(1.0, copilot)  # refuses an unknown copilot before anything starts
    if browser:
        problems = browser_problems()
        if problems:
            raise BenchError("; ".join(problems))

    began = time.monotonic()

    def say(msg: str) -> None:
        if progress:
            print(f"[{time.monotonic() - began:6.1f} s] {msg}", file=sys.stderr, flush=True)

    # every trial runs braked, then creeping, until the measurement is over: room for the
    # other sessions' start-up (each forks, loads its copilot, builds its view) and S
    wait_s = WAIT_S + 20.0 * participants
    time_limit_s = min(3600.0, float(seconds) + wait_s + 15.0)
    pad = CreepPad.for_trial(time_limit_s)
    max_live = serve_offers("max-live")
    extra = ("--max-live", str(participants)) if max_live else ()
    with tempfile.TemporaryDirectory(prefix="disco-bench-load-") as tmp:
        serve = ServeProcess(
            Path(tmp), loop_process=loop_process, loop_priority=loop_priority, extra_args=extra
        )
        memory = PeakMemory(serve.proc.pid)
        stop_sampling = threading.Event()

        quiet = threading.Event()  # set during the measured window

        def sample_memory() -> None:
            while not stop_sampling.is_set():
                if not quiet.is_set():
                    memory.sample()
                stop_sampling.wait(MEMORY_SAMPLE_S)

        sampler = threading.Thread(target=sample_memory, daemon=True)
        sampler.start()
        chromium: _Chromium | None = None
        try:
            with httpx.Client(base_url=serve.base, timeout=60.0) as client:
                say(f"starting disco serve on ports {serve.port} / {serve.view_port} ...")
                serve.wait_ready(client)
                csrf = admin_login(client, serve.password)
                _, links = create_links(client, csrf, time_limit_s, copilot, participants)
                if browser:
                    chromium = _Chromium(next(iter(links.values())))
                try:
                    out = asyncio.run(
                        _drive(
                            client,
                            links,
                            chromium,
                            pad,
                            seconds,
                            wait_s,
                            serve.proc.pid,
                            say,
                            memory,
                            quiet,
                        )
                    )
                except BenchError as exc:
                    tail = serve.log_tail()
                    raise BenchError(f"{exc}\n(disco serve's log ends:)\n{tail}") from None
                memory.sample()
        finally:
            if chromium is not None:
                chromium.stop.set()
                if chromium.thread.is_alive():
                    chromium.thread.join(30)
            stop_sampling.set()
            sampler.join(5)
            serve.stop()
    summary = summarize_load(out["sessions"], memory.peak_mb, participants, out["live_sessions"])
    settings = {
        "seconds": float(seconds),
        "participants": participants,
        "task": "intersection",
        "copilot": copilot,
        "loop_process": loop_process,
        "loop_priority": loop_priority,
        "max_live": participants if max_live else None,
        "corruption": "none",
        "control_period_ms": 1e3 * CONTROL_DT_S,
        "trial_time_limit_s": time_limit_s,
        "input": (
            f"scripted gamepad at 100 Hz: brake for {pad.brake_s:.2f} s, then cruise at "
            f"{pad.cruise_m_s:g} m/s holding the lane's heading"
        ),
        "browser": chromium_path() if browser else None,
        "cpus": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }
    return {
        "participants": participants,
        "sessions": out["sessions"],
        "serve_pss_mb": memory.peak_mb,
        "serve_rss_hwm_sum_mb": memory.hwm_sum_mb,
        "serve_processes": memory.processes,
        "cpu": out["cpu"],
        "admission": out["admission"],
        "measured_s": out["measured_s"],
        "client_ticks_late": out["client_ticks_late"],
        **{k: v for k, v in summary.items() if k != "participants"},
        "settings": settings,
    }
