"""Pilot bot runs started from the admin page: ``python -m study.cli bots`` in a child process
(at a lower priority, so simulated participants cannot slow a live trial), its output kept."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from core.settings import env_name
from study.errors import StateError


@dataclass
class BotJob:
    """A pilot run of simulated participants in a child process (so it cannot slow trials)."""

    id: int
    study_id: int
    participants: int
    started: float
    process: subprocess.Popen[str] | None = None
    returncode: int | None = None
    output: str = ""
    ended: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """The job as the study page and ``/api/admin/jobs`` show it."""
        return {
            "id": self.id,
            "study_id": self.study_id,
            "participants": self.participants,
            "running": self.returncode is None,
            "returncode": self.returncode,
            "seconds": round((self.ended or time.monotonic()) - self.started, 1),
            "output": self.output,
        }


class BotJobs:
    """Start ``python -m study.cli bots`` for a study and keep what it printed."""

    max_running = 2

    def __init__(self, database_url: str) -> None:
        self.database_url = database_url
        self._jobs: list[BotJob] = []
        self._lock = threading.Lock()

    def start(self, study_id: int, participants: int) -> BotJob:
        """Start a run of ``participants`` bots (StateError while ``max_running`` are going)."""
        with self._lock:
            running = sum(j.returncode is None for j in self._jobs)
            if running >= self.max_running:
                raise StateError(f"{running} bot runs are going already; wait for one to finish")
            job = BotJob(len(self._jobs) + 1, study_id, participants, time.monotonic())
            self._jobs.append(job)
        cmd = [
            sys.executable,
            "-m",
            "study.cli",
            "bots",
            "--study",
            str(study_id),
            "--participants",
            str(participants),
        ]
        # The URL goes in the environment, not on the command line: it may hold a password.
        env = {**os.environ, env_name("database_url"): self.database_url}
        try:
            job.process = subprocess.Popen(
                cmd,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                text=True,
                preexec_fn=lambda: os.nice(10),  # below the live trials
            )
        except OSError as exc:
            # A run that never started is finished, so it does not hold a slot for ever.
            job.output, job.returncode = f"could not start the bots: {exc}", -1
            raise StateError(job.output) from None
        threading.Thread(target=self._watch, args=(job,), daemon=True).start()
        return job

    def _watch(self, job: BotJob) -> None:
        assert job.process is not None
        out, _ = job.process.communicate()
        job.output = (out or "")[-4000:]
        job.returncode = job.process.returncode
        job.ended = time.monotonic()

    def jobs(self, study_id: int | None = None) -> list[BotJob]:
        """The runs started so far (of one study, or all), oldest first."""
        with self._lock:
            return [j for j in self._jobs if study_id is None or j.study_id == study_id]

    def shutdown(self) -> None:
        """Stop the runs still going (the server is shutting down)."""
        for job in self.jobs():
            if job.returncode is None and job.process is not None:
                job.process.terminate()
