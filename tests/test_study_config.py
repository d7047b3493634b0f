"""Study configuration: paper defaults, TOML / JSON loading, and errors that name the field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from study.config import StudyConfig, load_study_config
from study.errors import StudyConfigError


def test_minimal_toml_is_a_whole_study_with_the_papers_defaults(tmp_path: Path) -> None:
    path = tmp_path / "study.toml"
    path.write_text('task = "block-choice"\ntrials_per_condition = 2\n')
    cfg = load_study_config(path)
    assert cfg.task == "block-choice" and cfg.trials_per_condition == 2
    labels = [(c.label, c.copilot) for c in cfg.conditions]
    assert labels == [
        ("No Copilot", "none"),
        ("State-Based Copilot", "state-based"),
        ("DiSCo", "disco"),
    ]
    assert all(c.gamma is None for c in cfg.conditions)  # the task's preset, when resolved
    none, state, disco = cfg.resolved().conditions
    assert (none.gamma, none.rho, none.beta, none.seeding) == (None, None, None, None)
    assert (state.gamma, state.rho, state.beta) == (0.3, None, None)
    assert (disco.gamma, disco.rho, disco.beta, disco.seeding) == (0.3, 1.0, 0.3, "user")
    assert cfg.order_scheme == "randomized-interleaved"
    assert cfg.questionnaires.ease_control_effect == "every-trial"
    assert cfg.questionnaires.nasa_tlx == "every-trial"
    assert cfg.practice.duration_s == 300.0 and cfg.practice.condition.copilot == "none"
    assert [f.name for f in cfg.demographics] == ["age", "sex", "robotics_experience"]
    assert all(not f.required for f in cfg.demographics)
    runtime = cfg.corruption.runtime()
    assert (runtime.delay_prob, runtime.delay_frames, runtime.negate_prob) == (0.95, 3, 0.5)
    assert cfg.time_limit_s is None and cfg.seed is None  # filled in by resolved()


def test_json_loads_the_same_as_toml(tmp_path: Path) -> None:
    data = {
        "task": "intersection",
        "conditions": [{"label": "X", "copilot": "disco", "gamma": 0.5, "rho": 0.5}],
        "corruption": {"kind": "broken-pedal"},
        "order_scheme": "blocked",
        "questionnaires": {"nasa_tlx": "every-block"},
    }
    (tmp_path / "s.json").write_text(json.dumps(data))
    cfg = load_study_config(tmp_path / "s.json")
    assert cfg.conditions[0].beta is None and cfg.conditions[0].rho == 0.5
    assert cfg.resolved().conditions[0].beta == 0.0  # the intersection's preset
    assert cfg.corruption.runtime().pedal_zero_prob == 0.85


def test_resolved_fills_task_defaults_and_a_seed() -> None:
    cfg = StudyConfig.parse({"task": "intersection"}).resolved()
    assert cfg.time_limit_s == 30.0
    assert cfg.goals == ("u-turn", "left", "right", "straight")
    assert isinstance(cfg.seed, int)
    again = StudyConfig.model_validate(cfg.snapshot())
    assert again == cfg


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"task": "juggling"}, "task: unknown task 'juggling'"),
        ({"task": "drawers", "trials_per_condition": 0}, "trials_per_condition"),
        (
            {"task": "drawers", "conditions": [{"label": "a", "copilot": "disco", "gamma": 1.5}]},
            "conditions[0].gamma",
        ),
        (
            {"task": "drawers", "conditions": [{"label": "a"}, {"label": "b", "beta": -0.1}]},
            "conditions[1]",
        ),
        ({"task": "drawers", "conditions": [{"label": "a", "copilot": "magic"}]}, "copilot"),
        ({"task": "drawers", "conditions": []}, "conditions"),
        ({"task": "drawers", "conditions": [{"label": "a"}, {"label": "a"}]}, "duplicate labels"),
        ({"task": "drawers", "colour": "red"}, "colour: unknown field"),
        ({"task": "drawers", "time_limit_s": -1}, "time_limit_s"),
        ({"task": "drawers", "corruption": {"delay_prob": 2}}, "corruption.delay_prob"),
        ({"task": "drawers", "questionnaires": {"nasa_tlx": "every-block"}}, "nasa_tlx"),
        ({"task": "intersection", "goals": ["left", "sideways"]}, "goals"),
        ({"trials_per_condition": 2}, "task: Field required"),
    ],
)
def test_invalid_configs_name_the_field(data: dict, field: str) -> None:
    with pytest.raises(StudyConfigError) as err:
        StudyConfig.parse(data)
    assert field in str(err.value)
    assert isinstance(err.value, ValueError)


def test_a_parameter_that_does_not_apply_is_rejected() -> None:
    with pytest.raises(StudyConfigError, match="rho does not apply to copilot 'state-based'"):
        StudyConfig.parse(
            {"task": "drawers", "conditions": [{"label": "s", "copilot": "state-based", "rho": 1}]}
        )


def test_unreadable_and_unparsable_files(tmp_path: Path) -> None:
    with pytest.raises(StudyConfigError, match="cannot read"):
        load_study_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("task = \n")
    with pytest.raises(StudyConfigError, match="cannot parse"):
        load_study_config(bad)
    other = tmp_path / "s.yaml"
    other.write_text("task: drawers")
    with pytest.raises(StudyConfigError, match=".toml or .json"):
        load_study_config(other)
