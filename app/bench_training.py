"""Training jobs measured: how fast a job yields to a trial (``disco bench training``), and the
training job beside a live session that ``disco bench web --training-job`` runs.

``disco bench training``: a fresh SQLite database, a scripted-expert demo set of the task, one
job with the task's shipped recipe run by the real supervisor in its real low-priority process.
Once it trains, "a trial goes live" ``pauses`` times (the supervisor's ``trial_live`` turns
true), ``run_s`` apart, each held ``hold_s``; reported per pause: from the trial going live to
the job process standing still (``pause_latency_*``: the supervisor's poll, at most
:data:`TICK_S`, plus the rest of the optimizer step in flight), and from the supervisor's
command to it (``command_to_pause_*``); and the time per optimizer step while it runs (its
process gets only CPU time nothing else wants, so this depends on what else runs).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

TICK_S = 0.1  # the supervisor's poll of trial_live (JobSupervisor's default tick_s)
WAIT_S = 600.0


class BenchTrainingError(ValueError):
    """The benchmark cannot run or did not get a result (one line for the CLI)."""


def _wait(what: str, cond: Any, timeout: float = WAIT_S) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.01)
    raise BenchTrainingError(f"gave up waiting: {what}")


def expert_set(engine: Any, task: str, episodes: int, name: str = "bench expert set") -> int:
    """A demo set of ``episodes`` scripted-expert episodes of ``task``; its id."""
    from sim.recording import record_demos
    from study.demo_sets import import_demos

    demos = record_demos(task, episodes=episodes, progress=False)
    return import_demos(engine, demos, name, source="expert")


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p90": None, "max": None}
    ordered = sorted(values)
    p90 = ordered[min(len(ordered) - 1, int(round(0.9 * (len(ordered) - 1))))]
    return {
        "p50": round(statistics.median(ordered) * 1e3, 1),
        "p90": round(p90 * 1e3, 1),
        "max": round(ordered[-1] * 1e3, 1),
    }


def bench_training(
    task: str = "intersection",
    pauses: int = 10,
    episodes: int = 20,
    run_s: float = 2.0,
    hold_s: float = 1.0,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the pause benchmark (module docstring); returns its JSON object."""
    from sim.tasks import task_spec
    from study.db import open_database
    from study.job_supervisor import JobSupervisor
    from study.session.owners import Lease
    from study.training_jobs import cancel_job, get_job, queue_training

    spec = task_spec(task)
    if not 1 <= pauses <= 1000:
        raise BenchTrainingError(f"--pauses must be 1 to 1000, got {pauses}")
    if not 2 <= episodes <= 10_000:
        raise BenchTrainingError(f"--episodes must be 2 to 10000, got {episodes}")

    def say(msg: str) -> None:
        if progress:
            print(msg, flush=True)

    with tempfile.TemporaryDirectory(prefix="disco-bench-training-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        engine = open_database(url)
        say(f"recording {episodes} expert episodes of {task} ...")
        set_id = expert_set(engine, task, episodes)
        job_id = queue_training(engine, task=task, source=f"set:{set_id}")
        recipe = get_job(engine, job_id).recipe
        lease = Lease(engine, "bench").register()
        live = threading.Event()
        sup = JobSupervisor(
            engine, lease.id, url, Path(tmp) / "jobs", trial_live=live.is_set, tick_s=TICK_S
        ).start()
        latencies: list[float] = []
        rates: list[float] = []
        try:
            say("starting the job process ...")
            _wait("the job trains", lambda: (sup.status()["step"] or 0) >= 3)
            status = sup.status()
            for i in range(pauses):
                step0, t0 = sup.status()["step"], time.monotonic()
                time.sleep(run_s)
                step1, t1 = sup.status()["step"], time.monotonic()
                if step1 > step0:
                    rates.append((t1 - t0) / (step1 - step0))
                asked = time.monotonic()
                live.set()
                since = _wait("the job paused", lambda: sup.status()["paused_since"])
                latencies.append(since - asked)
                time.sleep(hold_s)
                live.clear()
                _wait("the job went on", lambda: not sup.status()["paused"])
                say(f"pause {i + 1}/{pauses}: {1e3 * latencies[-1]:.0f} ms")
            commands = list(sup.pause_latencies_s)
            cancel_job(engine, job_id)
            _wait("the job ended", lambda: get_job(engine, job_id).ended)
        finally:
            sup.stop()
            lease.release()
            engine.dispose()
    step_ms = round(statistics.median(rates) * 1e3, 1) if rates else None
    return {
        "task": task,
        "pauses": pauses,
        "pause_latency_ms": _stats(latencies),
        "command_to_pause_ms": _stats(commands),
        "supervisor_tick_ms": TICK_S * 1e3,
        "step_ms_p50": step_ms,
        "job": {
            "recipe": recipe,
            "scheduling": status["scheduling"],
            "demo_episodes": episodes,
            "obs_dim": spec.obs_dim,
            "action_dim": spec.action_dim,
        },
        "settings": {
            "run_s": run_s,
            "hold_s": hold_s,
            "cpus": os.cpu_count(),
            "load_avg_1m": round(os.getloadavg()[0], 2),
        },
    }


# ------------------------------------------------------------------ beside disco bench web
TRAINING_MODES = ("none", "yield", "run")
"""``disco bench web --training-job``: none; a job that yields to the trial (the server's
default); one that keeps running through it at idle priority (``--no-training-pause``)."""


def prepare_web_job(workdir: Path, episodes: int = 20) -> int:
    """Before ``disco bench web`` starts its server: the database it will use
    (``workdir/bench.db``, schema upgraded) with a scripted-expert intersection set; its id."""
    from study.db import open_database

    engine = open_database(f"sqlite:///{workdir / 'bench.db'}")
    try:
        return expert_set(engine, "intersection", episodes)
    finally:
        engine.dispose()


def start_web_job(client: Any, csrf: str, set_id: int) -> int:
    """Start the job through the admin form (the shipped intersection recipe); its id."""
    r = client.post(
        "/admin/training",
        data={"csrf": csrf, "set_id": str(set_id), "policy": "diffusion", "size": "small"},
    )
    if r.status_code != 303:
        raise BenchTrainingError(f"starting the training job failed ({r.status_code})")
    return int(r.headers["location"].rsplit("-", 1)[1])


def web_job(client: Any, job_id: int) -> dict[str, Any]:
    """The job as ``/api/admin/training/{id}`` has it now."""
    r = client.get(f"/api/admin/training/{job_id}")
    if r.status_code != 200:
        raise BenchTrainingError(f"reading training job {job_id} failed ({r.status_code})")
    return dict(r.json())


def web_job_report(
    before: dict[str, Any], first: dict[str, Any], last: dict[str, Any]
) -> dict[str, Any]:
    """What the job did: ``before`` the trial (as the browser pressed Start), at the first and
    the last sample of the measurement."""
    return {
        "status": last["status"],
        "scheduling": last.get("scheduling"),
        "steps_before_trial": before["step"],
        "steps_during_measurement": last["step"] - first["step"],
        "paused_s_during_measurement": round(last["paused_s"] - first["paused_s"], 1),
        "paused_s_total": last["paused_s"],
        "step_at_end": last["step"],
        "total_steps": last["total_steps"],
    }
