"""The supervisor of a server's training jobs: one thread that runs queued jobs one at a time,
each in its own low-priority process (:mod:`study.job_process`), and gets out of the way of
live trials.

One job at a time: the machines this runs on have two cores, one of which a live trial's loop
and the participant's browser need; two jobs would only share the other.

* **Picking.** Every ``poll_s`` it claims the oldest queued job (atomically:
  :func:`study.training_jobs.claim_next_job`, so servers sharing a database never run one job
  twice) and starts its process.
* **Yielding to live trials.** Every ``tick_s`` it asks ``trial_live()`` (in ``disco serve``:
  whether any live session is counting down or running a trial) and sets the child's command to
  pause or run. The child reads it between two optimizer steps, so a pause takes effect when
  the step in flight ends — within one step, and before the countdown's 3 s are over for the
  shipped networks (``disco bench training`` measures it) — and the job uses no CPU until the
  trial is over. Time spent paused accumulates in the job's ``paused_s``. No ``SIGSTOP``: a
  stopped child could hold a half-written pipe message the supervisor then blocks on, or (an
  evaluation) a SQLite write lock the live trials wait behind; the step in flight runs under
  ``SCHED_IDLE`` anyway, i.e. only on CPU time nothing else wants.
* **Cancelling.** Every ``poll_s`` it writes the progress (step, loss log, paused time) and
  reads ``cancel_requested``; a cancelled job's process is told to stop (killed if it does not
  within :data:`STOP_GRACE_S`), its partial state deleted, and the job recorded ``cancelled``.
* **Finishing.** A trained checkpoint is written into the job's folder, handed to
  ``on_checkpoint(engine, job, path)`` (default: :func:`register_with_registry`) whose id the
  job records, and — with ``evaluate_after`` and the registry installed — its evaluation is
  queued (``study.registry.queue_evaluation``). A failed write ("out of disk space writing
  PATH"), a child that raised, or one that died ends the job ``failed`` with the reason and its
  partial files removed; demo sets and other checkpoints are never touched.
* **Stopping.** :meth:`stop` (the server shutting down) has the child save its state and end,
  then puts the job back in the queue: the next start — or another server — resumes it. A
  server that dies instead takes the child with it (its parent-death signal), and
  :func:`study.training_jobs.recover_jobs` (run here at start and every ``recover_every_s``)
  requeues or fails its job.
"""

from __future__ import annotations

import logging
import os
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from sqlalchemy.engine import Engine

from study.job_process import PAUSE, RUN, STOP, SUSPEND, JobSpec, start
from study.training_jobs import (
    STATE_FILE,
    JobInfo,
    checkpoint_name,
    claim_next_job,
    end_job,
    job_folder,
    recover_jobs,
    remove_state,
    state_step,
    sync_progress,
)

log = logging.getLogger(__name__)

STOP_GRACE_S = 30.0  # a stopped job's process may take this long to end (a step, a save)
START_TIMEOUT_S = 120.0  # to report "started" (a fresh interpreter: imports on a busy machine)

OnCheckpoint = Callable[[Engine, JobInfo, Path], int | None]


def register_with_registry(engine: Engine, job: JobInfo, path: Path) -> int | None:
    """The default ``on_checkpoint``: register ``path`` in the checkpoint registry
    (:func:`study.registry.register_checkpoint`, which copies it into the registry folder) as
    ``<task>-<policy>-job<id>``, source ``trained``. The job's own folder is not a checkpoint
    folder, and need not be: the file is this server's own output."""
    from study.registry import register_checkpoint

    return int(
        register_checkpoint(
            engine,
            path,
            name=checkpoint_name(job.task, job.policy, job.id),
            source="trained",
            dataset=job.dataset,
            dataset_sha256=job.dataset_sha256,
            recipe=job.recipe,
            confine=False,
        )
    )


def queue_registry_evaluation(engine: Engine, checkpoint_id: int) -> int | None:
    """Queue the registry's automatic evaluation of ``checkpoint_id``."""
    from study.registry import queue_evaluation

    return int(queue_evaluation(engine, checkpoint_id))


