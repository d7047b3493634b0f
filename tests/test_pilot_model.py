"""The human model's people-like behaviours and the pilot overrides (``--pilot-set``)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import asdict

import numpy as np
import pytest

from sim.tasks import task_spec
from study.corruption import CorruptionConfig
from study.pilot_fit import simulate_no_copilot
from study.pilots import (
    HumanModel,
    PilotConfig,
    PilotConfigError,
    SurrogatePilots,
    human_parameters,
    parse_pilot_sets,
)


def _pilot(task: str, **human: float) -> PilotConfig:
    return PilotConfig(
        "test", HumanModel.for_task(task).with_overrides(human), CorruptionConfig.preset("none")
    )


def test_defaults_keep_the_corrupted_pilot_as_it_was() -> None:
    # Every new behaviour is off by default: the corrupted pilot is the model it always was.
    human = PilotConfig.named("corrupted", "block-choice").human
    assert (human.pause_rate, human.depth_error, human.deadband) == (0.0, 0.0, 0.0)
    assert (human.wrong_object_rate, human.wrong_place_rate) == (0.0, 0.0)
    assert human.gain == task_spec("block-choice").pilot_gain


def test_parse_pilot_sets_validates_names_values_and_ranges() -> None:
    assert parse_pilot_sets(["gain=0.3", " pause_rate = 0.2 ", "lag_frames=2"]) == {
        "gain": 0.3,
        "pause_rate": 0.2,
        "lag_frames": 2,
    }
    assert parse_pilot_sets(None) == {}
    for bad, message in [
        ("gain", "NAME=VALUE"),
        ("=1", "NAME=VALUE"),
        ("speed=1", "unknown human-model parameter"),
        ("gain=fast", "must be a number"),
        ("gain=0", "gain must be > 0"),
        ("noise_corr=1", r"in \[0, 1\)"),
        ("lag_frames=1.5", "whole number"),
        ("pause_rate=nan", "finite"),
        ("lag_frames=inf", "finite"),
        ("lag_frames=1e300", "lag_frames must be in"),
    ]:
        with pytest.raises(PilotConfigError, match=message):
            parse_pilot_sets([bad])


def test_a_parameter_that_changes_nothing_on_a_task_is_refused() -> None:
    for task, name in [
        ("intersection", "depth_error"),
        ("intersection", "wrong_object_rate"),
        ("block-choice", "wrong_place_rate"),
    ]:
        with pytest.raises(PilotConfigError, match=f"{name} change"):
            PilotConfig.named("corrupted", task, {name: 0.1})
    PilotConfig.named("corrupted", "drawers", {"wrong_place_rate": 0.1, "depth_error": 0.01})


def test_overrides_are_applied_and_recorded() -> None:
    pilot = PilotConfig.named("corrupted", "intersection", {"gain": 0.5, "pause_rate": 0.4})
    assert pilot.human.gain == 0.5 and pilot.human.pause_rate == 0.4
    assert pilot.overrides == {"gain": 0.5, "pause_rate": 0.4}
    assert pilot.corruption.kind == "paper"
    assert PilotConfig.from_dict(pilot.as_dict()) == pilot
    assert set(human_parameters()) == set(asdict(pilot.human))


def test_pauses_rest_the_hands_for_their_share_of_frames() -> None:
    # pause_rate r per second with mean length s rests about r·s / (1 + r·s) of the time.
    n, frames = 40, 300
    pilots = SurrogatePilots("intersection", _pilot("intersection", pause_rate=0.5), range(n))
    spec = task_spec("intersection")
    obs = np.zeros((n, spec.obs_dim))
    pilots.reset(["left"] * n, obs)
    rested = 0
    for _ in range(frames):
        raw, _ = pilots.act(obs)
        rested += int((np.abs(raw) == 0).all(axis=1).sum())
    share = rested / (n * frames)
    expected = 0.5 * 1.0 / (1 + 0.5 * 1.0)
    assert abs(share - expected) < 0.06, share


def test_depth_error_moves_what_the_pilot_sees_along_the_line_of_sight() -> None:
    spec = task_spec("block-choice")
    pilots = SurrogatePilots("block-choice", _pilot("block-choice", depth_error=0.03), [1, 2, 3])
    from sim.tasks import make_env

    env = make_env("block-choice")
    o, _ = env.reset(seed=0, options={"goal": "red"})
    obs = np.stack([o, o, o])
    pilots.reset(["red"] * 3, obs)
    seen = pilots._perceive(obs)
    shift = seen - obs
    idx = [spec.obs_fields.index(f) for f, _ in spec.depth_axis]
    direction = np.array([w for _, w in spec.depth_axis])
    others = np.setdiff1d(np.arange(spec.obs_dim), idx)
    assert np.all(shift[:, others] == 0)
    for row in shift[:, idx]:
        assert np.linalg.norm(row) > 0
        unit = row / np.linalg.norm(row)
        np.testing.assert_allclose(unit, np.sign(row @ direction) * direction, atol=1e-12)


def test_a_mistaken_goal_is_headed_for_first_then_corrected() -> None:
    pilot = _pilot("drawers", wrong_place_rate=1.0, notice_s=0.5)
    pilots = SurrogatePilots("drawers", pilot, [4])
    from sim.tasks import make_env

    env = make_env("drawers")
    o, _ = env.reset(seed=4, options={"goal": "bar->left"})
    pilots.reset(["bar->left"], o[None])
    assert pilots._goals == ["bar->right"]  # the other drawer, the same object
    for _ in range(40):
        pilots.act(o[None])
    assert pilots._goals == ["bar->left"]


def test_people_like_behaviours_cost_success_on_block_choice() -> None:
    fine = simulate_no_copilot("block-choice", _pilot("block-choice"), 6, seed=1)
    slow = simulate_no_copilot(
        "block-choice", _pilot("block-choice", gain=0.2, pause_rate=0.8, depth_error=0.04), 6, 1
    )
    assert fine["success_rate"] == 1.0
    assert slow["success_rate"] < fine["success_rate"]
    assert slow["mean_time_s"] > fine["mean_time_s"]
    assert slow["input_rest_fraction"] > fine["input_rest_fraction"]


def test_cli_evaluate_stores_the_overrides_and_rejects_bad_ones(tmp_path) -> None:
    run = [sys.executable, "-m", "app.cli", "evaluate", "intersection", "--episodes", "4"]
    ok = subprocess.run(
        [*run, "--pilot-set", "gain=0.7", "--pilot-set", "pause_rate=0.2", "--json"],
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp_path,
    )
    result = json.loads(ok.stdout)
    assert result["pilot_config"]["overrides"] == {"gain": 0.7, "pause_rate": 0.2}
    assert result["pilot_config"]["human"]["gain"] == 0.7
    for args, message in [
        (["--pilot-set", "speed=1"], "unknown human-model parameter 'speed'"),
        (["--pilot", "nobody"], "unknown pilot 'nobody'"),
    ]:
        bad = subprocess.run([*run, *args], capture_output=True, text=True, cwd=tmp_path)
        assert bad.returncode == 2
        assert message in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "disco.db").exists()  # looking a name up creates no database
