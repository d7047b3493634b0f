"""Renderers of an :class:`~analysis.report.AnalysisResult`: Markdown, LaTeX, CSV, JSON, files.

* :func:`to_markdown` / :func:`to_latex`: one document with every paper-format table.
* :func:`to_csv`: a dict ``file name -> CSV text`` of tidy, unformatted tables (one per kind of
  record: descriptives, kruskal, pairwise, friedman, signed_rank, participant_means, plus
  key/value tables exclusions and settings) -- the same records as the JSON output.
* :func:`to_json`: one object ``{"kruskal": [...], "pairwise": [...], "friedman": [...],
  "signed_rank": [...], "descriptives": [...], "participant_means": [...], "exclusions": {...},
  "settings": {...}, "conditions": {...}, "notes": [...]}``; NaN becomes null.
* :func:`write_outputs`: those files (and the PNG plots) in a directory.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analysis.csvsafe import safe_frame
from analysis.errors import ConfigError
from analysis.report import AnalysisResult
from analysis.tables import all_tables, latex_escape

FORMATS: tuple[str, ...] = ("md", "latex", "csv", "json")

#: File written by :func:`write_outputs` for each single-file format.
FILE_NAMES = {"md": "analysis.md", "latex": "analysis.tex", "json": "analysis.json"}


def _plain(value: Any) -> Any:
    """A JSON-safe Python value: NaN/inf -> None, numpy scalars -> Python scalars."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def records(result: AnalysisResult) -> dict[str, Any]:
    """Every result as lists of flat records (the content of the JSON and CSV outputs)."""
    means = result.participant_means
    return {
        "kruskal": [k.to_record() for k in result.kruskal],
        "pairwise": [p.to_record() for p in result.pairwise],
        "friedman": [f.to_record() for f in result.friedman],
        "signed_rank": [s.to_record() for s in result.signed_rank],
        "descriptives": [d.to_record() for d in result.descriptives],
        "participant_means": means.to_dict(orient="records"),
        "exclusions": {
            **asdict(result.exclusions),
            "n_aborted": result.exclusions.n_aborted,
            "summary": result.exclusions.summary(),
        },
        "settings": result.settings(),
        "conditions": dict(result.conditions),
        "notes": list(result.notes),
    }


def to_json(result: AnalysisResult, indent: int | None = 2) -> str:
    """The whole result as one JSON object (see the module doc for its keys)."""
    return json.dumps(_plain(records(result)), indent=indent, ensure_ascii=False, allow_nan=False)


_RECORD_COLUMNS = {
    "kruskal": [
        "task",
        "measure",
        "H",
        "df",
        "p",
        "significant",
        "n_trials",
        "n_participants",
        "n_conditions",
        "epsilon_sq",
        "testable",
        "note",
    ],
    "pairwise": [
        "task",
        "measure",
        "a",
        "b",
        "n_a",
        "n_b",
        "U",
        "z",
        "p",
        "p_holm",
        "significant",
        "rank_biserial",
        "test",
        "testable",
        "note",
    ],
    "friedman": [
        "task",
        "measure",
        "Q",
        "df",
        "p",
        "significant",
        "kendall_w",
        "n_participants",
        "n_excluded",
        "n_conditions",
        "testable",
        "note",
    ],
    "signed_rank": [
        "task",
        "measure",
        "a",
        "b",
        "n",
        "W",
        "T_plus",
        "p",
        "p_holm",
        "significant",
        "rank_biserial",
        "testable",
        "note",
    ],
    "descriptives": [
        "task",
        "condition",
        "measure",
        "mean",
        "sd",
        "n",
        "median",
        "ci_low",
        "ci_high",
        "ci",
    ],
    "participant_means": ["task", "study_id", "participant", "condition", "measure", "mean"],
}


