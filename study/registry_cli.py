"""``disco checkpoints``: list, register, evaluate and delete registered checkpoints.

Each command takes ``--db URL`` like the other database commands (:mod:`study.cli`), upgrades
the schema and registers the shipped checkpoints first (:func:`study.registry.register_shipped`,
cheap once done), so a fresh database lists them too. An entry is named by its id or its name
(a name is never only digits). Errors are :class:`~study.registry.RegistryError` lines, no
traceback.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer
from sqlalchemy import Engine

from study.cli_options import DbOption
from study.registry import DEFAULT_EPISODES, DEFAULT_REPEATS

IdOrName = Annotated[str, typer.Argument(metavar="ID|NAME", help="the entry's id or name")]

checkpoints_app = typer.Typer(
    help="The checkpoint registry: registered policy files and their evaluations.",
    no_args_is_help=True,
)


def _open(db: str | None) -> Engine:
    from study.db import open_database
    from study.registry import register_shipped

    engine = open_database(db)
    register_shipped(engine)
    return engine


def _print(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=None, default=str))


@checkpoints_app.command("list")
def checkpoints_list(
    task: Annotated[str | None, typer.Option(help="only this task's")] = None,
    kind: Annotated[str | None, typer.Option(help="only diffusion | state-based")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    db: DbOption = None,
) -> None:
    """The registered checkpoints: name, task, kind, source, final loss, evaluation."""
    from study.registry import evaluation_jobs, list_checkpoints

    engine = _open(db)
    entries = list_checkpoints(engine, task=task, kind=kind)
    if as_json:
        _print({"checkpoints": [e.as_dict() for e in entries]})
        return
    jobs = evaluation_jobs(engine)
    for e in entries:
        loss = "" if e.final_loss is None else f"loss {e.final_loss:.4g}"
        typer.echo(
            f"{e.id:>4}  {e.name:<34} {e.task:<13} {e.kind:<12} {e.source:<8} {loss:<13} "
            f"{e.evaluation_line(jobs.get(e.id))}"
        )


@checkpoints_app.command("register")
def checkpoints_register(
    file: Annotated[Path, typer.Argument(metavar="FILE", help="a policy checkpoint (.pt)")],
    name: Annotated[
        str | None, typer.Option(help="its name (default: the file's stem + 8 digits of sha256)")
    ] = None,
    source: Annotated[str, typer.Option(help="file | trained (made by `disco train`)")] = "file",
    dataset: Annotated[
        str | None, typer.Option(help="the demonstrations it was trained on")
    ] = None,
    db: DbOption = None,
) -> None:
    """Copy a checkpoint into the registry folder and register it; prints its id and name."""
    from study.registry import get_checkpoint, register_checkpoint

    engine = _open(db)
    entry_id = register_checkpoint(
        engine, file, name=name, source=source, dataset=dataset, confine=False
    )
    entry = get_checkpoint(engine, entry_id)
    _print({"id": entry.id, "name": entry.name, "path": entry.path, "sha256": entry.sha256})


@checkpoints_app.command("evaluate")
def checkpoints_evaluate(
    checkpoint: IdOrName,
    episodes: Annotated[int, typer.Option(min=1, help="episodes per repeat")] = DEFAULT_EPISODES,
    repeats: Annotated[int, typer.Option(min=1, help="repeats per condition")] = DEFAULT_REPEATS,
    seed: Annotated[int, typer.Option(min=0, help="seed of the episode seeds")] = 0,
    db: DbOption = None,
) -> None:
    """Evaluate an entry now, in the foreground (autonomous; No Copilot vs its copilot); stores
    and prints the evaluation."""
    from tqdm import tqdm

    from study.registry import get_checkpoint
    from study.registry_eval import evaluate_checkpoint

    engine = _open(db)
    entry = get_checkpoint(engine, checkpoint)
    bar = tqdm(total=0, desc=f"evaluate {entry.name}", unit="batch", leave=False)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        result = evaluate_checkpoint(
            engine, entry.id, episodes=episodes, repeats=repeats, seed=seed, progress=progress
        )
    finally:
        bar.close()
    _print({"id": entry.id, "name": entry.name, **result})


@checkpoints_app.command("delete")
def checkpoints_delete(checkpoint: IdOrName, db: DbOption = None) -> None:
    """Remove an entry and its copy in the registry folder (refused while a study names it)."""
    from study.registry import delete_checkpoint

    gone = delete_checkpoint(_open(db), checkpoint)
    _print({"deleted": gone.id, "name": gone.name})
