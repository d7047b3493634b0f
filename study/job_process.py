"""A training or evaluation job in its own process, below everything else on the machine.

The supervisor (:mod:`study.job_supervisor`) starts it with :func:`start`: a fresh interpreter
(``python -c "from study.job_process import main; main()"``) whose first act is to lower its
priority. Why not a ``multiprocessing`` start method: ``fork`` of the threaded server copies locks
other threads hold (logging's, the database pool's) into a child that can never release them;
a child of the trial processes' ``forkserver`` would start faster (torch imported already) but
is not the server's: fork-server children hold the fork server open, so it outlives a server
that died, and a parent-death signal set in one never fires; and ``spawn`` first imports the
server's main module — for ``disco serve`` the whole command line, pandas and scipy included,
at normal priority — before any code of the job runs. This child
is the server's own (forked by the supervisor's thread, which lives as long as the server), so
the kernel kills it when the server dies, however that happens; it imports only what a job
needs, at idle priority: torch, and the memory a job's training needs. Two pipes connect it to
the supervisor, each read by one side only (:class:`multiprocessing.connection.Connection`
over them): the commands and, first, the :class:`JobSpec` in; the reports out.

First, before anything heavy, the child

* lowers itself to ``SCHED_IDLE`` at nice 19 (:func:`lower_priority`): it runs only on CPU time
  nothing else wants, so a live trial's loop, the server and a participant's browser always go
  first; every thread it starts later inherits that;
* asks to be killed when its parent dies (:func:`die_with_parent`, ``PR_SET_PDEATHSIG``; a
  parent that died before is noticed too);
* uses one torch thread.

It then trains (a :class:`policies.training.Trainer`, resumed from the job's state file when
there is one, saving its state there every ``save_every`` steps) or evaluates a registered
checkpoint (the registry's ``evaluate_checkpoint``). The supervisor steers it with commands the
child reads between two steps (:data:`RUN`, :data:`PAUSE`, :data:`STOP` — cancel: end without
saving —, :data:`SUSPEND` — save the state, then end: the server is stopping; the command pipe
closing counts as :data:`STOP`), so a pause or a stop takes effect when the step in flight
ends, and neither side ever waits on the other. It reports on the other pipe, whose only
writer it is (its death is an end of file there): ``("started", pid, scheduling)``,
``("progress", step, log_from, log_tail)`` (the loss log from index ``log_from`` on),
``("state", step)`` after each save,
``("paused", step, t)`` / ``("resumed", step, t)`` (``time.monotonic()``, one clock for both
processes on Linux: the supervisor counts the paused time from them), and one final message:
``("done", facts)``, ``("evaluated", result)``, ``("stopped", step, saved)`` or ``("failed",
message, traceback)``. The child reads the database only to load a demo set (with an engine of
its own); every write is the supervisor's, except what ``evaluate_checkpoint`` records itself.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

RUN, PAUSE, STOP, SUSPEND = 0, 1, 2, 3
PROGRESS_EVERY_S = 0.5  # progress messages at most this often
PAUSE_POLL_S = 0.1  # while paused, how often the command is read again
PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class JobSpec:
    """What the child needs to run one job (picklable; no engine, no open files)."""

    job_id: int
    kind: str
    task: str
    set_id: int | None
    dataset: str
    recipe: dict[str, Any]
    checkpoint_id: int | None
    database_url: str
    folder: str
    checkpoint_name: str
    parent_pid: int

    @property
    def state_path(self) -> Path:
        from study.training_jobs import STATE_FILE

        return Path(self.folder) / STATE_FILE

    @property
    def checkpoint_path(self) -> Path:
        return Path(self.folder) / f"{self.checkpoint_name}.pt"


class JobStopped(Exception):
    """The supervisor said stop (raised out of an evaluation's ``should_pause``)."""


class JobFailed(Exception):
    """A job that cannot run; the message is the job's error."""


# ------------------------------------------------------------------------- the process
def lower_priority() -> str:
    """Put the calling thread (and every thread it starts later) at nice 19 under
    ``SCHED_IDLE``; returns what it got, e.g. ``"SCHED_IDLE, nice 19"``. Lowering needs no
    privilege; where the platform lacks ``SCHED_IDLE`` it stays at nice 19."""
    nice = os.nice(0)
    if nice < 19:
        nice = os.nice(19 - nice)
    policy = getattr(os, "SCHED_IDLE", None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        return f"nice {nice} (no SCHED_IDLE here)"
    try:
        os.sched_setscheduler(0, policy, os.sched_param(0))
    except OSError as exc:
        return f"nice {nice} (SCHED_IDLE refused: {exc.strerror})"
    return f"SCHED_IDLE, nice {nice}"


BOOT = "from study.job_process import main; main()"


def start(spec: JobSpec) -> tuple[subprocess.Popen[bytes], Connection, Connection]:
    """Start the job process for ``spec``: (the process, the command connection to send
    :data:`RUN` / :data:`PAUSE` / … on, the connection its reports arrive on). Called on the
    supervisor's thread: the process's parent-death signal is tied to that thread."""
    cmd_r, cmd_w = os.pipe()
    msg_r, msg_w = os.pipe()
    # the child runs this very code (the folder holding the study package first on its path)
    root = str(Path(__file__).resolve().parents[1])
    path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-c", BOOT, str(cmd_r), str(msg_w)],
            pass_fds=(cmd_r, msg_w),
            stdin=subprocess.DEVNULL,
            close_fds=True,
            env={**os.environ, "PYTHONPATH": path},
        )
    except BaseException:
        for fd in (cmd_r, cmd_w, msg_r, msg_w):
            os.close(fd)
        raise
    os.close(cmd_r)
    os.close(msg_w)
    commands = Connection(cmd_w, readable=False)
    reports = Connection(msg_r, writable=False)
    commands.send(spec)
    return proc, commands, reports


def main() -> None:
    """The job process's entry point (``sys.argv``: the command pipe's and the report pipe's
    descriptors): lower the priority before anything else, read the spec, run the job."""
    scheduling = lower_priority()
    commands = Connection(int(sys.argv[1]), writable=False)
    reports = Connection(int(sys.argv[2]), readable=False)
    spec = commands.recv()
    die_with_parent(spec.parent_pid)
    job_main(spec, commands, reports, scheduling)


def die_with_parent(parent_pid: int, sig: int = signal.SIGKILL) -> bool:
    """Have the kernel send ``sig`` to this process when the thread that started it ends
    (``prctl(PR_SET_PDEATHSIG)``, Linux); False where that is not available. If the parent is
    no longer ``parent_pid`` (it died before the call and this process was re-parented), this
    process ends at once."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent_pid:
        os._exit(1)
    return True


def job_main(spec: JobSpec, commands: Any, conn: Any, scheduling: str) -> None:
    """Run the job of ``spec`` (already at low priority), steered by ``commands``, reporting
    on ``conn``: see the module docstring."""
    report = _Reporter(conn)
    control = _Control(commands, report)
    try:
        report.send("started", os.getpid(), scheduling)
        import torch  # (imported here, at idle priority)

        torch.set_num_threads(1)
        torch.set_num_interop_threads(1)
        if not control.wait_while_paused(step=0):
            report.send("stopped", 0, False)
            return
        if spec.kind == "evaluate":
            _evaluate(spec, control, report)
        else:
            _train(spec, control, report)
    except JobStopped:
        report.send("stopped", control.step, False)
    except JobFailed as exc:
        report.send("failed", str(exc), None)
    except OSError as exc:  # policies.files.WriteError: "out of disk space writing …"
        report.send("failed", str(exc), None)
    except ValueError as exc:  # bad data: a set that changed, a damaged state, …
        report.send("failed", str(exc), traceback.format_exc())
    except Exception as exc:
        report.send("failed", f"{type(exc).__name__}: {exc}", traceback.format_exc())
    finally:
        report.close()


class _Reporter:
    """The child's end of the pipe (a send to a gone parent is dropped: the child is then about
    to be killed by its parent-death signal anyway)."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn

    def send(self, *msg: Any) -> None:
        try:
            self.conn.send(msg)
        except (OSError, ValueError):
            pass

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


