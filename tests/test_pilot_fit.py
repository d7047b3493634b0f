"""Fitting the human model: recovered from synthetic trials with known parameters, stored under
a name, usable as ``--pilot NAME``; the paper fit's objective and plan."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from sqlalchemy import select

from study.bots import BotConfig, run_bots
from study.db import open_database, transaction
from study.models import Event
from study.pilot_fit import (
    FIT_PLANS,
    PAPER_NO_COPILOT,
    PilotFitError,
    fit_human_model,
    fit_plan,
    objective_value,
    residual_scale,
)
from study.pilot_store import (
    PilotStoreError,
    fit_study_pilot,
    get_pilot,
    resolve_pilot,
    save_pilot,
)
from study.pilots import PilotConfig, PilotConfigError
from study.store import create_study
from study.testing import quick_study

#: The parameters the synthetic participants had, and how close the fit must come back.
TRUE = {"gain": 0.6, "pause_rate": 0.4}
TOLERANCE = {"gain": 0.1, "pause_rate": 0.12}


@pytest.fixture
def synthetic_study(db_url: str):
    """A No Copilot intersection study whose 3 bots drove with the human model ``TRUE``."""
    engine = open_database(db_url)
    cfg = quick_study(conditions=[{"label": "No Copilot"}], trials_per_condition=8)
    study_id = create_study(engine, cfg)
    pilot = PilotConfig.named("corrupted", "intersection", TRUE)
    run_bots(engine, study_id, participants=3, config=BotConfig(pilot=pilot.as_dict()))
    return engine, study_id


@pytest.mark.parametrize("db_backend", ["sqlite"])
def test_the_fit_recovers_known_parameters_from_synthetic_trials(synthetic_study) -> None:
    engine, study_id = synthetic_study
    with transaction(engine) as db:
        added = db.scalars(select(Event).where(Event.kind == "participant-added")).all()
        assert all(e.detail["pilot"]["overrides"] == TRUE for e in added)  # stored with them
    with pytest.raises(PilotStoreError, match="bots"):
        fit_study_pilot(engine, study_id)  # bots are left out unless asked for
    data, fit = fit_study_pilot(
        engine,
        study_id,
        include_bots=True,
        free=["gain", "pause_rate"],
        episodes=48,
        max_evaluations=40,
    )
    assert data["trials"] == 24 and data["participants"] == 3
    assert {"input_mean_abs", "input_rest_fraction", "success_rate"} <= set(data["targets"])
    for name, true in TRUE.items():
        assert abs(fit.human[name] - true) <= TOLERANCE[name], (name, fit.human[name])
    assert fit.corruption["kind"] == "paper"  # the study's corruption, not a pilot's
    assert set(fit.residuals) == set(data["targets"])

    save_pilot(engine, "lab-pilots", fit, {"study": study_id})
    with pytest.raises(PilotStoreError, match="exists"):
        save_pilot(engine, "lab-pilots", fit, {"study": study_id})
    with pytest.raises(PilotStoreError, match="built-in"):
        save_pilot(engine, "calibrated", fit, {"study": study_id})
    stored = resolve_pilot("lab-pilots", "intersection", {"noise_std": 0.1}, lambda: engine)
    assert stored.kind == "lab-pilots" and stored.human.gain == fit.human["gain"]
    assert stored.human.noise_std == 0.1 and stored.overrides == {"noise_std": 0.1}
    with pytest.raises(PilotConfigError, match="fitted on intersection"):
        resolve_pilot("lab-pilots", "drawers", None, lambda: engine)
    assert get_pilot(engine, "lab-pilots").source == {"study": study_id}


@pytest.mark.parametrize("db_backend", ["sqlite"])
def test_cli_fits_a_study_and_a_stored_pilot_drives_evaluate(
    synthetic_study, db_url: str, tmp_path, capsys
) -> None:
    from app.cli import main

    engine, study_id = synthetic_study
    cli = [sys.executable, "-m", "app.cli"]
    fit = subprocess.run(
        [*cli, "pilots", "fit", "--study", str(study_id), "--include-bots", "--name", "mine"]
        + ["--free", "gain", "--evaluations", "8", "--design", "3", "--db", db_url],
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp_path,
    )
    out = json.loads(fit.stdout)
    assert out["stored_as"] == "mine" and out["free"] == ["gain"]
    ev = subprocess.run(
        [*cli, "evaluate", "intersection", "--pilot", "mine", "--episodes", "4"]
        + ["--db", db_url, "--json"],
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp_path,
    )
    assert json.loads(ev.stdout)["pilot_config"]["human"]["gain"] == out["human"]["gain"]
    listed = subprocess.run(
        [*cli, "pilots", "list", "--db", db_url], capture_output=True, text=True, check=True
    )
    assert [p["name"] for p in json.loads(listed.stdout)] == ["mine"]
    bad = subprocess.run(
        [*cli, "pilots", "fit", "--study", str(study_id), "--condition", "Nope", "--db", db_url],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "no condition 'Nope'" in bad.stderr
    assert "Traceback" not in bad.stderr
    for args, message in [
        (["--paper", "intersection", "--name", "x"], "are for --study fits"),
        (["--study", str(study_id), "--name", "mine"], "a pilot named 'mine' exists"),
        (["--study", str(study_id), "--include-bots", "--free", "gain,gain"], "twice"),
        (["--study", str(study_id), "--include-bots", "--free", "depth_error"], "change nothing"),
        (["--paper", "intersection", "--episodes", "0"], "episodes"),
    ]:
        # in-process, through the CLI's own entry point (the subprocesses above cover a launch)
        with pytest.raises(SystemExit) as exit_info:
            main(["pilots", "fit", *args, "--db", db_url])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and message in err, (args, err)


def test_objective_and_plans() -> None:
    assert residual_scale("success_rate", 0.45) == 0.05
    assert residual_scale("mean_time_s", 17.82) == pytest.approx(1.782)
    targets = PAPER_NO_COPILOT["block-choice"]
    assert objective_value(dict(targets), targets) == 0.0
    off = {**targets, "success_rate": 0.55}
    assert objective_value(off, targets) == pytest.approx(4.0)
    assert objective_value({**targets, "mean_collisions": None}, targets) == float("inf")
    for task, plan in FIT_PLANS.items():
        assert plan.free and set(PAPER_NO_COPILOT[task])
    with pytest.raises(PilotFitError, match="cannot fit"):
        fit_plan("intersection", ["speed"])
    with pytest.raises(PilotFitError, match="unknown target"):
        fit_human_model("intersection", {"happiness": 1.0})


def test_a_paper_fit_is_reproducible_and_reports_every_residual() -> None:
    kwargs = dict(episodes=20, max_evaluations=6, design_points=3, seed=2)
    a = fit_human_model("intersection", PAPER_NO_COPILOT["intersection"], **kwargs)
    b = fit_human_model("intersection", PAPER_NO_COPILOT["intersection"], **kwargs)
    assert a.human == b.human and a.objective == b.objective
    assert a.evaluations <= 6 and set(a.residuals) == {"success_rate", "crash_rate"}
    for m, r in a.residuals.items():
        assert r == pytest.approx(a.simulated[m] - PAPER_NO_COPILOT["intersection"][m])


def test_the_shipped_calibrated_pilots_hold_their_fit() -> None:
    from sim.tasks import TASK_NAMES
    from study.pilots import HumanModel, calibrated_fit

    for task in TASK_NAMES:
        fit = calibrated_fit(task)
        assert set(fit["residuals"]) == set(PAPER_NO_COPILOT[task]) == set(fit["targets"])
        for measure, residual in fit["residuals"].items():
            assert residual == pytest.approx(fit["simulated"][measure] - fit["targets"][measure])
        assert fit["command"].startswith(f"disco pilots fit --paper {task} ")
        assert fit["free"] == list(FIT_PLANS[task].free)  # made by the plan the code has
        for name, (low, high) in zip(fit["free"], FIT_PLANS[task].bounds(), strict=True):
            assert low <= fit["human"][name] <= high
        pilot = PilotConfig.named("calibrated", task)
        assert pilot.human == HumanModel.from_dict(fit["human"])
        assert pilot.corruption.kind == "paper"
    shown = subprocess.run(
        [sys.executable, "-m", "app.cli", "pilots", "show", "calibrated", "--task", "drawers"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(shown.stdout)["fit"]["task"] == "drawers"


@pytest.mark.parametrize("db_backend", ["sqlite"])
def test_cli_bots_drive_with_a_named_pilot_and_record_it(db_url: str, capsys) -> None:
    from app.cli import main

    engine = open_database(db_url)
    study_id = create_study(engine, quick_study(conditions=[{"label": "A"}]))
    with pytest.raises(SystemExit) as exit_info:  # typer exits 0 when a command is done
        main(
            ["bots", "--study", str(study_id), "--pilot", "calibrated"]
            + ["--pilot-set", "overshoot=0.5", "--db", db_url]
        )
    assert exit_info.value.code == 0
    assert json.loads(capsys.readouterr().out)["trials_run"] == 2
    with transaction(engine) as db:
        (event,) = db.scalars(select(Event).where(Event.kind == "participant-added")).all()
        pilot = event.detail["pilot"]
    calibrated = PilotConfig.named("calibrated", "intersection")
    assert pilot["kind"] == "calibrated" and pilot["overrides"] == {"overshoot": 0.5}
    assert pilot["human"]["lag_frames"] == calibrated.human.lag_frames
    assert pilot["human"]["overshoot"] == 0.5
    with pytest.raises(SystemExit) as exit_info:
        main(["bots", "--study", str(study_id), "--pilot-set", "depth_error=0.1", "--db", db_url])
    assert exit_info.value.code == 2 and "changes nothing" in capsys.readouterr().err
