"""Cells as jobs, and where they run: in this process, local worker processes, or Ray.

A :class:`CellJob` is one condition to evaluate (picklable, plain values). :func:`execute_job`
runs it and returns a plain dict of results. :func:`run_jobs` runs many, the most expensive
first (:func:`cost_rank`), and calls ``on_result(job, result)`` / ``on_error(job, message)``
as each finishes, so a caller can write results as they come (a crash in one job costs only
that job). Backends:

- ``workers == 1`` and no Ray address: in this process, one job after another;
- ``workers > 1``: a pool of spawned worker processes (each job single-threaded torch);
- ``ray_address``: Ray tasks on an existing cluster (``ray.init(address=...)``; the optional
  ``ray`` extra). The checkpoint files travel through Ray's object store, so workers need the
  package installed but no shared file system. A cell whose worker dies (killed, out of memory,
  its node lost) is submitted again, up to :data:`RAY_ATTEMPTS` tries in all, and
  ``on_retry(job, attempt, message)`` says so; an exception raised by the cell itself is not
  retried (it would fail again) and goes to ``on_error``. A cell's episodes are seeded from the
  job alone, so a retried cell gives the same result as a first try.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
import sys
import tempfile
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from policies.copilots import CopilotConfig
from study.pilots import PilotConfig
from study.simeval.conditions import run_condition
from study.simeval.errors import SimEvalError

OnResult = Callable[["CellJob", dict[str, Any]], None]
OnError = Callable[["CellJob", str], None]
OnRetry = Callable[["CellJob", int, str], None]

RAY_ATTEMPTS = 3
"""Tries of a Ray cell whose worker died, the first included (then it is a failure)."""


@dataclass(frozen=True)
class CellJob:
    """One condition to run: everything needed, as plain values (``copilot``: a config dict;
    ``pilot``: :meth:`study.pilots.PilotConfig.as_dict`). ``goals``: each repeat's goals
    (None: the balanced cycle, :func:`~study.simeval.conditions.run_condition`);
    ``records``: return every episode's outcome and metrics too (``"episodes"``)."""

    key: str
    task: str
    pilot: dict[str, Any]
    copilot: dict[str, Any]
    episodes: int
    repeats: int
    seed: int
    checkpoint: str | None = None
    batch_size: int | None = None
    goals: tuple[tuple[str, ...], ...] | None = None
    records: bool = False

    def config(self) -> CopilotConfig:
        return CopilotConfig(**self.copilot)

    def describe(self) -> str:
        """The job's parameters, for error messages."""
        c = self.copilot
        if c["kind"] == "none":
            return f"{self.key} (No Copilot)"
        return (
            f"{self.key} ({c['kind']}, gamma={c['gamma']:g}, rho={c['rho']:g}, "
            f"beta={c['beta']:g}, seeding={c['seeding']})"
        )


def execute_job(job: CellJob) -> dict[str, Any]:
    """Run one job; its per-repeat measures, summary, timing and network work (and, with
    ``job.records``, each repeat's episodes: goal, seed, outcome, metrics)."""
    run = run_condition(
        job.task,
        PilotConfig.from_dict(job.pilot),
        job.config(),
        job.episodes,
        job.repeats,
        job.seed,
        job.checkpoint,
        batch_size=job.batch_size,
        goal_lists=job.goals,
    )
    out: dict[str, Any] = {
        "key": job.key,
        "summary": run.summary(),
        "per_repeat": run.per_repeat(),
        "seconds": run.seconds,
        "frames": run.frames,
        "network_calls": run.network_calls,
        "network_rows": run.network_rows,
        "pid": os.getpid(),
    }
    if job.records:
        out["episodes"] = [
            [
                {"goal": e.goal, "seed": e.seed, "outcome": e.outcome, "metrics": e.metrics}
                for e in rep
            ]
            for rep in run.repeats
        ]
    return out


def cost_rank(job: CellJob) -> tuple[int, float]:
    """Sort key, most expensive first: DiSCo by γ (denoiser steps), then State-Based, then none.

    A measured ranking on the intersection: DiSCo γ = 1 costs several times γ = 0.3, which costs
    a bit less than the State-Based Copilot's per-frame small network; No Copilot is nearly free
    (docs/performance.md, ``disco compare`` wall time).
    """
    kind = job.copilot["kind"]
    if kind == "disco":
        return (0, -float(job.copilot["gamma"]))
    return (1, 0.0) if kind == "state-based" else (2, 0.0)