class _Command:
    """The supervisor's newest command (reading the pipe never blocks; a closed pipe — the
    supervisor is gone — reads as :data:`STOP`)."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self._value = RUN

    @property
    def value(self) -> int:
        try:
            while self.conn.poll(0):
                self._value = int(self.conn.recv())
        except (EOFError, OSError):
            self._value = STOP
        return self._value


class _Control:
    """Reads the supervisor's command; tracks the pause and the progress messages."""

    def __init__(self, commands: Any, report: _Reporter) -> None:
        self.command = _Command(commands)
        self.report = report
        self.paused = False
        self.paused_s = 0.0
        self.step = 0
        self.last_sent = 0.0

    def wait_while_paused(self, step: int) -> bool:
        """Block while the command is :data:`PAUSE`; False when it says stop."""
        while True:
            cmd = self.command.value
            if cmd in (STOP, SUSPEND):
                return False
            if cmd != PAUSE:
                if self.paused:
                    self.paused = False
                    self.report.send("resumed", step, time.monotonic())
                return True
            if not self.paused:
                self.paused = True
                self.report.send("paused", step, time.monotonic())
            t0 = time.monotonic()
            time.sleep(PAUSE_POLL_S)
            self.paused_s += time.monotonic() - t0

    def stopping(self) -> bool:
        return self.command.value in (STOP, SUSPEND)


