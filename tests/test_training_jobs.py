"""Training jobs, on SQLite and on PostgreSQL: queued with every value checked, run by the real
supervisor in a real low-priority process (SCHED_IDLE), paused while a trial is live, cancelled,
failed cleanly on a full disk (a real ENOSPC from /dev/full), resumed bit for bit after the
server was killed (its job process dies with it), failed with the reason when it was killed
before any state was saved; the admin form and the ``disco jobs`` / ``disco train --demos SET``
commands.

Waits are bounded by :data:`WAIT_S` (liveness on a busy 2-core machine, never a speed claim).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.engine import Engine

from policies.checkpoint import SHIPPED_DIR, load_checkpoint
from policies.files import part_path
from policies.recipe import JobRecipe
from policies.training import Trainer
from sim.demos import Demos
from sim.recording import record_demos
from study.db import open_database, transaction
from study.demo_sets import import_demos, set_to_demos
from study.errors import NotFoundError, StateError
from study.job_supervisor import JobSupervisor
from study.models import PolicyCheckpoint
from study.session.owners import Lease, process_alive, process_start
from study.training_jobs import (
    NO_STATE,
    STATE_FILE,
    TrainingJobError,
    cancel_job,
    get_job,
    job_folder,
    list_jobs,
    queue_training,
    recover_jobs,
)

pytestmark = pytest.mark.usefixtures("one_thread")

WAIT_S = 180.0
TINY = {"down_dims": (8, 16)}


# ----------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def demos() -> Demos:
    """Two scripted-expert intersection episodes (recorded once per module)."""
    return record_demos("intersection", episodes=2, progress=False)


@pytest.fixture(scope="module")
def drawers_demos() -> Demos:
    return record_demos("drawers", episodes=2, progress=False)


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    e = open_database(db_url)
    yield e
    e.dispose()


@pytest.fixture
def set_id(engine: Engine, demos: Demos) -> int:
    return import_demos(engine, demos, "s")


def wait_for(what: str, cond: Callable[[], Any], timeout: float = WAIT_S) -> Any:
    """``cond()`` once it is truthy; fails naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"never happened: {what}")


def register_row(engine: Engine, job: Any, path: Path) -> int:
    """A real registry row for the trained file (what ``on_checkpoint`` does, minus the
    registry's own code, which lives on another branch)."""
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    with transaction(engine) as db:
        row = PolicyCheckpoint(
            name=f"{job.task}-{job.policy}-job{job.id}",
            task=job.task,
            kind=job.policy,
            path=str(path),
            sha256=digest,
            source="trained",
            dataset=job.dataset,
            dataset_sha256=job.dataset_sha256,
            recipe=job.recipe,
        )
        db.add(row)
        db.flush()
        return int(row.id)


@contextmanager
def supervisor(
    engine: Engine, url: str, jobs_dir: Path, live: Callable[[], bool] | None = None
) -> Iterator[JobSupervisor]:
    """A supervisor under a lease of its own (a server, for the jobs' purposes)."""
    lease = Lease(engine, "server").register()
    sup = JobSupervisor(
        engine,
        lease.id,
        url,
        jobs_dir,
        trial_live=live,
        on_checkpoint=register_row,
        evaluate_after=False,
        poll_s=0.2,
    ).start()
    try:
        yield sup
    finally:
        sup.stop()
        lease.release()


def ended(engine: Engine, job_id: int) -> Any:
    job = get_job(engine, job_id)
    return job if job.ended else None


def thread_policies(pid: int) -> set[int]:
    """The scheduling policy of every thread of ``pid`` (/proc/PID/task/*/stat, field 41)."""
    out = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        stat = (task / "stat").read_text()
        out.add(int(stat[stat.rindex(")") + 2 :].split()[38]))
    return out


def reference(engine: Engine, set_id: int, recipe: JobRecipe) -> Any:
    """The uninterrupted run of ``recipe`` on the set, in this process (one thread)."""
    d = set_to_demos(engine, set_id)
    config = recipe.config(int(d.obs.shape[1]), int(d.actions.shape[1]))
    ckpt = Trainer(d, config, recipe.steps, recipe.seed, task="intersection").run()
    assert ckpt is not None
    return ckpt


