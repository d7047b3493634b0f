"""Options the ``disco`` CLI's commands share (one definition each): the database and the
surrogate pilot with its overrides."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated

import typer

from core.kinds import PILOT_KINDS, choices

if TYPE_CHECKING:
    from study.pilots import PilotConfig

DbOption = Annotated[
    str | None,
    typer.Option("--db", help="SQLAlchemy URL (default: $DISCO_DATABASE_URL or ./disco.db)"),
]

PilotOption = Annotated[
    str,
    typer.Option(
        help=f"{choices(PILOT_KINDS)}, or a stored pilot's name (disco pilots list; looked "
        "up in --db)"
    ),
]

PilotSetOption = Annotated[
    list[str] | None,
    typer.Option(
        "--pilot-set",
        metavar="NAME=VALUE",
        help="override one human-model parameter of the pilot (repeatable; stored with the "
        "result; names: disco pilots params)",
    ),
]


def cli_pilot(pilot: str, task: str, sets: list[str] | None, db: str | None) -> PilotConfig:
    """The pilot ``--pilot`` / ``--pilot-set`` name for ``task``: a built-in kind, else a pilot
    stored in ``--db`` (opened only then)."""
    from study.pilot_store import resolve_pilot
    from study.pilots import parse_pilot_sets

    def engine():  # noqa: ANN202 - the engine is opened only for a stored pilot's name
        from pathlib import Path

        from sqlalchemy.engine import make_url

        from study.db import database_url, open_database
        from study.pilots import PilotConfigError

        url = make_url(database_url(db))
        if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
            if not Path(url.database).exists():  # a lookup never creates a database
                raise PilotConfigError(
                    f"unknown pilot {pilot!r}: not a built-in kind, and there is no database "
                    f"at {url.database} to hold stored pilots (--db)"
                )
        return open_database(db)

    return resolve_pilot(pilot, task, parse_pilot_sets(sets), engine)