def _load_demos(spec: JobSpec) -> tuple[Any, str | None]:
    """The job's demonstrations and the sha256 of the file they came from (None for a set)."""
    if spec.set_id is not None:
        from study.db import make_engine
        from study.demo_sets import set_to_demos

        engine = make_engine(spec.database_url)
        try:
            return set_to_demos(engine, spec.set_id), None
        finally:
            engine.dispose()
    from policies.training import file_sha256
    from study.training_jobs import load_dataset

    path = Path(spec.dataset)
    return load_dataset(path, spec.task), file_sha256(path) if path.is_file() else None


def _train(spec: JobSpec, control: _Control, report: _Reporter) -> None:
    from policies.checkpoint import save_checkpoint
    from policies.recipe import JobRecipe
    from policies.training import Trainer

    recipe = JobRecipe.from_dict(spec.recipe)
    demos, file_sha = _load_demos(spec)
    if control.stopping():
        raise JobStopped
    state = spec.state_path
    if state.exists():
        trainer = Trainer.resume(state, demos)
    else:
        config = recipe.config(int(demos.obs.shape[1]), int(demos.actions.shape[1]))
        trainer = Trainer(
            demos, config, recipe.steps, recipe.seed, demo_sha256=file_sha, task=spec.task
        )
    control.step = trainer.step
    sent_log = 0

    def progress() -> None:
        nonlocal sent_log
        start = min(sent_log, len(trainer.loss_log))
        report.send("progress", trainer.step, start, [list(x) for x in trainer.loss_log[start:]])
        sent_log = len(trainer.loss_log)
        control.last_sent = time.monotonic()

    progress()

    def hook(step: int, loss: float) -> str | None:
        control.step = step
        if step % recipe.save_every == 0 and step < trainer.steps:
            report.send("state", step)  # Trainer.run saved it before calling the hook
        cmd = control.command.value
        if cmd in (STOP, SUSPEND):
            return "stop"
        now = time.monotonic()
        if cmd == PAUSE:
            if not control.paused:
                control.paused = True
                progress()
                report.send("paused", step, now)
            return "pause"
        if control.paused:
            control.paused = False
            report.send("resumed", step, now)
        if now - control.last_sent >= PROGRESS_EVERY_S:
            progress()
        return None

    ckpt = trainer.run(hook, state_path=state, save_every=recipe.save_every)
    progress()
    if ckpt is None:
        saved = control.command.value == SUSPEND
        if saved:
            trainer.save_state(state)
        report.send("stopped", trainer.step, saved)
        return
    ckpt.provenance["job"] = {
        "id": spec.job_id,
        "dataset": spec.dataset,
        "recipe": recipe.as_dict(),
        "paused_s": round(control.paused_s + trainer.paused_s, 1),
    }
    path = save_checkpoint(spec.checkpoint_path, ckpt)
    report.send(
        "done",
        {
            "path": str(path),
            "final_loss": ckpt.provenance["final_loss"],
            "dataset_sha256": file_sha or ckpt.provenance["demo_arrays_sha256"],
            "episodes": demos.n_episodes,
        },
    )


def _evaluate(spec: JobSpec, control: _Control, report: _Reporter) -> None:
    """``study.registry.evaluate_checkpoint`` with the job's recipe (episodes, repeats, seed),
    paused by its ``should_pause`` between batches."""
    from study.db import make_engine
    from study.registry_eval import evaluate_checkpoint

    if spec.checkpoint_id is None:
        raise JobFailed("an evaluation job names no checkpoint")
    done = [0]

    def should_pause() -> bool:
        if not control.wait_while_paused(done[0]):
            raise JobStopped
        return False

    def progress(step: int, *_: Any, **__: Any) -> None:
        done[0] = control.step = int(step)
        now = time.monotonic()
        if now - control.last_sent >= PROGRESS_EVERY_S:
            report.send("progress", done[0], 0, [])
            control.last_sent = now

    engine = make_engine(spec.database_url)
    try:
        counts = {k: int(v) for k, v in spec.recipe.items() if k in ("episodes", "repeats", "seed")}
        result = evaluate_checkpoint(
            engine, spec.checkpoint_id, should_pause=should_pause, progress=progress, **counts
        )
    finally:
        engine.dispose()
    report.send("progress", done[0], 0, [])
    report.send("evaluated", _summary(result))


def _summary(result: Any) -> dict[str, Any]:
    """A small JSON-able summary of an evaluation result for the job's event."""
    if not isinstance(result, dict):
        return {"result": str(result)[:500]}
    return {k: v for k, v in result.items() if isinstance(v, str | int | float | bool | None)}