# ---------------------------------------------------------------------- running a job
def test_a_tiny_job_runs_to_completed_in_an_idle_priority_process(
    engine: Engine, db_url: str, set_id: int, tmp_path: Path
) -> None:
    job_id = queue_training(
        engine, task="intersection", source=f"set:{set_id}", steps=20, overrides=TINY
    )
    assert get_job(engine, job_id).status == "queued"
    held = threading.Event()
    held.set()
    with supervisor(engine, db_url, tmp_path, live=held.is_set) as sup:
        status = wait_for("the job process started", lambda: sup.status()["pid"] and sup.status())
        pid = status["pid"]
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE
        assert thread_policies(pid) == {os.SCHED_IDLE}  # every thread, torch's included
        assert os.getpriority(os.PRIO_PROCESS, pid) == 19
        assert status["scheduling"] == "SCHED_IDLE, nice 19"
        assert get_job(engine, job_id).status == "running"
        held.clear()
        job = wait_for("the job ended", lambda: ended(engine, job_id))
        wait_for("the job process exited", lambda: not process_alive(pid, None))
    assert job.status == "completed", job.error
    assert job.step == job.total_steps == 20
    assert [s for s, _ in job.loss_log] == list(range(1, 21))
    assert all(np.isfinite(v) and v > 0 for _, v in job.loss_log)
    folder = job_folder(tmp_path, job_id)
    path = folder / f"intersection-diffusion-job{job_id}.pt"
    ckpt = load_checkpoint(path, kind="diffusion", task="intersection")
    assert ckpt.config.down_dims == (8, 16) and ckpt.provenance["steps"] == 20
    assert ckpt.provenance["job"]["id"] == job_id
    assert ckpt.provenance["loss_log"][-1][1] == pytest.approx(job.loss_log[-1][1])
    with transaction(engine) as db:
        row = db.get(PolicyCheckpoint, job.checkpoint_id)
        assert row is not None and row.path == str(path)
        assert row.dataset == f"set:{set_id}" and row.dataset_sha256
    assert not (folder / STATE_FILE).exists() and job.state_path is None
    kinds = [e["kind"] for e in get_job(engine, job_id, events=True).events]
    assert kinds == ["training-job-queued", "training-job-started", "training-job-completed"]


def test_a_job_pauses_while_a_trial_is_live_and_goes_on_after(
    engine: Engine, db_url: str, set_id: int, tmp_path: Path
) -> None:
    job_id = queue_training(
        engine, task="intersection", source=f"set:{set_id}", steps=60, overrides=TINY
    )
    trial = threading.Event()
    with supervisor(engine, db_url, tmp_path, live=trial.is_set) as sup:
        wait_for("a few steps done", lambda: get_job(engine, job_id).step >= 3)
        trial.set()  # a participant's trial starts
        held_at = wait_for(
            "the job paused", lambda: sup.status()["paused"] and sup.status()["step"]
        )
        wait_for("the step written", lambda: get_job(engine, job_id).step == held_at)
        assert 3 <= held_at < 60
        seen = []
        for _ in range(6):
            time.sleep(0.3)
            job = get_job(engine, job_id)
            seen.append((job.step, job.paused_s))
        assert all(step == held_at for step, _ in seen)
        assert seen[-1][1] > seen[0][1] > 0  # the paused time grows while it waits
        trial.clear()
        wait_for("the job went on", lambda: get_job(engine, job_id).step > held_at)
        job = wait_for("the job ended", lambda: ended(engine, job_id))
        assert sup.pause_latencies_s and all(t >= 0 for t in sup.pause_latencies_s)
    assert job.status == "completed", job.error
    assert job.paused_s >= seen[-1][1]


