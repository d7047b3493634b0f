"""Options every database command of the ``disco`` CLI shares (one definition)."""

from __future__ import annotations

from typing import Annotated

import typer

DbOption = Annotated[
    str | None,
    typer.Option("--db", help="SQLAlchemy URL (default: $DISCO_DATABASE_URL or ./disco.db)"),
]
