"""The study core's CLI commands (``disco db``, ``disco study``, ``disco participant``,
``disco bots``, ``disco export``, ``disco checkpoints``: :mod:`study.registry_cli`; ``disco
jobs``: :mod:`study.jobs_cli`).

They are plain typer commands; :func:`register` adds them to the ``disco`` app. ``python -m
study.cli`` runs them on their own (what the crash test starts as a subprocess). Every command
that uses the database takes ``--db URL`` (default ``$DISCO_DATABASE_URL``, else
``sqlite:///./disco.db``), upgrades the schema first (``disco db upgrade`` does only that) and
prints one JSON object. ``disco study validate`` and ``disco study config-doc`` open no database
and print text.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from study.cli_options import DbOption, PilotSetOption, cli_pilot

db_app = typer.Typer(help="The study database (Alembic migrations).", no_args_is_help=True)
study_app = typer.Typer(help="Create and inspect studies.", no_args_is_help=True)
participant_app = typer.Typer(
    help="A study's participants: withdraw or delete one.", no_args_is_help=True
)


def _print(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=None, default=str))


@db_app.command("upgrade")
def db_upgrade(
    db: DbOption = None,
    revision: Annotated[str, typer.Option(help="target revision")] = "head",
) -> None:
    """Migrate the database to the newest schema (creates it if missing); at the newest, the
    shipped checkpoints are registered too (``disco checkpoints list``)."""
    from study.db import head_revision, make_engine, upgrade

    engine = make_engine(db)
    reached = upgrade(engine, revision)
    out: dict[str, Any] = {"revision": reached}
    if reached == head_revision():
        from study.registry import register_shipped

        out["shipped_checkpoints"] = len(register_shipped(engine))
    _print(out)


@db_app.command("downgrade")
def db_downgrade(
    revision: Annotated[str, typer.Argument(help="target revision; 'base' empties the schema")],
    db: DbOption = None,
) -> None:
    """Migrate the database down to ``REVISION``."""
    from study.db import downgrade, make_engine

    _print({"revision": downgrade(make_engine(db), revision)})


@db_app.command("current")
def db_current(db: DbOption = None) -> None:
    """Print the database's revision and the code's newest."""
    from study.db import current_revision, head_revision, make_engine

    _print({"revision": current_revision(make_engine(db)), "head": head_revision()})


@study_app.command("create")
def study_create(
    config: Annotated[Path, typer.Option("--config", help="study config (.toml or .json)")],
    db: DbOption = None,
) -> None:
    """Create a study from a config file; prints ``{"study_id": ...}``, with ``"open_link":
    "/s/SLUG"`` (the path of the study's open link) when ``[recruitment] open_link`` is on."""
    from study.config import load_study_config
    from study.db import open_database, transaction
    from study.store import create_study, get_study

    cfg = load_study_config(config)
    engine = open_database(db)
    study_id = create_study(engine, cfg)
    out: dict[str, Any] = {"study_id": study_id}
    with transaction(engine) as session:
        slug = get_study(session, study_id).open_slug
    if slug is not None:
        out["open_link"] = f"/s/{slug}"
    _print(out)


@study_app.command("validate")
def study_validate(
    files: Annotated[
        list[Path], typer.Argument(metavar="FILE", help="study configs (.toml or .json)")
    ],
    skip_checkpoints: Annotated[
        bool,
        typer.Option("--skip-checkpoints", help="do not load the copilot conditions' checkpoints"),
    ] = False,
) -> None:
    """Check study configs without creating anything (no database is opened).

    Prints "FILE: field.path: problem" for each problem and exits with code 2 if there is any;
    otherwise one "FILE: OK: ..." line per file (and any "FILE: warning: ..." lines). Relative
    checkpoint paths are resolved from the working directory, as the server does.
    """
    from study.validate import validate_files

    reports = validate_files(files, checkpoints=not skip_checkpoints)
    for report in reports:
        for line in report.lines():
            typer.echo(line)
    if not all(report.ok for report in reports):
        raise typer.Exit(2)


@study_app.command("config-doc")
def study_config_doc(
    out: Annotated[
        Path | None, typer.Option("--out", help="write here (default: standard output)")
    ] = None,
) -> None:
    """Print (or write) the study-config reference generated from the config models."""
    from study.config_doc import render, write

    if out is None:
        typer.echo(render(), nl=False)
    else:
        typer.echo(str(write(out)))


@study_app.command("participants")
def study_participants(
    study: Annotated[int, typer.Option("--study", help="study id")],
    n: Annotated[int, typer.Option("--n", min=1, max=1000, help="how many")] = 1,
    pilot: Annotated[bool, typer.Option("--pilot", help="flag them as pilots")] = False,
    db: DbOption = None,
) -> None:
    """Add participants; prints their codes and one-time access tokens."""
    from study.db import open_database
    from study.store import add_participant

    engine = open_database(db)
    creds = [add_participant(engine, study, is_pilot=pilot) for _ in range(n)]
    _print({"participants": [{"code": c.code, "token": c.token} for c in creds]})


@study_app.command("show")
def study_show(
    study: Annotated[int, typer.Option("--study", help="study id")],
    db: DbOption = None,
) -> None:
    """Print a study's stored config and how many sessions are in each state."""
    from sqlalchemy import func, select

    from study.db import open_database, transaction
    from study.models import StudySession
    from study.store import get_study

    engine = open_database(db)
    with transaction(engine) as session:
        row = get_study(session, study)
        counts = dict(
            session.execute(
                select(StudySession.state, func.count())
                .where(StudySession.study_id == study)
                .group_by(StudySession.state)
            ).all()
        )
        _print({"study_id": row.id, "config": row.config, "sessions": counts})


ParticipantArg = Annotated[
    str, typer.Argument(metavar="CODE", help="the participant's code (or platform id)")
]


@participant_app.command("withdraw")
def participant_withdraw(
    code: ParticipantArg,
    study: Annotated[int, typer.Option("--study", help="study id")],
    db: DbOption = None,
) -> None:
    """Withdraw a participant as the study's ``[consent] withdrawal`` says (``delete``: their
    session and data are deleted; ``keep``: kept, marked withdrawn); their session ends (a
    running trial is stopped) and they are left out of exports and analyses. Prints what was
    done; recorded as an event."""
    from study.db import open_database
    from study.recruitment import withdraw_participant

    _print(withdraw_participant(open_database(db), study, code).as_dict())


@participant_app.command("delete")
def participant_delete(
    code: ParticipantArg,
    study: Annotated[int, typer.Option("--study", help="study id")],
    db: DbOption = None,
) -> None:
    """Withdraw a participant and delete their session and data, whatever the study's
    withdrawal mode (also after a ``keep`` withdrawal). Prints what was done; recorded as an
    event."""
    from study.db import open_database
    from study.recruitment import withdraw_participant

    _print(withdraw_participant(open_database(db), study, code, mode="delete").as_dict())


def bots_command(
    study: Annotated[int, typer.Option("--study", help="study id")],
    participants: Annotated[int, typer.Option(min=0, help="new bot participants")] = 1,
    resume: Annotated[
        bool, typer.Option("--resume", help="first finish unfinished bot sessions")
    ] = False,
    pace: Annotated[str, typer.Option(help="fast (virtual clock) | realtime")] = "fast",
    human: Annotated[str, typer.Option(help="imperfect | perfect")] = "imperfect",
    pilot: Annotated[
        str | None,
        typer.Option(
            help="the bots' human model from this pilot (a kind or a stored name; default: "
            "--human); the study's corruption applies as for people"
        ),
    ] = None,
    pilot_set: PilotSetOption = None,
    frame_sleep: Annotated[
        float, typer.Option(help="seconds to sleep per frame in fast mode (testing)")
    ] = 0.0,
    db: DbOption = None,
) -> None:
    """Run simulated participants through the study (flagged as bots, synthetic answers)."""
    from study.bots import BotConfig, run_bots
    from study.config import format_validation_error
    from study.db import open_database, transaction
    from study.errors import StudyConfigError

    engine = open_database(db)
    pilot_dict = None
    if pilot is not None or pilot_set:
        from study.store import get_study

        with transaction(engine) as s:
            task = get_study(s, study).task
        base = pilot or ("clean" if human == "perfect" else "corrupted")
        pilot_dict = cli_pilot(base, task, pilot_set, db).as_dict()
    try:
        config = BotConfig(
            pace=pace,  # type: ignore[arg-type]
            human=human,  # type: ignore[arg-type]
            sleep_per_frame=frame_sleep,
            pilot=pilot_dict,
        )
    except ValueError as exc:
        from pydantic import ValidationError

        if isinstance(exc, ValidationError):
            raise StudyConfigError(f"bad bot option: {format_validation_error(exc)}") from None
        raise
    report = run_bots(engine, study, participants=participants, config=config, resume=resume)
    _print(
        {
            "sessions": report.session_ids,
            "trials_run": report.trials_run,
            "recovered": report.recovered,
            "states": report.states,
        }
    )


def export_command(
    study: Annotated[int, typer.Option("--study", help="study id")],
    out: Annotated[Path, typer.Option("--out", help="output file")],
    format: Annotated[str, typer.Option("--format", help="csv | parquet")] = "csv",
    include_pilot: Annotated[
        bool, typer.Option("--include-pilot", help="include pilot and bot sessions")
    ] = False,
    include_practice: Annotated[
        bool, typer.Option("--include-practice", help="include practice trials")
    ] = False,
    trajectories: Annotated[
        bool, typer.Option("--trajectories", help="write the frames instead")
    ] = False,
    participants: Annotated[
        bool, typer.Option("--participants", help="write one row per participant instead")
    ] = False,
    db: DbOption = None,
) -> None:
    """Write the long table (one row per trial), or the frames, or the participants."""
    from study.db import open_database
    from study.errors import StudyError
    from study.export import export

    if trajectories and participants:
        raise StudyError("choose one of --trajectories and --participants")
    what = "trajectories" if trajectories else "participants" if participants else "trials"
    engine = open_database(db)
    _print(
        export(
            engine,
            study,
            format,
            out,
            what=what,  # type: ignore[arg-type]
            include_pilot=include_pilot,
            include_practice=include_practice,
        )
    )


def register(app: typer.Typer) -> None:
    """Add the study core's commands to the ``disco`` app."""
    from study.jobs_cli import jobs_app
    from study.pilots_cli import pilots_app
    from study.registry_cli import checkpoints_app

    app.add_typer(db_app, name="db")
    app.add_typer(study_app, name="study")
    app.add_typer(participant_app, name="participant")
    app.add_typer(checkpoints_app, name="checkpoints")
    app.add_typer(jobs_app, name="jobs")
    app.add_typer(pilots_app, name="pilots")
    app.command("bots")(bots_command)
    app.command("export")(export_command)


standalone = typer.Typer(
    name="disco-study-core",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
register(standalone)


def main(argv: list[str] | None = None) -> None:
    """``python -m study.cli``: the same commands without the rest of ``disco``."""
    try:
        standalone(args=argv)
    except (ValueError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