def test_cancelling_a_queued_job_and_a_running_one(
    engine: Engine, db_url: str, set_id: int, tmp_path: Path
) -> None:
    queued = queue_training(engine, task="intersection", source=f"set:{set_id}", overrides=TINY)
    assert cancel_job(engine, queued).status == "cancelled"
    with pytest.raises(StateError, match="is cancelled; there is nothing to cancel"):
        cancel_job(engine, queued)
    job_id = queue_training(
        engine,
        task="intersection",
        source=f"set:{set_id}",
        steps=500,
        overrides=TINY,
        save_every=2,
    )
    sup_ref: list[JobSupervisor] = []
    # "a trial is live" once the job has saved its state: it waits, holding a partial state
    with supervisor(
        engine, db_url, tmp_path, live=lambda: bool(sup_ref) and sup_ref[0].status()["state_saved"]
    ) as sup:
        sup_ref.append(sup)
        wait_for("the job paused with a saved state", lambda: sup.status()["paused"])
        pid = sup.status()["pid"]
        state = job_folder(tmp_path, job_id) / STATE_FILE
        assert state.exists() and get_job(engine, job_id).state_path == str(state)
        assert cancel_job(engine, job_id).cancel_requested
        job = wait_for("the job ended", lambda: ended(engine, job_id))
        wait_for("the job process exited", lambda: not process_alive(pid, None))
    assert job.status == "cancelled" and job.step < 500
    assert not state.exists() and not part_path(state).exists()
    assert [j.status for j in list_jobs(engine)] == ["cancelled", "cancelled"]


@pytest.mark.parametrize("write", ["state", "checkpoint"])
def test_a_full_disk_fails_the_job_and_touches_nothing_else(
    engine: Engine, db_url: str, set_id: int, tmp_path: Path, write: str
) -> None:
    before = set_to_demos(engine, set_id)
    earlier = job_folder(tmp_path, 999) / "intersection-diffusion.pt"
    earlier.parent.mkdir(parents=True)
    shutil.copyfile(SHIPPED_DIR / "intersection-diffusion.pt", earlier)
    job_id = queue_training(
        engine,
        task="intersection",
        source=f"set:{set_id}",
        steps=8,
        overrides=TINY,
        save_every=2 if write == "state" else 1000,
    )
    folder = job_folder(tmp_path, job_id)
    target = folder / (STATE_FILE if write == "state" else f"intersection-diffusion-job{job_id}.pt")
    folder.mkdir()
    part_path(target).symlink_to("/dev/full")  # the file system is full there, for real
    with supervisor(engine, db_url, tmp_path):
        job = wait_for("the job ended", lambda: ended(engine, job_id))
    assert job.status == "failed"
    assert job.error == f"out of disk space writing {target}"
    assert not part_path(target).exists() and not part_path(target).is_symlink()
    assert not (folder / STATE_FILE).exists() and not target.exists()
    after = set_to_demos(engine, set_id)
    assert np.array_equal(before.obs, after.obs) and np.array_equal(
        before.episode_ends, after.episode_ends
    )
    shipped = (SHIPPED_DIR / "intersection-diffusion.pt").read_bytes()
    assert earlier.read_bytes() == shipped


def test_a_server_that_stops_cleanly_saves_the_job_for_the_next_start(
    engine: Engine, db_url: str, set_id: int, tmp_path: Path
) -> None:
    job_id = queue_training(
        engine, task="intersection", source=f"set:{set_id}", steps=40, overrides=TINY
    )  # save_every 500: no periodic save before the stop
    ref: list[JobSupervisor] = []
    with supervisor(
        engine, db_url, tmp_path, live=lambda: bool(ref) and (ref[0].status()["step"] or 0) >= 3
    ) as sup:
        ref.append(sup)
        held = wait_for(
            "the job waits for a trial", lambda: sup.status()["paused"] and sup.status()
        )
        pid, step = held["pid"], held["step"]
    # the supervisor stopped (the server shut down): the job saved its state and is queued
    wait_for("the job process exited", lambda: not process_alive(pid, None))
    job = get_job(engine, job_id, events=True)
    assert job.status == "queued" and job.runner is None and job.step == step
    assert job.state_path == str(job_folder(tmp_path, job_id) / STATE_FILE)
    assert job.events[-1]["kind"] == "training-job-requeued"
    assert (
        f"the server stopped; it resumes from the state saved at step {step}"
        in (job.events[-1]["note"])
    )
    with supervisor(engine, db_url, tmp_path):
        job = wait_for("the job ended", lambda: ended(engine, job_id))
    assert job.status == "completed" and job.step == 40


