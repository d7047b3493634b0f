"""Reading and cleaning the long table: column contract, types, scales and exclusions.

The analysis reads nothing but the long table. It comes from a CSV file
(:func:`read_long_table_csv`) or from a database through a loader that the study core
registers (:func:`register_database_loader`); the analysis itself imports no study code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.columns import (
    BOT_COLUMNS,
    COMPLETED_STATUS,
    LONG_TABLE_COLUMNS,
    MEASURES,
    Measure,
)
from analysis.csvsafe import restore_frame
from analysis.errors import (
    AnalysisError,
    DatabaseUnavailableError,
    EmptyDataError,
    InvalidValueError,
    MissingColumnsError,
)

#: A database loader: ``(database_url, study_id or None) -> long table``.
DatabaseLoader = Callable[[str, int | None], pd.DataFrame]

_database_loader: DatabaseLoader | None = None

_TRUE = {"true", "t", "yes", "y", "1", "1.0"}
_FALSE = {"false", "f", "no", "n", "0", "0.0"}


def register_database_loader(loader: DatabaseLoader | None) -> None:
    """Register the function that reads the long table from a database (None unregisters).

    The study core's exporter provides it; ``app/cli.py`` registers it before it runs the
    ``analyze`` command, which keeps ``analysis`` free of imports from ``study``.
    """
    global _database_loader
    _database_loader = loader


def load_database(database_url: str, study: int | None = None) -> pd.DataFrame:
    """The long table read through the registered database loader."""
    if _database_loader is None:
        raise DatabaseUnavailableError(
            "reading a database needs the study core (not available yet); "
            "export the long table to CSV and pass --csv instead"
        )
    frame = _database_loader(database_url, study)
    if not isinstance(frame, pd.DataFrame):
        raise AnalysisError("the database loader did not return a table (pandas DataFrame)")
    return frame


def read_long_table_csv(path: Path | str) -> pd.DataFrame:
    """Read a long-table CSV with every cell as text (typing happens in :func:`clean`)."""
    path = Path(path)
    if not path.is_file():
        raise AnalysisError(f"no such CSV file: {path}")
    try:
        frame = pd.read_csv(path, dtype=str, keep_default_na=True)
    except pd.errors.EmptyDataError as exc:
        raise EmptyDataError(f"{path} is empty (no header, no trials)") from exc
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise AnalysisError(f"{path} is not a readable CSV file: {first_line}") from exc
    frame.columns = [str(c).strip() for c in frame.columns]
    return restore_frame(frame)  # the quote the exporter put before formula-like text


def check_columns(frame: pd.DataFrame) -> None:
    """Raise :class:`MissingColumnsError` naming every contract column the table lacks."""
    missing = [c for c in LONG_TABLE_COLUMNS if c not in frame.columns]
    if missing:
        raise MissingColumnsError(missing)


def _bad_examples(values: pd.Series) -> str:
    shown = ", ".join(repr(v) for v in pd.unique(values)[:3])
    return f"{len(values)} value{'s' if len(values) != 1 else ''} such as {shown}"


def to_bool(series: pd.Series, column: str, *, allow_missing: bool) -> pd.Series:
    """Parse a boolean column (bools, 0/1, or true/false/yes/no text) into float 1.0/0.0/NaN."""
    text = series.astype(object).where(series.notna(), "").astype(str).str.strip().str.lower()
    out = pd.Series(np.nan, index=series.index, dtype=float)
    out[text.isin(_TRUE)] = 1.0
    out[text.isin(_FALSE)] = 0.0
    bad = (text != "") & out.isna()
    if bad.any():
        raise InvalidValueError(
            f"column {column!r} must be true/false, found {_bad_examples(series[bad])}"
        )
    if not allow_missing and out.isna().any():
        raise InvalidValueError(f"column {column!r} has {int(out.isna().sum())} empty values")
    return out


def to_number(series: pd.Series, measure: Measure) -> pd.Series:
    """Parse a measure column to float, checking its kind and scale; empty stays NaN."""
    column = measure.name
    if measure.kind == "binary":
        values = to_bool(series, column, allow_missing=True)
    else:
        text = series.astype(object).where(series.notna(), None)
        values = pd.to_numeric(text, errors="coerce").astype(float)
        bad = series.notna() & values.isna() & (series.astype(str).str.strip() != "")
        if bad.any():
            raise InvalidValueError(
                f"column {column!r} must be numeric, found {_bad_examples(series[bad])}"
            )
    finite = values.dropna()
    if measure.scale is not None:
        lo, hi = measure.scale
        outside = finite[(finite < lo) | (finite > hi)]
        if len(outside):
            raise InvalidValueError(
                f"column {column!r} has {_bad_examples(outside)} outside its scale "
                f"{lo:g}\u2013{hi:g}"
            )
    elif measure.kind in ("continuous", "count"):
        negative = finite[finite < 0]
        if len(negative):
            raise InvalidValueError(f"column {column!r} has {_bad_examples(negative)} below 0")
    return values


def _text(series: pd.Series, column: str, *, lower: bool = False) -> pd.Series:
    if series.isna().any():
        raise InvalidValueError(f"column {column!r} has {int(series.isna().sum())} empty values")
    out = series.astype(str).str.strip()
    if (out == "").any():
        raise InvalidValueError(f"column {column!r} has {int((out == '').sum())} empty values")
    return out.str.lower() if lower else out


def clean(frame: pd.DataFrame) -> pd.DataFrame:
    """Check the contract and type every column the analysis reads; add the derived ``crash``.

    Identification columns become text (``study_id`` too, so "1" and 1 match), flags and binary
    measures 0/1 floats, other measures floats; values outside a measure's scale are an error.
    """
    check_columns(frame)
    out = frame.copy()
    for column in ("study_id", "participant", "task", "condition"):
        out[column] = _text(frame[column], column)
    out["task"] = out["task"].str.lower()
    out["status"] = _text(frame["status"], "status", lower=True)
    out["copilot"] = frame["copilot"].astype(object).where(frame["copilot"].notna(), "")
    out["copilot"] = out["copilot"].astype(str).str.strip()
    outcome = frame["outcome"].astype(object).where(frame["outcome"].notna(), "")
    out["outcome"] = outcome.astype(str).str.strip().str.lower()
    out["is_pilot"] = to_bool(frame["is_pilot"], "is_pilot", allow_missing=False)
    bot = pd.Series(0.0, index=frame.index)
    for column in BOT_COLUMNS:
        if column in frame.columns:
            flag = to_bool(frame[column], column, allow_missing=True).fillna(0.0)
            bot = np.maximum(bot, flag)
    out["is_bot"] = bot
    for name, measure in MEASURES.items():
        if not measure.derived:
            out[name] = to_number(frame[name], measure)
    crash = (out["outcome"] == "crash").astype(float)
    out["crash"] = crash.where(out["outcome"] != "", np.nan)
    return out


@dataclass(frozen=True)
class Exclusions:
    """What was left out before the statistics, and why (reported with every result)."""

    n_rows: int
    n_other_study: int = 0
    n_other_task: int = 0
    n_pilot_trials: int = 0
    n_pilot_sessions: int = 0
    n_bot_trials: int = 0
    n_bot_sessions: int = 0
    include_pilot: bool = False
    excluded_status: dict[str, int] = field(default_factory=dict)
    n_analysed: int = 0
    n_participants: int = 0

    @property
    def n_aborted(self) -> int:
        """Trials excluded because they were aborted."""
        return self.excluded_status.get("aborted", 0)

    def summary(self) -> str:
        """One sentence for the reports."""
        parts = [f"{_count(self.n_rows, 'trial row')} read"]
        if self.n_other_study:
            parts.append(f"{self.n_other_study} of other studies left out")
        if self.n_other_task:
            parts.append(f"{self.n_other_task} of other tasks left out")
        if self.include_pilot:
            parts.append("pilot and bot sessions included")
        else:
            parts.append(
                f"{_count(self.n_pilot_trials, 'pilot trial')} "
                f"({_count(self.n_pilot_sessions, 'session')}) and "
                f"{_count(self.n_bot_trials, 'bot trial')} "
                f"({_count(self.n_bot_sessions, 'session')}) excluded"
            )
        parts.append(f"{_count(self.n_aborted, 'aborted trial')} excluded")
        others = {k: v for k, v in self.excluded_status.items() if k != "aborted"}
        for status, count in sorted(others.items()):
            parts.append(f"{_count(count, 'trial')} with status {status!r} excluded")
        parts.append(
            f"{_count(self.n_analysed, 'trial')} of "
            f"{_count(self.n_participants, 'participant')} analysed"
        )
        return "; ".join(parts) + "."


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _sessions(frame: pd.DataFrame) -> int:
    return int(frame[["study_id", "participant"]].drop_duplicates().shape[0])


def apply_exclusions(
    frame: pd.DataFrame,
    *,
    include_pilot: bool = False,
    study: str | int | None = None,
    task: str | None = None,
) -> tuple[pd.DataFrame, Exclusions]:
    """Select the study and task, drop pilot/bot sessions and non-completed trials.

    ``frame`` must be :func:`clean`-ed. Raises :class:`EmptyDataError` when nothing is left,
    saying what removed the trials.
    """
    n_rows = len(frame)
    if n_rows == 0:
        raise EmptyDataError("the long table is empty: there are no trials to analyse")
    work = frame
    n_other_study = 0
    if study is not None:
        keep = work["study_id"] == str(study).strip()
        if not keep.any():
            studies = ", ".join(sorted(work["study_id"].unique()))
            raise EmptyDataError(f"no trials for study {study} (studies in the data: {studies})")
        n_other_study = int((~keep).sum())
        work = work[keep]
    n_other_task = 0
    if task is not None:
        keep = work["task"] == task.strip().lower()
        if not keep.any():
            tasks = ", ".join(sorted(work["task"].unique()))
            raise EmptyDataError(f"no trials for task {task!r} (tasks in the data: {tasks})")
        n_other_task = int((~keep).sum())
        work = work[keep]
    bots = work["is_bot"] > 0
    pilots = (work["is_pilot"] > 0) & ~bots
    n_pilot_trials = n_bot_trials = n_pilot_sessions = n_bot_sessions = 0
    if not include_pilot:
        n_pilot_trials, n_pilot_sessions = int(pilots.sum()), _sessions(work[pilots])
        n_bot_trials, n_bot_sessions = int(bots.sum()), _sessions(work[bots])
        work = work[~(bots | pilots)]
    completed = work["status"] == COMPLETED_STATUS
    excluded_status = {
        str(k): int(v) for k, v in work.loc[~completed, "status"].value_counts().items()
    }
    work = work[completed].copy()
    exclusions = Exclusions(
        n_rows=n_rows,
        n_other_study=n_other_study,
        n_other_task=n_other_task,
        n_pilot_trials=n_pilot_trials,
        n_pilot_sessions=n_pilot_sessions,
        n_bot_trials=n_bot_trials,
        n_bot_sessions=n_bot_sessions,
        include_pilot=include_pilot,
        excluded_status=excluded_status,
        n_analysed=len(work),
        n_participants=_sessions(work),
    )
    if work.empty:
        hint = "" if include_pilot else " (pass --include-pilot to analyse pilot and bot sessions)"
        raise EmptyDataError(f"no trials left to analyse: {exclusions.summary()}{hint}")
    return work, exclusions


def normalise_workload(frame: pd.DataFrame) -> pd.DataFrame:
    """Rescore reversed NASA-TLX items so every item reads "higher = more workload".

    An item whose stored answer r runs the other way (Performance, Frustration) becomes
    ``lo + hi - r`` (8 - r on the 1-7 scale); the others are unchanged.
    """
    out = frame.copy()
    for name, measure in MEASURES.items():
        if measure.is_workload and measure.workload_sign == -1 and measure.scale is not None:
            lo, hi = measure.scale
            out[name] = lo + hi - out[name]
    return out