def default_workers() -> int:
    """The CPU cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _error_text(exc: BaseException) -> str:
    last = traceback.format_exception_only(type(exc), exc)[-1].strip()
    return last.splitlines()[0] if last else type(exc).__name__


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _worker_init(parent_pid: int) -> None:
    """A local worker: one torch thread, and it ends with the process that started it (a
    killed ``disco sweep`` leaves no worker running on)."""
    from study.job_process import die_with_parent

    die_with_parent(parent_pid)
    _one_thread()


def run_jobs(
    jobs: Sequence[CellJob],
    on_result: OnResult,
    on_error: OnError,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
    on_retry: OnRetry | None = None,
) -> None:
    """Run ``jobs`` on the chosen backend (module docstring); callbacks run in this process."""
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise SimEvalError(f"workers must be >= 1, got {workers!r}")
    if not jobs:
        return
    jobs = sorted(jobs, key=cost_rank)  # longest first: a shorter makespan on W workers
    tick = progress or (lambda: None)
    if ray_address:
        _run_ray(jobs, on_result, on_error, on_retry or (lambda *_: None), ray_address, tick)
        return
    n = min(workers or default_workers(), len(jobs))
    if n == 1:
        for job in jobs:
            try:
                result = execute_job(job)
            except Exception as exc:  # one cell's crash must not stop the others
                on_error(job, _error_text(exc))
            else:
                on_result(job, result)
            tick()
        return
    ctx = get_context("spawn")
    pool = ProcessPoolExecutor(
        max_workers=n, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),)
    )
    try:
        futures = {pool.submit(execute_job, job): job for job in jobs}
        for fut in as_completed(futures):
            job = futures[fut]
            try:
                result = fut.result()
            except Exception as exc:  # includes a worker that died (BrokenProcessPool)
                on_error(job, _error_text(exc))
            else:
                on_result(job, result)
            tick()
    except BaseException:  # Ctrl-C: drop the queued cells now (written ones are kept)
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


# ------------------------------------------------------------------------------------- Ray
def _materialize(blob: bytes) -> str:
    """Write checkpoint bytes to a per-content file in the worker's temp dir; its path."""
    digest = hashlib.sha256(blob).hexdigest()[:24]
    folder = Path(tempfile.gettempdir()) / "disco-simeval-checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{digest}.pt"
    if not path.is_file():
        tmp = folder / f".{digest}.{os.getpid()}.tmp"
        tmp.write_bytes(blob)
        os.replace(tmp, path)
    return str(path)


def ray_execute(job: CellJob, blob: bytes | None) -> dict[str, Any]:
    """The body of a Ray task: the job with its checkpoint taken from ``blob``."""
    _one_thread()  # Ray owns its workers' lifetime
    if blob is not None:
        job = replace(job, checkpoint=_materialize(blob))
    return execute_job(job)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise SimEvalError(
            "--ray-address needs Ray: pip install 'disco-study[ray]' (or pip install ray)"
        ) from None
    return ray


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """Fail fast on a ``host:port`` nobody listens on (``ray.init`` would retry for minutes)."""
    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return  # "auto", "ray://…": left to Ray
    try:
        socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout).close()
    except OSError as exc:
        raise SimEvalError(f"cannot connect to Ray at {address}: {exc.strerror or exc}") from None


def _worker_died(ray: Any, exc: BaseException) -> bool:
    """Whether ``exc`` says the process running the task died (not that the task raised)."""
    died = (
        ray.exceptions.WorkerCrashedError,
        ray.exceptions.NodeDiedError,
        ray.exceptions.OutOfMemoryError,
    )
    return isinstance(exc, died)


def _run_ray(
    jobs: Sequence[CellJob],
    on_result: OnResult,
    on_error: OnError,
    on_retry: OnRetry,
    address: str,
    tick: Callable[[], None],
) -> None:
    ray = _import_ray()
    # Ray's driver prints the cluster's error reports (a worker died, ...) to stdout from a
    # thread of its own; they go to stderr, so stdout holds only what the command prints (--json).
    with contextlib.redirect_stdout(sys.stderr):
        started_here = not ray.is_initialized()
        if started_here:
            _check_reachable(address)
            try:
                ray.init(address=address, log_to_driver=False, logging_level="warning")
            except Exception as exc:  # ConnectionError and Ray's own errors
                why = _error_text(exc)
                raise SimEvalError(f"cannot connect to Ray at {address}: {why}") from None
        try:
            # Ray's own retries are off: ours are counted and reported (on_retry).
            remote = ray.remote(num_cpus=1, max_retries=0)(ray_execute)
            blobs: dict[str, Any] = {}
            pending: dict[Any, CellJob] = {}
            tries: dict[str, int] = {}

            def submit(job: CellJob) -> None:
                ref = None
                if job.checkpoint is not None:
                    if job.checkpoint not in blobs:
                        blobs[job.checkpoint] = ray.put(Path(job.checkpoint).read_bytes())
                    ref = blobs[job.checkpoint]
                tries[job.key] = tries.get(job.key, 0) + 1
                pending[remote.remote(job, ref)] = job

            for job in jobs:
                submit(job)
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as exc:  # RayTaskError wraps the cell's error
                        if _worker_died(ray, exc):
                            if tries[job.key] < RAY_ATTEMPTS:
                                on_retry(job, tries[job.key] + 1, _error_text(exc))
                                submit(job)
                                continue
                            on_error(job, f"{_error_text(exc)} (tried {RAY_ATTEMPTS} times)")
                        else:
                            cause = getattr(exc, "cause", None) or exc
                            on_error(job, _error_text(cause))
                    else:
                        on_result(job, result)
                    tick()
        finally:
            if started_here:
                ray.shutdown()


def snapshot(paths: dict[str, str], folder: str | Path) -> dict[str, str]:
    """Copy each checkpoint into ``folder`` (kept if already there with the same content).

    Every job then reads the same bytes, even if the original file is replaced mid-run (a
    training job writing a new checkpoint).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for kind, src in paths.items():
        dst = folder / f"checkpoint-{kind}.pt"
        data = Path(src).read_bytes()
        if not dst.is_file() or dst.read_bytes() != data:
            tmp = dst.with_name(dst.name + ".tmp")
            tmp.write_bytes(data)
            os.replace(tmp, dst)
        out[kind] = str(dst)
    return out