def test_an_evaluation_job_runs_the_registrys_evaluation(
    engine: Engine, db_url: str, demos: Demos, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A queued ``evaluate`` job runs ``study.registry_eval.evaluate_checkpoint`` in the job
    process and the checkpoint's row gets the stored evaluation."""
    from policies.diffusion import DiffusionConfig
    from policies.training import train
    from study.registry import get_checkpoint, queue_evaluation, register_checkpoint

    monkeypatch.setenv("DISCO_REGISTRY_DIR", str(tmp_path / "registry"))
    config = DiffusionConfig.for_kind("diffusion", demos.obs.shape[1], 2, down_dims=(8, 16))
    path = train(demos, config, steps=2, progress=False).save(tmp_path / "tiny.pt")
    checkpoint_id = register_checkpoint(engine, path, name="tiny", confine=False)
    job_id = queue_evaluation(engine, checkpoint_id, episodes=1, repeats=1)
    with supervisor(engine, db_url, tmp_path):
        done = wait_for("the job ended", lambda: ended(engine, job_id))
    assert done.status == "completed", done
    entry = get_checkpoint(engine, checkpoint_id)
    assert entry.evaluation_status == "done"
    assert entry.evaluation["settings"]["episodes"] == 1


# ---------------------------------------------------------------------- the restart rule
SERVER = r"""
import json, sys, time
from study.db import make_engine
from study.job_supervisor import JobSupervisor
from study.session.owners import Lease

url, jobs_dir, hold = sys.argv[1:4]
engine = make_engine(url)
lease = Lease(engine, "server").register()
lease.start()
sup = JobSupervisor(engine, lease.id, url, jobs_dir, on_checkpoint=None, poll_s=0.2)
# a "trial goes live" once the job has saved its state (hold=saved) or done a step (hold=step)
sup.trial_live = lambda: sup.status()["state_saved" if hold == "saved" else "step"] or False
sup.start()
while True:
    print(json.dumps(sup.status()), flush=True)
    time.sleep(0.1)
"""


class ServerProcess:
    """A stand-in for ``disco serve``'s job side in a process of its own: a lease and a
    supervisor (its ``trial_live`` holds the job at the point ``hold`` names)."""

    def __init__(self, url: str, jobs_dir: Path, hold: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SERVER, url, str(jobs_dir), hold],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def status(self) -> dict[str, Any] | None:
        for line in reversed(self.lines):
            if line.startswith("{"):
                return json.loads(line)
        assert self.proc.poll() is None, "".join(self.lines)
        return None

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)


def _killed_server_job(
    engine: Engine, db_url: str, tmp_path: Path, job_id: int, hold: str
) -> tuple[int, int]:
    """Run job ``job_id`` in a server process until it is held, SIGKILL the server; returns
    (the job's step then, the job process's pid), after that process died too."""
    server = ServerProcess(db_url, tmp_path, hold)
    try:
        status = wait_for(
            "the job held", lambda: (s := server.status()) and s["paused"] and s["pid"] and s
        )
    except BaseException:
        server.kill()
        raise
    pid = int(status["pid"])
    start = process_start(pid)
    assert process_alive(pid, start)
    server.kill()
    # the job process dies with its server (parent-death signal, through the fork server)
    wait_for("the job process died with the server", lambda: not process_alive(pid, start))
    return int(status["step"]), pid


def test_a_job_of_a_killed_server_resumes_from_its_state_to_the_same_weights(
    engine: Engine, db_url: str, set_id: int, tmp_path: Path
) -> None:
    job_id = queue_training(
        engine,
        task="intersection",
        source=f"set:{set_id}",
        steps=40,
        seed=7,
        overrides=TINY,
        save_every=5,
    )
    held_step, _ = _killed_server_job(engine, db_url, tmp_path, job_id, hold="saved")
    job = get_job(engine, job_id)
    assert job.status == "running" and job.state_path is not None
    saved_step = held_step - held_step % 5
    assert 5 <= saved_step < 40
    me = Lease(engine, "server").register()
    try:
        [recovered] = recover_jobs(engine, me.id)
    finally:
        me.release()
    assert recovered.id == job_id and recovered.status == "queued"
    assert recovered.step == saved_step and all(s <= saved_step for s, _ in recovered.loss_log)
    note = get_job(engine, job_id, events=True).events[-1]
    assert note["kind"] == "training-job-requeued" and note["reason"] == "process gone"
    assert f"resumes from the state saved at step {saved_step}" in note["note"]
    with supervisor(engine, db_url, tmp_path):
        job = wait_for("the resumed job ended", lambda: ended(engine, job_id))
    assert job.status == "completed", job.error
    assert [s for s, _ in job.loss_log] == list(range(1, 41))
    got = load_checkpoint(job_folder(tmp_path, job_id) / f"intersection-diffusion-job{job_id}.pt")
    want = reference(engine, set_id, JobRecipe.from_dict(job.recipe))
    assert got.state_dict.keys() == want.state_dict.keys()
    assert all(torch.equal(got.state_dict[k], want.state_dict[k]) for k in want.state_dict)
    assert [tuple(x) for x in got.provenance["loss_log"]] == want.provenance["loss_log"]


