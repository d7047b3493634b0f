"""``disco jobs``: the training jobs in the database — list them, show one, cancel one.

Like the other database commands (:mod:`study.cli`) each takes ``--db URL`` (default
``$DISCO_DATABASE_URL``, else ``./disco.db``), upgrades the schema first and prints one JSON
object; an unknown job or one that cannot be cancelled is one line ``error: …``. Jobs are queued
from the admin page (``/admin/training``) and run by a ``disco serve`` on that database.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer

from study.cli_options import DbOption

jobs_app = typer.Typer(help="Training jobs (queued from /admin/training).", no_args_is_help=True)

LIST_FIELDS = (
    "id",
    "kind",
    "task",
    "policy",
    "set_name",
    "dataset",
    "status",
    "step",
    "total_steps",
    "final_loss",
    "paused_s",
    "error",
    "checkpoint_id",
    "created_at",
    "ended_at",
)


def _print(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=None, default=str))


@jobs_app.command("list")
def jobs_list(
    db: DbOption = None,
    limit: Annotated[int, typer.Option(min=1, max=10_000, help="newest N jobs")] = 50,
) -> None:
    """The newest jobs, newest first: status, step / total, final loss, paused time."""
    from study.db import open_database
    from study.training_jobs import list_jobs

    rows = [j.as_dict() for j in list_jobs(open_database(db), limit=limit)]
    _print({"jobs": [{k: r[k] for k in LIST_FIELDS} for r in rows]})


@jobs_app.command("show")
def jobs_show(
    job: Annotated[int, typer.Argument(help="job id")],
    db: DbOption = None,
) -> None:
    """One job in full: recipe, loss log, and its history (queued, started, requeued, …)."""
    from study.db import open_database
    from study.training_jobs import get_job

    _print(get_job(open_database(db), job, events=True).as_dict())


@jobs_app.command("cancel")
def jobs_cancel(
    job: Annotated[int, typer.Argument(help="job id")],
    db: DbOption = None,
) -> None:
    """Cancel a job: a queued one at once; a running one within a step (its server stops the
    process and deletes its partial state)."""
    from study.db import open_database
    from study.training_jobs import cancel_job

    info = cancel_job(open_database(db), job)
    _print({"id": info.id, "status": info.status, "cancel_requested": info.cancel_requested})