class _CommandSender:
    """The command the job process should follow; sent on each change (a job process that is
    gone cannot be told anything: that is not an error here)."""

    def __init__(self, value: int) -> None:
        self.value = value
        self.conn: Any = None

    def set(self, value: int) -> None:
        if value != self.value:
            self.value = value
            self.send_current()

    def send_current(self) -> None:
        if self.conn is None:
            return
        try:
            self.conn.send(self.value)
        except (OSError, ValueError):
            pass


@dataclass
class _Run:
    """The job in flight, as the supervisor tracks it."""

    job: JobInfo
    proc: Any  # subprocess.Popen
    conn: Any  # the reports' connection
    command: _CommandSender
    step: int
    loss_log: list[list[float]]
    paused_base: float  # the job's paused time before this run
    paused_done: float = 0.0  # this run's finished pauses
    paused_since: float | None = None  # the child's stamp of the pause in progress
    pid: int | None = None
    scheduling: str | None = None
    state_path: str | None = None
    pause_asked_at: float | None = None
    paused: bool = False
    stop_deadline: float | None = None

    def paused_s(self, now: float) -> float:
        """The job's time paused so far (a pause counts from when the child stopped)."""
        ongoing = 0.0 if self.paused_since is None else max(0.0, now - self.paused_since)
        return self.paused_base + self.paused_done + ongoing

    cancelled: bool = False
    lost: bool = False
    final: tuple | None = None
    started: float = field(default_factory=time.monotonic)