def test_a_job_of_a_killed_server_without_a_saved_state_fails_saying_so(
    engine: Engine, db_url: str, set_id: int, tmp_path: Path
) -> None:
    job_id = queue_training(
        engine, task="intersection", source=f"set:{set_id}", steps=400, overrides=TINY
    )
    _killed_server_job(engine, db_url, tmp_path, job_id, hold="step")
    assert get_job(engine, job_id).state_path is None
    me = Lease(engine, "server").register()
    try:
        assert recover_jobs(engine, me.id)[0].id == job_id
        assert recover_jobs(engine, me.id) == []  # once only
    finally:
        me.release()
    job = get_job(engine, job_id)
    assert job.status == "failed" and job.error == NO_STATE
    assert job.error == "the server stopped and no resumable state was saved"


# ---------------------------------------------------------------------- bad input
def test_bad_jobs_are_refused_up_front(engine: Engine, set_id: int, demos: Demos) -> None:
    source = f"set:{set_id}"
    with pytest.raises(NotFoundError, match="no demo set 'nope'"):
        queue_training(engine, task="intersection", source="set:nope")
    with pytest.raises(TrainingJobError, match="holds intersection demonstrations, not drawers"):
        queue_training(engine, task="drawers", source=source)
    with pytest.raises(TrainingJobError, match="steps must be 1 to 1000000, got 0"):
        queue_training(engine, task="intersection", source=source, steps=0)
    with pytest.raises(TrainingJobError, match="unknown override 'learning_rate'"):
        queue_training(engine, task="intersection", source=source, overrides={"learning_rate": 1})
    with pytest.raises(TrainingJobError, match="not make a valid diffusion network.*n_groups"):
        queue_training(engine, task="intersection", source=source, overrides={"n_groups": "x"})
    with pytest.raises(TrainingJobError, match="unknown policy 'gpt'"):
        queue_training(engine, task="intersection", source=source, policy="gpt")
    with pytest.raises(TrainingJobError, match="seed must be 0 to"):
        queue_training(engine, task="intersection", source=source, seed=-1)
    one = Demos(
        obs=demos.obs[: demos.episode_ends[0]],
        actions=demos.actions[: demos.episode_ends[0]],
        episode_ends=demos.episode_ends[:1],
        goals=demos.goals[:1],
        seeds=demos.seeds[:1],
        outcomes=demos.outcomes[:1],
        meta=dict(demos.meta),
    )
    single = import_demos(engine, one, "one episode")
    with pytest.raises(TrainingJobError, match="has 1 kept episode.*at least 2"):
        queue_training(engine, task="intersection", source=f"set:{single}")
    with pytest.raises(TrainingJobError, match="no dataset at /no/such/file.npz"):
        queue_training(engine, task="intersection", source="/no/such/file.npz")
    with pytest.raises(NotFoundError, match="no training job 12345"):
        cancel_job(engine, 12345)
    assert list_jobs(engine) == []  # nothing was queued


def test_a_job_from_a_demo_file_uses_the_shipped_recipe(
    engine: Engine, demos: Demos, tmp_path: Path
) -> None:
    path = demos.save(tmp_path / "d.npz")
    job = get_job(engine, queue_training(engine, task="intersection", source=str(path)))
    assert (job.set_id, job.dataset, job.total_steps) == (None, str(path.resolve()), 8000)
    assert job.recipe["overrides"] == {} and job.recipe["policy"] == "diffusion"
    with pytest.raises(TrainingJobError, match="holds task 'intersection', not 'drawers'"):
        queue_training(engine, task="drawers", source=str(path))
    arm = get_job(
        engine,
        queue_training(engine, task="intersection", source=str(path), policy="state-based"),
    )
    assert arm.total_steps == 4000 and arm.recipe["overrides"] == {}