def to_csv(result: AnalysisResult) -> dict[str, str]:
    """Tidy CSV tables keyed by file name (``kruskal.csv`` ...); numbers unrounded."""
    data = records(result)
    out = {}
    for name, columns in _RECORD_COLUMNS.items():
        frame = safe_frame(pd.DataFrame(data[name], columns=columns))
        out[f"{name}.csv"] = frame.to_csv(index=False, lineterminator="\n")
    for name in ("exclusions", "settings"):
        pairs = [(k, json.dumps(v) if isinstance(v, dict) else v) for k, v in data[name].items()]
        frame = safe_frame(pd.DataFrame(pairs, columns=["key", "value"]))
        out[f"{name}.csv"] = frame.to_csv(index=False, lineterminator="\n")
    return out


def csv_stream(result: AnalysisResult) -> str:
    """All CSV tables in one text for standard output, each after a ``# name.csv`` line."""
    buffer = io.StringIO()
    for name, text in to_csv(result).items():
        buffer.write(f"# {name}\n{text}\n")
    return buffer.getvalue()


def _header_lines(result: AnalysisResult) -> list[str]:
    settings = result.settings()
    lines = [
        f"Significance level \u03b1 = {settings['alpha']:g}.",
        f"Kruskal\u2013Wallis: scipy.stats.kruskal (tie-corrected); {settings['epsilon_sq']}.",
        f"Pairwise test: {settings['test_description']}; {settings['correction']}.",
        f"Effect size: {settings['rank_biserial']}.",
        f"Rates: {settings['ci']}.",
        f"Questionnaires: {settings['workload_scoring']}.",
        f"Exclusions: {result.exclusions.summary()}",
    ]
    return lines + [f"Note: {note}." for note in result.notes]


def to_markdown(result: AnalysisResult) -> str:
    """Every table as Markdown, under a header that states the tests and exclusions."""
    parts = ["# Analysis", "", *[f"- {line}" for line in _header_lines(result)]]
    for section, tables in all_tables(result):
        parts += ["", f"## {section}"]
        for table in tables:
            parts += ["", f"### {table.caption}", "", table.to_markdown()]
    return "\n".join(parts) + "\n"


def to_latex(result: AnalysisResult) -> str:
    """Every table as LaTeX (needs ``\\usepackage{booktabs}``), settings as comments."""
    parts = ["% Generated by disco analyze; needs \\usepackage{booktabs}."]
    parts += [f"% {line}" for line in _header_lines(result)]
    for section, tables in all_tables(result):
        parts += ["", f"% --- {latex_escape(section)} ---"]
        for table in tables:
            parts += ["", table.to_latex()]
    return "\n".join(parts) + "\n"


def render(result: AnalysisResult, fmt: str) -> str:
    """The result in one format as a single text (CSV: :func:`csv_stream`)."""
    if fmt == "md":
        return to_markdown(result)
    if fmt == "latex":
        return to_latex(result)
    if fmt == "json":
        return to_json(result) + "\n"
    if fmt == "csv":
        return csv_stream(result)
    raise ConfigError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")


def write_outputs(
    result: AnalysisResult,
    out_dir: Path | str,
    formats: Iterable[str] = FORMATS,
    plots: bool = True,
) -> list[Path]:
    """Write the chosen formats (``analysis.md``, ``analysis.tex``, ``analysis.json``, the
    ``*.csv`` tables) and, if ``plots``, the PNGs under ``plots/``; returns the paths written."""
    formats = list(formats)
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise ConfigError(f"unknown format {unknown[0]!r}; choose from {', '.join(FORMATS)}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"output path {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for fmt in formats:
        if fmt == "csv":
            for name, text in to_csv(result).items():
                path = out / name
                path.write_text(text, encoding="utf-8")
                written.append(path)
        else:
            path = out / FILE_NAMES[fmt]
            path.write_text(render(result, fmt), encoding="utf-8")
            written.append(path)
    if plots:
        from analysis.plots import write_plots

        written += write_plots(result, out / "plots")
    return written