class JobSupervisor:
    """Runs this process's share of the queued jobs (see the module docstring).

    ``engine`` / ``database_url``: the database (the child opens its own engine from the URL);
    ``lease_id``: this process's runner lease (jobs it runs record it, so a dead server's jobs
    are recognised); ``jobs_dir``: where job folders go; ``trial_live``: whether a trial is
    live now (the job pauses while it is); ``on_checkpoint``: what registers a trained
    checkpoint; ``evaluate_after``: queue the registry's evaluation of it.
    """

    def __init__(
        self,
        engine: Engine,
        lease_id: str,
        database_url: str,
        jobs_dir: str | Path,
        *,
        trial_live: Callable[[], bool] | None = None,
        on_checkpoint: OnCheckpoint | None = register_with_registry,
        evaluate_after: bool = True,
        poll_s: float = 1.0,
        tick_s: float = 0.1,
        recover_every_s: float | None = 3.0,
    ) -> None:
        self.engine = engine
        self.lease_id = lease_id
        self.database_url = database_url
        self.jobs_dir = Path(jobs_dir)
        self.trial_live = trial_live or (lambda: False)
        self.on_checkpoint = on_checkpoint
        self.evaluate_after = evaluate_after
        self.poll_s = float(poll_s)
        self.tick_s = float(tick_s)
        self.recover_every_s = recover_every_s
        self.pause_latencies_s: list[float] = []  # request → the child paused, per pause
        self.finished: list[int] = []  # ids of the jobs this supervisor ended, in order
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._run: _Run | None = None
        self._last_recover = 0.0

    # ------------------------------------------------------------------------------ control
    def start(self) -> JobSupervisor:
        """Start the supervisor thread (a daemon); returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="job-supervisor", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = STOP_GRACE_S + 10.0) -> None:
        """Have the job in flight save its state and go back to the queue, then end the
        thread (waits up to ``timeout_s``)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    @property
    def running(self) -> bool:
        """Whether the supervisor thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def status(self) -> dict[str, Any]:
        """The job in flight (id, pid, scheduling, step, whether a state is saved, whether it
        is paused), the pause latencies so far and the jobs ended here."""
        run = self._run
        return {
            "job_id": None if run is None else run.job.id,
            "pid": None if run is None else run.pid,
            "scheduling": None if run is None else run.scheduling,
            "step": None if run is None else run.step,
            "state_saved": run is not None and run.state_path is not None,
            "paused": run is not None and run.paused,
            "paused_since": None if run is None else run.paused_since,
            "pause_latencies_s": list(self.pause_latencies_s),
            "finished": list(self.finished),
        }

    # ---------------------------------------------------------------------------- the loop
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._recover_if_due()
                job = claim_next_job(self.engine, self.lease_id)
                if job is None:
                    self._stop.wait(self.poll_s)
                    continue
                self._execute(job)
            except Exception:
                log.exception("the job supervisor failed; retrying in %g s", self.poll_s)
                self._stop.wait(self.poll_s)

    def _recover_if_due(self) -> None:
        if self.recover_every_s is None:
            return
        now = time.monotonic()
        if self._last_recover and now - self._last_recover < self.recover_every_s:
            return
        self._last_recover = now
        for job in recover_jobs(self.engine, self.lease_id):
            log.warning("training job %d of a runner that is gone: now %s", job.id, job.status)

    def _live(self) -> bool:
        try:
            return bool(self.trial_live())
        except Exception:
            log.exception("asking whether a trial is live failed: pausing the job")
            return True

    def _execute(self, job: JobInfo) -> None:
        """Run ``job`` in its process to its end (the supervisor's thread waits here)."""
        folder = job_folder(self.jobs_dir, job.id)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self._end(job, "failed", error=f"cannot create the job folder {folder}: {exc}")
            return
        spec = JobSpec(
            job_id=job.id,
            kind=job.kind,
            task=job.task,
            set_id=job.set_id,
            dataset=job.dataset,
            recipe=job.recipe,
            checkpoint_id=job.checkpoint_id,
            database_url=self.database_url,
            folder=str(folder),
            checkpoint_name=checkpoint_name(job.task, job.policy, job.id),
            parent_pid=os.getpid(),
        )
        run = _Run(
            job,
            None,
            None,
            _CommandSender(PAUSE if self._live() else RUN),
            step=job.step,
            loss_log=[list(x) for x in job.loss_log],
            paused_base=job.paused_s,
            state_path=job.state_path,
        )
        self._run = run
        try:
            try:
                run.proc, run.command.conn, run.conn = start(spec)
                run.command.send_current()
            except Exception as exc:
                self._end(job, "failed", error=f"the job process could not start: {exc}")
                raise
            self._watch(run)
            self._finish(run)
        finally:
            self._run = None
            if run.proc is not None:
                if run.proc.poll() is None:
                    run.proc.kill()
                run.proc.wait(10)
            for conn in (run.conn, run.command.conn):
                if conn is not None:
                    conn.close()

    def _watch(self, run: _Run) -> None:
        """Relay messages, pause / resume, sync with the database, until the child ends."""
        last_sync = time.monotonic()
        while run.final is None:
            try:
                if run.conn.poll(self.tick_s):
                    while run.final is None and run.conn.poll(0):
                        self._message(run, run.conn.recv())
            except (EOFError, OSError):
                try:
                    run.proc.wait(5)
                except subprocess.TimeoutExpired:
                    pass
                run.final = ("died", run.proc.returncode)
                break
            now = time.monotonic()
            if run.stop_deadline is None:
                self._steer(run, now)
            elif now > run.stop_deadline and run.proc.poll() is None:
                log.warning("job %d did not stop within %g s: killing it", run.job.id, STOP_GRACE_S)
                run.proc.kill()
            if run.pid is None and now - run.started > START_TIMEOUT_S:
                run.proc.kill()
                run.final = ("failed", f"the job process did not start in {START_TIMEOUT_S:g} s")
            if now - last_sync >= self.poll_s:
                last_sync = now
                self._sync(run)

    def _steer(self, run: _Run, now: float) -> None:
        if self._stop.is_set():
            self._command(run, SUSPEND, now)
            return
        want = PAUSE if self._live() else RUN
        if want != run.command.value:
            run.command.set(want)
            run.pause_asked_at = now if want == PAUSE else None

    def _command(self, run: _Run, value: int, now: float) -> None:
        run.command.set(value)
        run.stop_deadline = now + STOP_GRACE_S

    def _sync(self, run: _Run) -> None:
        answer = sync_progress(
            self.engine,
            run.job.id,
            self.lease_id,
            step=run.step,
            loss_log=run.loss_log,
            paused_s=run.paused_s(time.monotonic()),
            state_path=run.state_path,
        )
        if answer == "cancel" and not run.cancelled:
            run.cancelled = True
            self._command(run, STOP, time.monotonic())
        elif answer == "lost" and not run.lost:
            log.warning("job %d was taken over by another runner: stopping it here", run.job.id)
            run.lost = True
            self._command(run, STOP, time.monotonic())

    def _message(self, run: _Run, msg: tuple) -> None:
        kind = msg[0]
        if kind == "started":
            run.pid, run.scheduling = int(msg[1]), str(msg[2])
        elif kind == "progress":
            _, step, start, tail = msg
            run.step = int(step)
            run.loss_log[int(start) :] = [list(x) for x in tail]
        elif kind == "state":
            run.state_path = str(self._folder(run) / STATE_FILE)
            run.step = max(run.step, int(msg[1]))
            self._sync(run)  # a saved state counts at once: a crash now resumes from it
        elif kind == "paused":
            run.paused, run.paused_since = True, float(msg[2])
            if run.pause_asked_at is not None:
                self.pause_latencies_s.append(max(0.0, float(msg[2]) - run.pause_asked_at))
                run.pause_asked_at = None
        elif kind == "resumed":
            if run.paused_since is not None:
                run.paused_done += max(0.0, float(msg[2]) - run.paused_since)
            run.paused, run.paused_since = False, None
        else:  # done, evaluated, stopped, failed: the child's last word
            if kind == "stopped" and msg[2]:  # it saved its state on the way out
                run.state_path = str(self._folder(run) / STATE_FILE)
                run.step = int(msg[1])
            run.final = msg

    def _folder(self, run: _Run) -> Path:
        return job_folder(self.jobs_dir, run.job.id)

    # ------------------------------------------------------------------------------ the end
    def _finish(self, run: _Run) -> None:
        job, final = run.job, run.final or ("died", None)
        kind = final[0]
        if run.lost:
            return  # another runner has the job now
        self._sync_quietly(run)
        if run.cancelled:
            self._clean(run)
            self._end(job, "cancelled", at_step=run.step)
        elif kind == "done":
            self._completed(run, final[1])
        elif kind == "evaluated":
            self._end(job, "completed", result=final[1])
        elif kind == "stopped" or (kind == "died" and self._stop.is_set()):
            step = state_step(run.state_path)
            note = (
                f"the server stopped; it resumes from the state saved at step {step}"
                if step is not None
                else "the server stopped; it starts again"
            )
            self._end(job, "queued", note=note, from_step=step)
        elif kind == "failed":
            if final[2]:
                log.error("training job %d failed:\n%s", job.id, final[2])
            self._clean(run)
            self._end(job, "failed", error=str(final[1]))
        else:
            code = final[1]
            why = f"was killed by signal {-code}" if code and code < 0 else f"exited ({code})"
            self._clean(run)
            self._end(job, "failed", error=f"the job process {why} before it finished")

    def _sync_quietly(self, run: _Run) -> None:
        try:
            self._sync(run)
        except Exception:
            log.exception("writing the progress of job %d failed", run.job.id)

    def _clean(self, run: _Run) -> None:
        """Delete the job's partial files (its state; a checkpoint is only ever complete)."""
        folder = self._folder(run)
        remove_state(run.state_path or folder / STATE_FILE)
        try:
            folder.rmdir()  # only if nothing else is left in it
        except OSError:
            pass

    def _completed(self, run: _Run, facts: dict[str, Any]) -> None:
        job = run.job
        path = Path(facts["path"])
        info = replace(job, dataset_sha256=facts.get("dataset_sha256"))
        checkpoint_id, error = None, None
        if self.on_checkpoint is not None:
            try:
                checkpoint_id = self.on_checkpoint(self.engine, info, path)
            except Exception as exc:
                log.exception("registering the checkpoint of job %d failed", job.id)
                error = f"trained, but registering {path} failed: {exc}"
        evaluation = None
        if checkpoint_id is not None and self.evaluate_after:
            try:
                evaluation = queue_registry_evaluation(self.engine, checkpoint_id)
            except Exception:
                log.exception("queueing the evaluation of checkpoint %d failed", checkpoint_id)
        remove_state(run.state_path)
        self._end(
            job,
            "completed",
            error=error,
            checkpoint_id=checkpoint_id,
            checkpoint_file=str(path),
            final_loss=facts.get("final_loss"),
            dataset_sha256=facts.get("dataset_sha256"),
            evaluation_job=evaluation,
        )

    def _end(self, job: JobInfo, status: str, **kw: Any) -> None:
        end_job(self.engine, job.id, self.lease_id, status, **kw)
        self.finished.append(job.id)