# ---------------------------------------------------------------------- the admin page
PASSWORD = "training jobs password"


def _login(c: TestClient) -> str:
    page = c.get("/admin/login")
    csrf = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)  # type: ignore[union-attr]
    r = c.post("/admin/login", data={"csrf": csrf, "password": PASSWORD}, follow_redirects=False)
    assert r.status_code == 303
    return re.search(r'data-csrf="([^"]+)"', c.get("/admin").text).group(1)  # type: ignore[union-attr]


def test_the_admin_form_starts_a_job_that_the_server_runs(
    db_url: str, demos: Demos, drawers_demos: Demos, tmp_path: Path
) -> None:
    from app.server import ServerSettings, build_server, create_app

    server = build_server(
        ServerSettings(
            database_url=db_url,
            admin_password=PASSWORD,
            admin_file=tmp_path / "admin.json",
            demo_studies=False,
            view_port=0,
            jobs_dir=tmp_path / "jobs",
        )
    )
    set_id = import_demos(server.engine, demos, "expert set")
    other = import_demos(server.engine, drawers_demos, "drawers set")
    form = {"set_id": str(set_id), "policy": "diffusion", "steps": "20", "size": "custom"}
    form |= {"widths": "8,16", "seed": "3", "prediction_type": "sample"}
    try:
        with TestClient(create_app(server), base_url="http://127.0.0.1:8000") as c:
            assert c.get("/admin/training", follow_redirects=False).status_code == 303
            csrf = _login(c)
            page = c.get("/admin/training")
            assert page.status_code == 200 and "expert set — intersection, 2 kept" in page.text
            assert 'href="/admin/training"' in page.text  # in the nav
            r = c.post("/admin/training", data=form, follow_redirects=False)
            assert r.status_code == 403
            for bad, message in [
                ({"steps": "0"}, "steps must be 1 to 1000000, got 0"),
                ({"steps": "many"}, "steps must be a whole number, got &#39;many&#39;"),
                ({"set_id": "77"}, "no demo set 77"),
                ({"set_id": ""}, "choose a demo set"),
                ({"widths": "8,x"}, "network size must be one of small, medium or widths"),
                ({"size": "huge"}, "network size must be one of small, medium, custom"),
                ({"prediction_type": "v"}, "prediction type must be epsilon or sample"),
                ({"policy": "gpt"}, "policy must be one of diffusion, state-based"),
                ({"seed": "-4"}, "seed must be 0 to"),
            ]:
                r = c.post("/admin/training", data={**form, **bad, "csrf": csrf})
                assert r.status_code == 400, bad
                assert message in r.text, (bad, r.text[:2000])
            assert list_jobs(server.engine) == []
            r = c.post(
                "/admin/training", data={**form, "csrf": csrf, "set_id": str(other)},
                follow_redirects=False,
            )  # fmt: skip
            assert r.status_code == 303  # a drawers set: a drawers job
            drawers_job = list_jobs(server.engine)[0]
            assert drawers_job.task == "drawers" and drawers_job.total_steps == 20
            c.post(f"/admin/training/{drawers_job.id}/cancel", data={"csrf": csrf})
            wait_for("cancelled", lambda: get_job(server.engine, drawers_job.id).ended)
            assert get_job(server.engine, drawers_job.id).status == "cancelled"
            r = c.post(f"/admin/training/{drawers_job.id}/cancel", data={"csrf": csrf})
            assert r.status_code == 409 and "nothing to cancel" in r.text
            r = c.post("/admin/training", data={**form, "csrf": csrf}, follow_redirects=False)
            assert r.status_code == 303
            job_id = int(r.headers["location"].rsplit("-", 1)[1])
            job = get_job(server.engine, job_id)
            assert job.recipe["overrides"] == {"prediction_type": "sample", "down_dims": [8, 16]}
            assert (job.recipe["seed"], job.total_steps) == (3, 20)

            def done() -> dict[str, Any] | None:
                j = c.get(f"/api/admin/training/{job_id}").json()
                return j if j["status"] in ("completed", "failed", "cancelled") else None

            final = wait_for("the server ran the job", done)
            assert final["status"] == "completed", final["error"]
            assert final["curve"].count(",") == 20 and final["final_loss"] > 0
            assert final["events"][-1]["kind"] == "training-job-completed"
            listing = c.get("/api/admin/training").json()["jobs"]
            trained = [j["id"] for j in listing if j["kind"] == "train"]
            assert trained == [job_id, drawers_job.id]  # (an evaluation may follow: registry)
            assert c.get("/api/admin/training/99999").status_code == 404
            assert '<polyline points="' in c.get("/admin/training").text
    finally:
        server.replays.shutdown()
        server.manager.shutdown()


