"""The example studies in ``examples/studies/``: each loads through the loader ``disco study
create`` uses, resolves, passes ``disco study validate`` (checkpoints included) and is created
by ``disco study create``; the paper's two arm studies match its design, and copilot parameters
are written only where they depart from the task preset."""

from __future__ import annotations

import json
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest

from study.config import StudyConfig, load_study_config
from study.validate import check_study_config

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples" / "studies").glob("*.toml"))
PAPER = ["No Copilot", "State-Based Copilot", "DiSCo"]


def test_the_examples_are_there() -> None:
    assert {p.name for p in EXAMPLES} >= {
        "block-choice.toml",
        "drawers.toml",
        "intersection.toml",
        "pilot.toml",
    }


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_each_example_loads_resolves_and_validates(
    path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(ROOT)  # relative checkpoint paths are resolved from the working directory
    monkeypatch.delenv("DISCO_CHECKPOINT_DIR", raising=False)
    cfg = load_study_config(path)
    resolved = cfg.resolved()
    assert resolved.time_limit_s and resolved.goals and resolved.seed is not None
    assert StudyConfig.model_validate(resolved.snapshot()) == resolved
    report = check_study_config(path)
    assert report.ok, report.lines()
    assert report.warnings == []  # every example balances its goals
    copilots = [c for c in (*cfg.conditions, cfg.practice.condition) if c.copilot != "none"]
    assert len(report.checkpoints) == len(copilots)


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_copilot_parameters_are_written_only_where_they_depart_from_the_preset(
    path: Path,
) -> None:
    from policies.copilots import CopilotConfig

    data = tomllib.loads(path.read_text(encoding="utf-8"))
    conditions = [*data.get("conditions", []), data.get("practice", {}).get("condition", {})]
    for cond in conditions:
        kind = cond.get("copilot", "none")
        if kind == "none":
            continue
        preset = CopilotConfig.preset(data["task"], kind)
        for name in ("gamma", "rho", "beta", "seeding", "replan_interval"):
            if name in cond:
                assert cond[name] != getattr(preset, name), (path.name, cond["label"], name)


@pytest.mark.parametrize("name", ["block-choice", "drawers"])
def test_the_papers_arm_studies(name: str) -> None:
    cfg = load_study_config(ROOT / "examples" / "studies" / f"{name}.toml")
    assert cfg.task == name
    assert [(c.label, c.copilot) for c in cfg.conditions] == list(
        zip(PAPER, ["none", "state-based", "disco"], strict=True)
    )
    assert cfg.order_scheme == "randomized-interleaved"
    assert cfg.corruption.kind == "paper"
    assert cfg.practice.duration_s == 300 and cfg.practice.condition.copilot == "none"
    assert cfg.questionnaires.ease_control_effect == "every-trial"
    goals = len(cfg.resolved().goals or ())
    assert cfg.trials_per_condition % goals == 0
    assert cfg.time_limit_s is None  # the task's own limit (20 s / 100 s) is the paper's
    assert [f.name for f in cfg.demographics][:3] == ["age", "sex", "robotics_experience"]


def test_drawers_disco_uses_the_epsilon_checkpoint() -> None:
    cfg = load_study_config(ROOT / "examples" / "studies" / "drawers.toml")
    disco = next(c for c in cfg.conditions if c.copilot == "disco")
    assert disco.checkpoint == "policies/checkpoints/epsilon/drawers-diffusion.pt"
    assert (ROOT / disco.checkpoint).is_file()


def test_the_pilot_is_short() -> None:
    cfg = load_study_config(ROOT / "examples" / "studies" / "pilot.toml")
    assert len(cfg.conditions) * cfg.trials_per_condition <= 6
    assert cfg.practice.duration_s <= 30 and cfg.seed is not None


def test_disco_study_create_accepts_every_example(
    run_cli: Callable[..., tuple[int, str, str]],
    db_url: str,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(ROOT)
    db = db_url
    ids = []
    for path in EXAMPLES:
        code, out, err = run_cli("study", "create", "--config", str(path), "--db", db)
        assert code == 0, err
        ids.append(json.loads(out)["study_id"])
    assert len(set(ids)) == len(EXAMPLES)
