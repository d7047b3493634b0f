"""Spreadsheet-safe text cells for every CSV file the project writes (CSV formula injection).

A spreadsheet that opens a CSV file runs a cell beginning with ``=``, ``+``, ``-`` or ``@``
(some also a tab or a carriage return) as a formula: ``=HYPERLINK(...)`` typed into a free-text
demographics answer, or given as a condition label or participant code, would run in the
experimenter's spreadsheet. So, as OWASP recommends, every CSV writer with free text passes its
text cells through :func:`safe_text` (a pandas table: :func:`safe_frame`), which puts a single
quote before such a cell; spreadsheets show the cell as text.

Only text is touched: numbers, booleans and empty cells are written as they are (a negative
``time_s`` or ``gamma`` stays a number), and a text cell that is a plain number (``-5``, an
integer demographics answer) is left alone too, since a spreadsheet reads it as that number and
runs nothing.

Where a CSV file is read back (the long table, :func:`analysis.load.read_long_table_csv`),
:func:`restore_text` (:func:`restore_frame`) takes the quote off again, so the labels read are
the labels written. For the two to be exact inverses, a text that already begins with quotes
followed by one of those characters gets one more quote.
"""

from __future__ import annotations

import re
from typing import Any

import pandas as pd

#: The characters that make a leading cell a formula (OWASP: ``= + - @``, tab, carriage return).
FORMULA_STARTS = "=+-@\t\r"

_NEEDS_QUOTE = re.compile(r"'*[=+\-@\t\r]")
_QUOTED = re.compile(r"'+[=+\-@\t\r]")
_PLAIN_NUMBER = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?")


def safe_text(text: str) -> str:
    """``text`` as a CSV cell no spreadsheet runs: a leading ``'`` where it could be a formula."""
    if _NEEDS_QUOTE.match(text) and not _PLAIN_NUMBER.fullmatch(text):
        return "'" + text
    return text


def restore_text(text: str) -> str:
    """The inverse of :func:`safe_text`: ``restore_text(safe_text(s)) == s`` for every ``s``."""
    return text[1:] if _QUOTED.match(text) else text


def _map_text(frame: pd.DataFrame, fn: Any) -> pd.DataFrame:
    out = frame.copy()
    for col in out.columns:
        if out[col].dtype == object or pd.api.types.is_string_dtype(out[col].dtype):
            out[col] = out[col].map(lambda v: fn(v) if isinstance(v, str) else v)
    return out


def safe_frame(frame: pd.DataFrame) -> pd.DataFrame:
    """A copy of ``frame`` with :func:`safe_text` applied to every text cell (numeric, boolean
    and missing cells unchanged): what every ``to_csv`` of a table with free text writes."""
    return _map_text(frame, safe_text)


def restore_frame(frame: pd.DataFrame) -> pd.DataFrame:
    """A copy of ``frame`` (as read from a CSV file) with :func:`restore_text` applied to every
    text cell."""
    return _map_text(frame, restore_text)