# ---------------------------------------------------------------------- the commands
def test_disco_train_from_a_demo_set_and_disco_jobs(
    run_cli: Callable[..., tuple[int, str, str]],
    engine: Engine,
    db_url: str,
    set_id: int,
    tmp_path: Path,
) -> None:
    out = tmp_path / "from-set.pt"
    code, stdout, err = run_cli(
        "train", "intersection", "--demos", "s", "--db", db_url, "--steps", "3",
        "--set", "down_dims=8,16", "--out", str(out),
    )  # fmt: skip
    assert code == 0, err
    assert f"wrote {out}" in stdout
    ckpt = load_checkpoint(out, task="intersection")
    assert ckpt.provenance["dataset"] == f"set:{set_id}" and ckpt.provenance["steps"] == 3
    assert ckpt.config.down_dims == (8, 16)
    code, _, err = run_cli("train", "intersection", "--demos", "nope", "--db", db_url)
    assert code == 2 and err.startswith("error: --demos nope: no such demo file or folder")
    assert "no demo set of that id or name in" in err and "Traceback" not in err
    code, _, err = run_cli("train", "intersection", "--demos", "typo.npz", "--db", db_url)
    assert (code, err.strip()) == (2, "error: --demos typo.npz: no such demo file or folder")
    missing = tmp_path / "none.db"
    code, _, err = run_cli("train", "intersection", "--demos", "s", "--db", f"sqlite:///{missing}")
    assert code == 2 and f"no database at {missing}" in err and not missing.exists()
    code, _, err = run_cli("train", "drawers", "--demos", str(set_id), "--db", db_url)
    assert (code, err.strip()) == (
        2,
        "error: demo set 's' holds intersection demonstrations, not drawers",
    )
    code, _, err = run_cli(
        "train", "intersection", "--demos", "s", "--db", db_url, "--set", "foo=1"
    )
    assert code == 2 and "unknown override 'foo'" in err
    job_id = queue_training(engine, task="intersection", source=f"set:{set_id}", overrides=TINY)
    code, stdout, _ = run_cli("jobs", "list", "--db", db_url)
    assert code == 0
    [row] = json.loads(stdout)["jobs"]
    assert (row["id"], row["status"], row["set_name"], row["total_steps"]) == (
        job_id, "queued", "s", 8000,
    )  # fmt: skip
    code, stdout, _ = run_cli("jobs", "show", str(job_id), "--db", db_url)
    assert json.loads(stdout)["events"][0]["kind"] == "training-job-queued"
    code, stdout, _ = run_cli("jobs", "cancel", str(job_id), "--db", db_url)
    assert (code, json.loads(stdout)["status"]) == (0, "cancelled")
    code, _, err = run_cli("jobs", "cancel", str(job_id), "--db", db_url)
    assert (
        code == 2
        and err.strip() == f"error: training job {job_id} is cancelled; there is nothing to cancel"
    )
    code, _, err = run_cli("jobs", "show", "999", "--db", db_url)
    assert (code, err.strip()) == (2, "error: no training job 999")


def test_disco_train_register_registers_the_result(
    run_cli: Callable[..., tuple[int, str, str]],
    db_url: str,
    set_id: int,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("DISCO_REGISTRY_DIR", str(tmp_path / "registry"))
    code, stdout, err = run_cli(
        "train", "intersection", "--demos", "s", "--db", db_url, "--register", "--steps", "2",
        "--set", "down_dims=8,16", "--out", str(tmp_path / "x.pt"),
    )  # fmt: skip
    assert code == 0, err
    assert "registered as checkpoint" in stdout
    with transaction(open_database(db_url)) as db:
        assert db.scalars(select(PolicyCheckpoint.name)).all() == ["x"]
