"""``disco power``: known answers of the power machinery, the null case, the CLI."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis import AnalysisConfig
from analysis.synthetic import from_records
from sim.tasks import task_spec
from study.config import StudyConfig
from study.pilots import PilotConfig
from study.simeval.power import (
    PowerError,
    PowerSettings,
    mc_error,
    parse_participants,
    power,
    power_from_pool,
    simulate_pool,
    simulated_pilot,
    study_plan,
)

CliRunner = Callable[..., tuple[int, str, str]]

TWO_NONE = """task = "intersection"
trials_per_condition = 4
[practice]
duration_s = 0
[[conditions]]
label = "A"
copilot = "none"
[[conditions]]
label = "B"
copilot = "none"
"""


def _plan(labels: tuple[str, ...] = ("A", "B"), **extra: object):  # noqa: ANN202
    data = {
        "task": "intersection",
        "trials_per_condition": 4,
        "conditions": [{"label": label, "copilot": "none"} for label in labels],
        **extra,
    }
    return study_plan(StudyConfig.parse(data).resolved())


def _pool(outcomes: dict[str, bool], participants: int = 20, trials: int = 4) -> pd.DataFrame:
    """A long table: every participant has ``trials`` trials per condition, all successes
    (True) or all crashes (False) by condition."""
    records = []
    for p in range(participants):
        for label, success in outcomes.items():
            for k in range(trials):
                records.append(
                    {
                        "participant": f"P{p:02d}",
                        "condition": label,
                        "copilot": "none",
                        "task": "intersection",
                        "goal": "left",
                        "round": k + 1,
                        "outcome": "success" if success else "crash",
                        "success": success,
                        "wrong": False,
                        "time_s": 10.0 + p + k,
                    }
                )
    return from_records(records)


def _rows(rows: list[dict], measure: str, n: int) -> list[dict]:
    return [r for r in rows if r["measure"] == measure and r["participants"] == n]


# ------------------------------------------------------------------------- known answers
def test_sure_effect_has_power_one_and_an_identical_pair_zero() -> None:
    config = AnalysisConfig(alpha=0.05)
    rows = power_from_pool(_pool({"A": False, "B": True}), [6, 8], 10, 0, config)
    for n in (6, 8):
        success = _rows(rows, "success", n)
        tests = {r["test"] for r in success}
        assert tests == {"kruskal-wallis", "mannwhitney", "friedman", "signed-rank"}
        assert all(r["power"] == 1.0 and r["mc_se"] == 0.0 for r in success)
        assert all(r["power"] == 1.0 for r in _rows(rows, "crash", n))
    # a third condition identical to A: its pair with A is never testable, never significant
    rows = power_from_pool(_pool({"A": False, "B": True, "C": False}), [8, 10], 8, 0, config)
    for n in (8, 10):
        for r in _rows(rows, "success", n):
            if {r["a"], r["b"]} == {"A", "C"}:
                assert r["power"] == 0.0 and r["untestable"] == 8
            else:
                assert r["power"] == 1.0, r
    same = power_from_pool(_pool({"A": True, "B": True}), [6], 10, 0, config)
    assert all(r["power"] == 0.0 for r in same if r["measure"] == "success")


def test_mc_error_and_reproducibility() -> None:
    assert mc_error(0.5, 100) == pytest.approx(0.05)
    assert mc_error(0.0, 10) == 0.0 and mc_error(1.0, 10) == 0.0
    rng = np.random.default_rng(3)
    table = _pool({"A": False, "B": True})
    table["success"] = rng.random(len(table)) < np.where(table["condition"] == "B", 0.6, 0.3)
    table["outcome"] = np.where(table["success"], "success", "crash")
    config = AnalysisConfig(alpha=0.05)
    first = power_from_pool(table, [6], 30, 7, config)
    assert first == power_from_pool(table, [6], 30, 7, config)
    assert first != power_from_pool(table, [6], 30, 8, config)
    for r in first:
        assert r["power"] == r["rejections"] / 30
        assert r["mc_se"] == pytest.approx(math.sqrt(r["power"] * (1 - r["power"]) / 30))
    with pytest.raises(PowerError, match="without replacement from a pool of 20"):
        power_from_pool(table, [21], 5, 0, config)


def test_bad_settings() -> None:
    assert parse_participants("10, 6,6") == (6, 10)
    for text, message in (("0", "fewer than 2"), ("a", "not a whole number"), ("", "list")):
        with pytest.raises(PowerError, match=message):
            parse_participants(text)
    with pytest.raises(PowerError, match="exceeds the pool of 8"):
        PowerSettings((6, 10), pool=8)
    with pytest.raises(PowerError, match="sims must be"):
        PowerSettings((6,), sims=0)
    assert PowerSettings((6, 10)).pool_size == 20
    with pytest.raises(PowerError, match="time_limit_s"):
        _plan(time_limit_s=12.0)


# ------------------------------------------------------------------------- the simulator
def test_pool_goals_seeds_and_corruption() -> None:
    plan = _plan()
    pilot = simulated_pilot(PilotConfig.named("clean", "intersection"), plan)
    assert pilot.corruption == plan.config.corruption.runtime()  # the study's, not clean's
    assert pilot.human == PilotConfig.named("clean", "intersection").human
    small, seeds, failures = simulate_pool(plan, pilot, PowerSettings((4,), pool=4), workers=1)
    big, _, _ = simulate_pool(plan, pilot, PowerSettings((4,), pool=12), workers=1)
    assert not failures and set(seeds) == {"c0-p0", "c1-p0"}
    goals = sorted(task_spec("intersection").goals)
    for (_, _), trials in small.groupby(["participant", "condition"]):
        assert sorted(trials["goal"]) == goals  # 4 trials, 4 goals: each once
    assert small["trial_index"].tolist()[:8] == list(range(1, 9))
    # a participant's trials do not depend on the pool's size
    pd.testing.assert_frame_equal(small, big[big["participant"].isin(small["participant"])])
    a, b = (small[small["condition"] == c]["seed"].tolist() for c in ("A", "B"))
    assert not set(a) & set(b)  # each condition its own seeds, as a study's trials
    common, _, _ = simulate_pool(
        plan, pilot, PowerSettings((4,), pool=4, common_seeds=True), workers=1
    )
    a, b = (common[common["condition"] == c]["seed"].tolist() for c in ("A", "B"))
    assert sorted(a) == sorted(b)


def test_null_case_rejects_at_most_alpha() -> None:
    """Two identical No Copilot conditions: every comparison's rejection rate is at most α plus
    3 Monte-Carlo errors."""
    plan = _plan()
    settings = PowerSettings((6, 8), sims=100, pool=40, alpha=0.05, seed=1)
    pilot = PilotConfig.named("corrupted", "intersection")
    result, table = power(plan, pilot, settings, workers=1)
    assert len(table) == 40 * 2 * 4 and not result["failures"]
    bound = 0.05 + 3 * mc_error(0.05, 100)
    rows = result["power"]
    assert {r["measure"] for r in rows} == {"success", "crash", "time_s"}
    assert len(rows) == 2 * 3 * 4
    for r in rows:
        assert r["power"] <= bound, r
    left = {m["measure"]: m["why"] for m in result["left_out"]}
    assert "no answer model" in left["ease"] and "records no value" in left["collisions"]
    assert result["pilot_config"]["corruption"] == result["corruption"]
    assert result["seeds"]["draws"]["6"]["seed_sequence"] == [1, 0xD4A5, 6]


# ------------------------------------------------------------------------- the CLI
@pytest.mark.parametrize(
    "args, message",
    [
        (["--participants", "0"], "fewer than 2"),
        (["--participants", "a"], "'a' is not a whole number"),
        (["--participants", "6,30", "--pool", "24"], "exceeds the pool of 24"),
        (["--participants", "6", "--sims", "0"], "sims must be"),
        (["--participants", "6", "--alpha", "2"], "alpha must be"),
    ],
)
def test_cli_bad_input_is_one_line(
    args: list[str], message: str, tmp_path: Path, run_cli: CliRunner
) -> None:
    config = tmp_path / "study.toml"
    config.write_text(TWO_NONE)
    code, _, err = run_cli("power", "--config", str(config), "--pilot", "corrupted", *args)
    assert code == 2 and err.startswith("error: ") and message in err, err
    assert err.count("\n") == 1
    code, _, err = run_cli("power", "--pilot", "corrupted", "--participants", "6")
    assert code == 2 and "--config FILE or --study ID" in err


def test_cli_writes_plot_csv_json_from_a_file_and_a_stored_study(
    tmp_path: Path, run_cli: CliRunner
) -> None:
    config = tmp_path / "study.toml"
    config.write_text(TWO_NONE)
    out = tmp_path / "power"
    common = ["--pilot", "corrupted", "--participants", "3,4", "--sims", "3", "--pool", "8"]
    common += ["--workers", "1", "--seed", "5"]
    code, stdout, _ = run_cli(
        "power", "--config", str(config), *common, "--out", str(out), "--json"
    )
    assert code == 0
    result = json.loads(stdout)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["power.csv", "power.json", "power.md", "power.png", "power_pool.csv"]
    assert (out / "power.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((out / "power.json").read_text())["power"] == result["power"]
    rows = list(csv.DictReader((out / "power.csv").open()))
    assert len(rows) == len(result["power"]) and {r["participants"] for r in rows} == {"3", "4"}
    for key in ("code_version", "library_versions", "seeds", "pilot_config", "study_config"):
        assert result[key]
    assert result["seed"] == 5 and result["pool"] == 8 and result["sims"] == 3
    assert result["study"]["source"] == f"config {config}"
    pool = pd.read_csv(out / "power_pool.csv")
    assert pool["participant"].nunique() == 8 and pool["ease"].isna().all()
    # the same study stored in a database gives the same numbers
    db = f"sqlite:///{tmp_path / 'disco.db'}"
    code, stdout, _ = run_cli("study", "create", "--config", str(config), "--db", db)
    assert code == 0
    study_id = str(json.loads(stdout)["study_id"])
    code, stdout, err = run_cli("power", "--study", study_id, "--db", db, *common)
    assert code == 0 and "| Kruskal-Wallis |" in stdout and "Left out:" in stdout
    code, stdout, _ = run_cli("power", "--study", study_id, "--db", db, *common, "--json")
    stored = json.loads(stdout)
    assert stored["study"]["study_id"] == study_id
    assert stored["power"] == result["power"]
