"""Study configuration: paper defaults, TOML / JSON loading, and errors that name the field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from policies.checkpoint_paths import CheckpointError, confine_checkpoint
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


# ----------------------------------------------------------------------------- checkpoints
CKPT = Path(__file__).resolve().parents[1] / "policies" / "checkpoints"


def _with_checkpoint(checkpoint: str) -> StudyConfig:
    return StudyConfig.parse(
        {
            "task": "drawers",
            "conditions": [
                {"label": "N"},
                {"label": "D", "copilot": "disco", "checkpoint": checkpoint},
            ],
        }
    )


def test_checkpoints_are_confined_to_the_given_folders(tmp_path: Path) -> None:
    """The one check, over any list of folders (the shipped one, $DISCO_CHECKPOINT_DIR, more
    to come), after symbolic links and ``..`` are resolved."""
    a, b, out = tmp_path / "a", tmp_path / "b", tmp_path / "out"
    for d in (a, b, out):
        d.mkdir()
    (out / "x.pt").write_bytes(b"x")
    (b / "link.pt").symlink_to(out / "x.pt")
    (tmp_path / "a-link").symlink_to(a, target_is_directory=True)
    roots = [tmp_path / "a-link", b]  # a folder given through a link counts as its target
    assert confine_checkpoint(a / "p.pt", roots) == a / "p.pt"  # there or not: inside
    assert confine_checkpoint(b / "sub" / ".." / "q.pt", roots) == b / "q.pt"
    for outside in (out / "x.pt", a / ".." / "out" / "x.pt", b / "link.pt", "/etc/passwd", "\0"):
        with pytest.raises(CheckpointError, match="is outside the checkpoint folders"):
            confine_checkpoint(outside, roots)
    with pytest.raises(CheckpointError, match=r"\(none\)"):
        confine_checkpoint(a / "p.pt", [])


def test_a_study_with_a_checkpoint_outside_the_folders_is_refused_when_resolved(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DISCO_CHECKPOINT_DIR", raising=False)
    registry = tmp_path / "registry"
    monkeypatch.setenv("DISCO_REGISTRY_DIR", str(registry))
    for bad in ("/etc/passwd", "/etc/no-such-file", f"{CKPT}/../../../etc/passwd"):
        cfg = _with_checkpoint(bad)  # a stored study with one still loads ...
        with pytest.raises(StudyConfigError, match=r"conditions\[1\]\.checkpoint: checkpoint '"):
            cfg.resolved()  # ... but no study is created or changed with one
        assert cfg.checkpoint_problems() == [
            f"conditions[1].checkpoint: checkpoint {bad!r} is outside the checkpoint folders "
            f"({CKPT}, {registry}): put the file in one of them (or register it: disco "
            "checkpoints register), or point DISCO_CHECKPOINT_DIR at its folder"
        ]
    assert _with_checkpoint(str(registry / "mine.pt")).checkpoint_problems() == []
    assert _with_checkpoint("registry:mine").checkpoint_problems() == []  # the database's
    assert _with_checkpoint(str(CKPT / "epsilon" / "drawers-diffusion.pt")).resolved()
    mine = tmp_path / "mine"
    mine.mkdir()
    monkeypatch.setenv("DISCO_CHECKPOINT_DIR", str(mine))
    assert _with_checkpoint(str(mine / "d.pt")).checkpoint_problems() == []
    monkeypatch.chdir(tmp_path)
    assert _with_checkpoint("mine/d.pt").checkpoint_problems() == []  # relative: from the cwd
    (problem,) = _with_checkpoint("../x.pt").checkpoint_problems()
    assert f"from the working directory {tmp_path}" in problem
