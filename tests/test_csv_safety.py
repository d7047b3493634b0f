"""CSV formula injection: every CSV the project writes puts a quote before free text that a
spreadsheet would run as a formula; numbers stay numbers; the long table reads back as written."""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest

from analysis.csvsafe import restore_frame, restore_text, safe_frame, safe_text
from analysis.load import clean, read_long_table_csv
from analysis.outputs import to_csv
from analysis.report import AnalysisConfig, analyze_frame
from analysis.synthetic import SyntheticConfig, synthetic_long_table
from study.bots import BotConfig, run_bot_session
from study.db import open_database
from study.session.flow import Flow
from study.simeval.compare import csv_text
from study.simeval.sweep import _table_csv
from study.store import add_participant, create_study
from study.testing import quick_study

FORMULAS = ["=1+2", "+1+2", "-2+3", "@SUM(A1:A2)", "\t=1", "\r=1", '=HYPERLINK("http://x","y")']


def _rows(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


def test_formula_like_text_gets_a_quote_and_reads_back_exactly() -> None:
    for text in FORMULAS:
        assert safe_text(text) == "'" + text
    for text in ("-5", "+3", "-0.5", "-1e-3", "plain", "", "a=b", "'quoted", "31"):
        assert safe_text(text) == text  # plain numbers and harmless text as they are
    tricky = [*FORMULAS, "'=1", "''-x", "'", "-5", "'-5", "x", ""]
    for text in tricky:
        assert restore_text(safe_text(text)) == text
        assert not safe_text(text).startswith(tuple("=+-@\t\r")) or safe_text(text) == text


def test_only_text_cells_change_and_numbers_stay_numbers() -> None:
    frame = pd.DataFrame(
        {
            "label": ["=1+2", "ok", None],
            "gamma": pd.array([-0.5, 0.25, None], dtype="Float64"),
            "seed": pd.array([-3, 4, None], dtype="Int64"),
            "flag": pd.array([True, False, None], dtype="boolean"),
        }
    )
    safe = safe_frame(frame)
    assert list(safe["label"].iloc[:2]) == ["'=1+2", "ok"] and pd.isna(safe["label"].iloc[2])
    for col in ("gamma", "seed", "flag"):
        pd.testing.assert_series_equal(safe[col], frame[col])
    lines = safe.to_csv(index=False).splitlines()
    assert lines[1] == "'=1+2,-0.5,-3,True"
    assert list(restore_frame(safe)["label"].iloc[:2]) == ["=1+2", "ok"]


@pytest.fixture
def hostile_study(tmp_path: Path) -> tuple[str, int]:
    """A finished real (non-pilot) session whose labels, code and answers look like formulas."""
    url = f"sqlite:///{tmp_path / 'study.db'}"
    engine = open_database(url)
    cfg = quick_study(
        conditions=[{"label": '=HYPERLINK("http://evil","x")'}, {"label": "-ish"}],
        trials_per_condition=1,
        demographics=[
            {"name": "notes", "prompt": "Anything else?", "kind": "text"},
            {"name": "offset", "prompt": "Offset", "kind": "integer", "min": -10, "max": 10},
        ],
    )
    study_id = create_study(engine, cfg)
    cred = add_participant(engine, study_id, code="@home")
    flow = Flow(engine)
    sid = flow.open_session(cred.participant_id).session_id
    flow.consent(sid, True)
    flow.submit_demographics(sid, {"notes": "=cmd|' /C calc'!A0", "offset": "-5"})
    assert run_bot_session(flow, sid, BotConfig(human="perfect")).state == "done"
    engine.dispose()
    return url, study_id


def test_disco_export_neutralises_free_text_and_the_analysis_reads_it_back(
    hostile_study: tuple[str, int],
    tmp_path: Path,
    run_cli: Callable[..., tuple[int, str, str]],
) -> None:
    url, study_id = hostile_study
    people, trials = tmp_path / "people.csv", tmp_path / "trials.csv"
    base = ("export", "--study", str(study_id), "--db", url)
    assert run_cli(*base, "--out", str(people), "--participants")[0] == 0
    assert run_cli(*base, "--out", str(trials))[0] == 0
    (person,) = _rows(people.read_text())
    assert person["participant"] == "'@home"
    assert person["notes"] == "'=cmd|' /C calc'!A0"
    assert person["offset"] == "-5"  # an integer answer is a number to a spreadsheet: unchanged
    rows = _rows(trials.read_text())
    assert {r["condition"] for r in rows} == {'\'=HYPERLINK("http://evil","x")', "'-ish"}
    assert all(r["participant"] == "'@home" for r in rows)
    assert all(float(r["time_s"]) > 0 for r in rows)  # numbers are written as numbers
    # the analysis reads the labels that were written, not the quotes
    table = clean(read_long_table_csv(trials))
    assert set(table["condition"]) == {'=HYPERLINK("http://evil","x")', "-ish"}
    assert set(table["participant"]) == {"@home"}


def test_analysis_and_simulated_comparison_csvs_neutralise_labels() -> None:
    frame = synthetic_long_table(SyntheticConfig(participants=2, rounds=2, tasks=("intersection",)))
    first = frame["condition"].iloc[0]
    frame["condition"] = frame["condition"].replace({first: "=1+1"})
    tables = to_csv(analyze_frame(frame, AnalysisConfig()))
    labels = {r["condition"] for r in _rows(tables["descriptives.csv"])}
    assert "'=1+1" in labels and "=1+1" not in labels
    compare = _rows(csv_text([{"label": "@x", "gamma": -0.5}], ["label", "gamma"]))
    assert compare == [{"label": "'@x", "gamma": "-0.5"}]
    failures = _rows(_table_csv([{"key": "user-0.1", "error": "-1 is not a rate"}]))
    assert failures == [{"key": "user-0.1", "error": "'-1 is not a rate"}]
