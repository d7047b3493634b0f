"""The checkpoint registry, on SQLite and on PostgreSQL: registering real trained checkpoints and
the shipped ones, names and clashes, bad files, ``registry:NAME`` in study configs (stored as path
and SHA-256, refused for another task or kind, run by bots), automatic evaluation (its stored
settings reproduce it; failures are marked), evaluation jobs, deleting, the CLI and the admin
page."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient
from sqlalchemy import Engine, func, select

from core.settings import get_settings, registry_dir_for
from policies.checkpoint_paths import SHIPPED_DIR, checkpoint_roots, file_sha256
from policies.diffusion.configuration import DiffusionConfig
from policies.training import train
from sim.recording import record_demos
from sim.tasks import task_spec
from study.bots import run_bots
from study.config import ConditionConfig, StudyConfig
from study.db import open_database, transaction
from study.errors import CopilotUnavailableError, StudyConfigError
from study.models import PolicyCheckpoint, Study, TrainingJob, Trial
from study.registry import (
    CheckpointInUseError,
    RegistryError,
    UnknownCheckpointError,
    delete_checkpoint,
    engine_checkpoint_roots,
    engine_registry_dir,
    get_checkpoint,
    list_checkpoints,
    queue_evaluation,
    register_checkpoint,
    register_shipped,
    shipped_files,
)
from study.registry_eval import evaluate_checkpoint
from study.runner import make_copilot
from study.store import create_study, update_study

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two real intersection checkpoints trained for 2 steps on 2 expert demos (tiny nets)."""
    folder = tmp_path_factory.mktemp("tiny")
    spec = task_spec("intersection")
    demos = record_demos("intersection", episodes=2, progress=False)
    configs = {
        "diffusion": DiffusionConfig(
            obs_dim=spec.obs_dim, action_dim=spec.action_dim, down_dims=(8, 16)
        ),
        "state-based": DiffusionConfig.state_based(spec.obs_dim, spec.action_dim, down_dims=(16,)),
    }
    out = {}
    for kind, config in configs.items():
        ckpt = train(demos, config, steps=2, seed=0, kind=kind, progress=False, task=spec.name)
        out[kind] = ckpt.save(folder / f"tiny-{kind}.pt")
    return out


@pytest.fixture
def registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A registry folder of the test's own (``DISCO_REGISTRY_DIR``), on both backends."""
    folder = tmp_path / "registry"
    monkeypatch.setenv("DISCO_REGISTRY_DIR", str(folder))
    monkeypatch.delenv("DISCO_CHECKPOINT_DIR", raising=False)
    return folder


@pytest.fixture
def engine(db_url: str, registry: Path) -> Engine:
    return open_database(db_url)


def _variant(source: Path, out: Path, note: str) -> Path:
    """A copy of checkpoint ``source`` with another provenance note: other bytes, same weights."""
    data = torch.load(source, weights_only=True)
    data["provenance"]["note"] = note
    torch.save(data, out)
    return out


def _count(engine: Engine, model: Any) -> int:
    with transaction(engine) as db:
        return int(db.scalar(select(func.count()).select_from(model)) or 0)


def _study(*conditions: dict[str, Any], task: str = "intersection") -> StudyConfig:
    return StudyConfig.parse(
        {
            "task": task,
            "trials_per_condition": 1,
            "practice": {"duration_s": 0},
            "conditions": [{"label": "N"}, *conditions],
        }
    )


# ----------------------------------------------------------------------------- the folder
def test_the_registry_folder_is_beside_a_sqlite_file_else_in_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DISCO_REGISTRY_DIR", raising=False)
    monkeypatch.chdir(tmp_path)
    db = tmp_path / "data" / "study.db"
    assert registry_dir_for(f"sqlite:///{db}") == tmp_path / "data" / "disco-checkpoints"
    assert registry_dir_for("sqlite:///./x.db") == tmp_path / "disco-checkpoints"
    assert registry_dir_for("postgresql+psycopg://u@h/db") == tmp_path / "disco-checkpoints"
    assert registry_dir_for("sqlite:///:memory:") == tmp_path / "disco-checkpoints"
    monkeypatch.setenv("DISCO_DATABASE_URL", f"sqlite:///{db}")
    assert checkpoint_roots()[-1] == tmp_path / "data" / "disco-checkpoints"  # the settings' DB
    assert checkpoint_roots(tmp_path / "other")[-1] == tmp_path / "other"  # the caller's DB
    assert checkpoint_roots()[0] == SHIPPED_DIR
    monkeypatch.setenv("DISCO_REGISTRY_DIR", str(tmp_path / "mine"))
    assert get_settings().registry_dir == tmp_path / "mine"
    assert registry_dir_for(f"sqlite:///{db}") == tmp_path / "mine"  # the variable wins
    engine = open_database(f"sqlite:///{tmp_path / 'e.db'}")
    assert engine_registry_dir(engine) == tmp_path / "mine"
    assert engine_checkpoint_roots(engine)[-1] == tmp_path / "mine"


# ----------------------------------------------------------------------------- registering
def test_a_trained_checkpoint_is_copied_and_described_and_registering_again_is_a_no_op(
    engine: Engine, registry: Path, tiny: dict[str, Path]
) -> None:
    source = tiny["diffusion"]
    prov = torch.load(source, weights_only=True)["provenance"]
    entry_id = register_checkpoint(engine, source, confine=False, dataset="demos/x.npz")
    e = get_checkpoint(engine, entry_id)
    sha = file_sha256(source)
    assert (e.task, e.kind, e.source, e.sha256) == ("intersection", "diffusion", "file", sha)
    assert e.name == f"tiny-diffusion-{sha[:8]}"
    assert Path(e.path) == registry / f"{e.name}.pt" and file_sha256(e.path) == sha
    assert e.final_loss == pytest.approx(prov["final_loss"])
    assert e.code_version == prov["code_version"] and e.libraries == prov["libraries"]
    assert e.libraries["torch"] == torch.__version__
    assert e.recipe == {
        "kind": "diffusion",
        "steps": 2,
        "seed": 0,
        "overrides": {"down_dims": [8, 16]},
    }
    assert e.dataset == "demos/x.npz" and e.evaluation_status == "pending"
    assert get_checkpoint(engine, e.name) == e == get_checkpoint(engine, str(e.id))
    # the same file again: the same entry (with no name, or with its name); no second copy
    assert register_checkpoint(engine, source, confine=False) == entry_id
    assert register_checkpoint(engine, source, name=e.name, confine=False) == entry_id
    assert register_checkpoint(engine, e.path) == entry_id  # the copy, inside the roots
    assert _count(engine, PolicyCheckpoint) == 1
    assert sorted(p.name for p in registry.iterdir()) == [f"{e.name}.pt"]
    # a state-based one gets its kind and its own overrides
    sb = get_checkpoint(engine, register_checkpoint(engine, tiny["state-based"], confine=False))
    assert sb.kind == "state-based" and sb.recipe["overrides"]["down_dims"] == [16]
    assert [c.id for c in list_checkpoints(engine, task="intersection", kind="diffusion")] == [
        entry_id
    ]
    assert list_checkpoints(engine, task="drawers") == []


def test_a_name_is_one_file_and_nothing_is_overwritten(
    engine: Engine, registry: Path, tiny: dict[str, Path]
) -> None:
    first = register_checkpoint(engine, tiny["diffusion"], name="mine", confine=False)
    with pytest.raises(RegistryError, match="the name 'mine' is taken by another checkpoint"):
        register_checkpoint(engine, tiny["state-based"], name="mine", confine=False)
    with pytest.raises(RegistryError, match="already registered as 'mine'"):
        register_checkpoint(engine, tiny["diffusion"], name="again", confine=False)
    # a file of that name in the folder, not registered: never replaced
    (registry / "squatter.pt").write_bytes(b"someone else's file")
    with pytest.raises(RegistryError, match="already holds a different squatter.pt"):
        register_checkpoint(engine, tiny["state-based"], name="squatter", confine=False)
    assert (registry / "squatter.pt").read_bytes() == b"someone else's file"
    for bad in ("../up", "a b", "-x", "123", "x" * 121):
        with pytest.raises(RegistryError, match="checkpoint name"):
            register_checkpoint(engine, tiny["state-based"], name=bad, confine=False)
    with pytest.raises(RegistryError, match="name of a shipped checkpoint"):
        register_checkpoint(engine, tiny["state-based"], name="intersection-diffusion")
    for source in ("stolen", "shipped"):  # shipped entries register themselves
        with pytest.raises(RegistryError, match="unknown source"):
            register_checkpoint(engine, tiny["state-based"], source=source, confine=False)
    with pytest.raises(RegistryError, match="unknown task 'flying'"):
        list_checkpoints(engine, task="flying")
    with pytest.raises(RegistryError, match="unknown policy kind"):
        list_checkpoints(engine, kind="gpt")
    assert [c.id for c in list_checkpoints(engine)] == [first]
    assert sorted(p.name for p in registry.iterdir()) == ["mine.pt", "squatter.pt"]


def test_corrupt_unfit_missing_and_outside_files_are_refused(
    engine: Engine, registry: Path, tiny: dict[str, Path], tmp_path: Path
) -> None:
    inside = registry / "incoming"
    inside.mkdir(parents=True)
    truncated = inside / "truncated.pt"
    truncated.write_bytes(tiny["diffusion"].read_bytes()[:5000])
    other = inside / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    wrong_task = inside / "wrong-task.pt"
    data = torch.load(tiny["diffusion"], weights_only=True)
    data["provenance"]["task"] = "flying"
    torch.save(data, wrong_task)
    cases = [
        (truncated, "is corrupt or truncated"),
        (other, "is not a disco policy checkpoint"),
        (wrong_task, "does not say which task"),
        (inside / "absent.pt", "checkpoint not found"),
        (tiny["diffusion"], "is outside the checkpoint folders"),  # confined by default
        ("/etc/passwd", "is outside the checkpoint folders"),
        (f"{registry}/../../etc/passwd", "is outside the checkpoint folders"),
    ]
    for path, message in cases:
        with pytest.raises(RegistryError, match=message):
            register_checkpoint(engine, path)
    with pytest.raises(RegistryError, match="is outside the checkpoint folders"):
        register_checkpoint(engine, tiny["diffusion"], copy=False, confine=False)  # stays there
    assert _count(engine, PolicyCheckpoint) == 0
    assert sorted(p.name for p in registry.iterdir()) == ["incoming"]  # no copy was made


def test_the_shipped_checkpoints_register_once_where_they_are(
    engine: Engine, registry: Path
) -> None:
    files = shipped_files()
    assert set(files) == {
        "intersection-diffusion",
        "intersection-state-based",
        "block-choice-diffusion",
        "block-choice-state-based",
        "drawers-diffusion",
        "drawers-state-based",
        "block-choice-diffusion-epsilon",
        "drawers-diffusion-epsilon",
    }
    ids = register_shipped(engine)
    assert register_shipped(engine) == ids and len(ids) == len(files)
    assert _count(engine, PolicyCheckpoint) == len(files)
    for e in list_checkpoints(engine):
        assert e.source == "shipped" and Path(e.path) == files[e.name]
        assert e.sha256 == file_sha256(e.path) and e.name.startswith(e.task)
        assert e.kind == ("state-based" if "state-based" in e.name else "diffusion")
        assert e.final_loss is not None and e.recipe["steps"] > 0
    assert not registry.exists()  # nothing copied
    # a copy of a shipped file under no name is that entry; a shipped one cannot be deleted
    shipped = get_checkpoint(engine, "intersection-diffusion")
    assert register_checkpoint(engine, shipped.path) == shipped.id
    with pytest.raises(RegistryError, match="is a shipped checkpoint"):
        delete_checkpoint(engine, shipped.id)


# ----------------------------------------------------------------------------- study configs
def test_a_study_naming_a_registered_checkpoint_stores_its_path_and_sha256_and_runs(
    engine: Engine, registry: Path, tiny: dict[str, Path]
) -> None:
    entry = get_checkpoint(
        engine, register_checkpoint(engine, tiny["diffusion"], name="tiny-disco", confine=False)
    )
    study_id = create_study(
        engine, _study({"label": "D", "copilot": "disco", "checkpoint": "registry:tiny-disco"})
    )
    with transaction(engine) as db:
        stored = db.get(Study, study_id).config
    cond = stored["conditions"][1]
    assert cond["checkpoint"] == entry.path and cond["checkpoint_sha256"] == entry.sha256
    assert Path(cond["checkpoint"]).is_relative_to(registry)
    report = run_bots(engine, study_id, participants=1)
    assert list(report.states.values()) == ["done"]
    with transaction(engine) as db:
        statuses = list(db.scalars(select(Trial.status).where(Trial.is_practice.is_(False))))
    assert statuses == ["completed", "completed"]
    # its file is what the study needs: it cannot be deleted, and a changed file does not run
    with pytest.raises(CheckpointInUseError, match=f"used by study {study_id}"):
        delete_checkpoint(engine, "tiny-disco")
    stored_cond = StudyConfig.model_validate(stored).conditions[1]
    Path(entry.path).write_bytes(tiny["state-based"].read_bytes())
    with pytest.raises(CopilotUnavailableError, match="has changed since the study stored it"):
        make_copilot(stored_cond, "intersection", 0, "virtual", engine_checkpoint_roots(engine))
    # naming the registered file by its path is checked the same way
    again = _study({"label": "D", "copilot": "disco", "checkpoint": entry.path})
    with pytest.raises(StudyConfigError, match="missing or changed since it was registered"):
        create_study(engine, again)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs a fork server")
def test_a_live_trials_process_loads_from_the_plans_folders_and_checks_the_sha256(
    tmp_path: Path, tiny: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The trial's child process knows no database: the plan carries its registry folder."""
    from study.corruption import CorruptionConfig
    from study.runner import LiveInput, TrialControl, TrialPlan
    from study.trial_process import TrialProcess

    monkeypatch.setenv("DISCO_REGISTRY_DIR", str(tmp_path / "not-this-one"))
    folder = tmp_path / "the-databases-registry"
    folder.mkdir()
    path = folder / "d.pt"
    path.write_bytes(tiny["diffusion"].read_bytes())
    disco = ConditionConfig(
        label="DiSCo", copilot="disco", checkpoint=str(path), checkpoint_sha256=file_sha256(path)
    )
    plan = TrialPlan(
        trial_id=None,
        task="intersection",
        goal="left",
        seed=5,
        condition=disco,
        corruption=CorruptionConfig.preset("none"),
        time_limit_s=0.3,
        control_dt=0.1,
        checkpoint_roots=(SHIPPED_DIR, folder),
    )
    proc = TrialProcess(plan, LiveInput(2, stale_after_s=None), 2)
    proc.wait_ready()
    assert proc.run(plan, TrialControl(), lambda *_: None).status == "completed"
    for changed, message in (
        ({"checkpoint_roots": None}, "is outside the checkpoint folders"),
        (
            {"condition": disco.model_copy(update={"checkpoint_sha256": "0" * 64})},
            "has changed since the study stored it",
        ),
    ):
        proc = TrialProcess(replace(plan, **changed), LiveInput(2), 2)
        with pytest.raises(CopilotUnavailableError, match=message):
            proc.wait_ready()


def test_a_checkpoint_of_another_task_or_kind_is_a_clear_error(
    engine: Engine, tiny: dict[str, Path]
) -> None:
    register_shipped(engine)
    tiny_sb = get_checkpoint(
        engine, register_checkpoint(engine, tiny["state-based"], name="tiny-sb", confine=False)
    )
    disco, sb = {"label": "D", "copilot": "disco"}, {"label": "S", "copilot": "state-based"}
    cases = [
        (
            _study(disco | {"checkpoint": "registry:block-choice-diffusion"}),
            r"conditions\[1\]\.checkpoint: registered checkpoint 'block-choice-diffusion' was "
            r"trained for task 'block-choice', not this study's 'intersection'",
        ),
        (
            _study(disco | {"checkpoint": "registry:tiny-sb"}),
            "DiSCo needs a diffusion checkpoint; registered checkpoint 'tiny-sb' holds a "
            "state-based policy",
        ),
        (
            _study(sb | {"checkpoint": "registry:intersection-diffusion"}),
            "State-Based needs a state-based checkpoint",
        ),
        (
            _study(disco | {"checkpoint": str(SHIPPED_DIR / "intersection-state-based.pt")}),
            "DiSCo needs a diffusion checkpoint",  # a registered file named by its path
        ),
        (
            _study(disco | {"checkpoint": "registry:nobody"}),
            r"conditions\[1\]\.checkpoint: no registered checkpoint 'nobody'",
        ),
        (
            _study(
                sb | {"checkpoint": "registry:tiny-sb", "checkpoint_sha256": "0" * 64},
            ),
            r"conditions\[1\]\.checkpoint_sha256: 000000000000… is not the SHA-256",
        ),
    ]
    for config, message in cases:
        with pytest.raises(StudyConfigError, match=message):
            create_study(engine, config)
    assert _count(engine, Study) == 0
    with pytest.raises(StudyConfigError, match="registry:NAME needs a registered checkpoint"):
        _study(disco | {"checkpoint": "registry:../etc/passwd"})
    # the fitting ones work, by name and by path (which gets its SHA-256 too), and on edit
    study_id = create_study(
        engine, _study(sb | {"checkpoint": "registry:tiny-sb"}, disco | {"label": "D2"})
    )
    edit = _study(sb | {"checkpoint": tiny_sb.path}, disco | {"checkpoint": "registry:nobody"})
    with pytest.raises(StudyConfigError, match="no registered checkpoint 'nobody'"):
        update_study(engine, study_id, edit)
    edit = _study(disco | {"checkpoint": str(SHIPPED_DIR / "intersection-diffusion.pt")})
    update_study(engine, study_id, edit)
    with transaction(engine) as db:
        cond = db.get(Study, study_id).config["conditions"][1]
    assert cond["checkpoint_sha256"] == get_checkpoint(engine, "intersection-diffusion").sha256


# ----------------------------------------------------------------------------- evaluation
def test_evaluating_a_checkpoint_stores_the_rates_and_the_settings_that_reproduce_them(
    engine: Engine, tiny: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import study.registry_eval as registry_eval
    from study.evaluation import copilot_config, episode_seeds, evaluate

    monkeypatch.setattr(registry_eval, "PAUSE_POLL_S", 0.01)
    monkeypatch.setattr(registry_eval, "PAUSE_CHECK_S", float("inf"))  # between batches only
    entry_id = register_checkpoint(engine, tiny["diffusion"], name="tiny", confine=False)
    asked: list[int] = []
    seen: list[tuple[int, int]] = []

    def should_pause() -> bool:
        asked.append(len(seen))
        return len(asked) <= 2  # live trials need the CPU for the first two questions

    result = evaluate_checkpoint(
        engine,
        entry_id,
        episodes=2,
        repeats=2,
        seed=5,
        should_pause=should_pause,
        progress=lambda done, total: seen.append((done, total)),
    )
    assert seen == [(0, 6), (1, 6), (2, 6), (3, 6), (4, 6), (5, 6), (6, 6)]
    assert asked[:3] == [1, 1, 1] and len(asked) == 6 + 2  # before every batch, while True
    assert result["paused_s"] > 0
    e = get_checkpoint(engine, entry_id)
    assert e.evaluation_status == "done" and e.evaluation == json.loads(json.dumps(result))
    settings = result["settings"]
    assert (settings["episodes"], settings["repeats"], settings["seed"]) == (2, 2, 5)
    assert settings["episode_seeds"] == [episode_seeds(5, r, 2) for r in range(2)]
    assert settings["sha256"] == e.sha256
    runs = result["conditions"]
    assert list(runs) == ["autonomous", "no-copilot", "copilot"]
    auto = runs["autonomous"]
    assert auto["pilot"] == "clean" and auto["copilot"] == "disco"
    cfg = auto["copilot_config"]
    assert (cfg["gamma"], cfg["rho"], cfg["beta"], cfg["inference_delay"]) == (1.0, 0.0, 0.0, 0)
    preset = task_spec("intersection").disco
    cfg = runs["copilot"]["copilot_config"]
    assert (cfg["gamma"], cfg["rho"], cfg["beta"]) == (preset.gamma, preset.rho, preset.beta)
    assert runs["no-copilot"]["copilot"] == "none"
    for key in ("no-copilot", "copilot"):
        assert runs[key]["pilot"] == "corrupted"
        assert runs[key]["pilot_config"]["corruption"]["kind"] == "paper"
    assert runs["copilot"]["command"] == (
        "disco evaluate intersection --copilot disco --pilot corrupted --episodes 2 --repeats 2 "
        f"--seed 5 --checkpoint {e.path}"
    )
    assert "--gamma 1 --rho 0 --beta 0 --delay 0" in auto["command"]
    assert result["summary"] == {
        "copilot": "disco",
        "autonomous_any_goal": auto["any_goal_rate"],
        "autonomous_success": auto["success_rate"],
        "no_copilot_success": runs["no-copilot"]["success_rate"],
        "copilot_success": runs["copilot"]["success_rate"],
        "episodes": 4,
    }
    line = e.evaluation_line()
    assert line.startswith("alone, any goal ") and "→ DiSCo" in line and "(4 episodes)" in line
    # `disco evaluate` with the stored settings gives the stored result (pausing changed nothing)
    again = evaluate(
        "intersection",
        pilot="clean",
        episodes=2,
        repeats=2,
        seed=5,
        copilot=copilot_config(
            "intersection", "disco", gamma=1.0, rho=0.0, beta=0.0, inference_delay=0
        ),
        checkpoint=e.path,
    )
    assert again["per_repeat"] == auto["per_repeat"] and again["goal_mix"] == auto["goal_mix"]


def test_pausing_between_frames_changes_no_result(
    engine: Engine, tiny: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import study.registry_eval as registry_eval

    monkeypatch.setattr(registry_eval, "PAUSE_POLL_S", 0.001)
    monkeypatch.setattr(registry_eval, "PAUSE_CHECK_S", 0.0)  # asked before every frame
    entry_id = register_checkpoint(engine, tiny["diffusion"], confine=False)
    plain = evaluate_checkpoint(engine, entry_id, episodes=2, repeats=1, seed=3)
    asked: list[bool] = []

    def should_pause() -> bool:
        asked.append(len(asked) % 5 == 4)  # every fifth question: wait a moment
        return asked[-1]

    paused = evaluate_checkpoint(
        engine, entry_id, episodes=2, repeats=1, seed=3, should_pause=should_pause
    )
    assert len(asked) > 100 and paused["paused_s"] > 0  # mid-batch, not only between batches
    for key in ("autonomous", "no-copilot", "copilot"):
        assert paused["conditions"][key]["per_repeat"] == plain["conditions"][key]["per_repeat"]
        assert paused["conditions"][key]["goal_mix"] == plain["conditions"][key]["goal_mix"]


def test_a_state_based_checkpoint_is_evaluated_against_no_copilot(
    engine: Engine, tiny: dict[str, Path]
) -> None:
    entry_id = register_checkpoint(engine, tiny["state-based"], confine=False)
    result = evaluate_checkpoint(engine, entry_id, episodes=1, repeats=1)
    runs = result["conditions"]
    assert runs["autonomous"]["copilot"] == runs["copilot"]["copilot"] == "state-based"
    assert runs["autonomous"]["copilot_config"]["gamma"] == 1.0
    assert runs["copilot"]["copilot_config"]["gamma"] == task_spec("intersection").state_based_gamma
    assert result["summary"]["copilot"] == "state-based"


def test_a_failing_evaluation_is_marked_failed_with_the_reason(
    engine: Engine, tiny: dict[str, Path]
) -> None:
    entry_id = register_checkpoint(engine, tiny["diffusion"], confine=False)

    def stop() -> bool:
        raise RuntimeError("the job was cancelled")

    with pytest.raises(RegistryError, match="failed: the job was cancelled"):
        evaluate_checkpoint(engine, entry_id, episodes=1, repeats=1, should_pause=stop)
    e = get_checkpoint(engine, entry_id)
    assert e.evaluation_status == "failed"
    assert e.evaluation["error"] == "the job was cancelled"
    assert e.evaluation["settings"]["episodes"] == 1
    assert "failed: the job was cancelled" in e.evaluation_line()
    Path(e.path).write_bytes(b"replaced")
    with pytest.raises(RegistryError, match="has changed since"):
        evaluate_checkpoint(engine, entry_id, episodes=1, repeats=1)
    assert get_checkpoint(engine, entry_id).evaluation_status == "failed"
    Path(e.path).unlink()
    with pytest.raises(RegistryError, match="is missing"):
        evaluate_checkpoint(engine, entry_id, episodes=1, repeats=1)
    with pytest.raises(RegistryError, match="episodes must be a whole number >= 1"):
        evaluate_checkpoint(engine, entry_id, episodes=0)
    with pytest.raises(UnknownCheckpointError):
        evaluate_checkpoint(engine, 999)


def test_an_evaluation_is_queued_once_for_the_job_runner(
    engine: Engine, tiny: dict[str, Path]
) -> None:
    entry_id = register_checkpoint(engine, tiny["diffusion"], confine=False, dataset="d.npz")
    job_id = queue_evaluation(engine, entry_id)
    assert queue_evaluation(engine, entry_id) == job_id  # one while it waits
    with transaction(engine) as db:
        job = db.get(TrainingJob, job_id)
        assert (job.kind, job.status, job.checkpoint_id, job.task) == (
            "evaluate",
            "queued",
            entry_id,
            "intersection",
        )
        assert job.recipe == {"episodes": 5, "repeats": 2, "seed": 0}
        assert job.total_steps == 6 and job.dataset == "d.npz"
        job.status = "completed"
    assert queue_evaluation(engine, entry_id, episodes=3, repeats=1) != job_id
    with pytest.raises(UnknownCheckpointError):
        queue_evaluation(engine, 12345)
    with pytest.raises(RegistryError, match="repeats must be"):
        queue_evaluation(engine, entry_id, repeats=0)


def test_deleting_removes_the_entry_and_its_copy(engine: Engine, tiny: dict[str, Path]) -> None:
    e = get_checkpoint(engine, register_checkpoint(engine, tiny["diffusion"], confine=False))
    queue_evaluation(engine, e.id)
    assert delete_checkpoint(engine, e.name).id == e.id
    assert not Path(e.path).exists() and tiny["diffusion"].exists()
    with pytest.raises(UnknownCheckpointError):
        get_checkpoint(engine, e.id)
    with transaction(engine) as db:
        assert db.scalar(select(TrainingJob.checkpoint_id)) is None  # the job stays, unlinked


# ----------------------------------------------------------------------------- command line
@pytest.mark.parametrize("db_backend", ["sqlite"])
def test_the_cli_lists_registers_evaluates_and_deletes(
    db_url: str, registry: Path, tiny: dict[str, Path], run_cli: Callable[..., Any]
) -> None:
    db = ("--db", db_url)
    code, out, err = run_cli(
        "checkpoints", "register", str(tiny["diffusion"]), "--name", "cli", *db
    )
    assert code == 0, err
    made = json.loads(out)
    assert made["name"] == "cli" and Path(made["path"]) == registry / "cli.pt"
    code, out, _ = run_cli(
        "checkpoints", "list", "--task", "intersection", "--json", "--db", db_url
    )
    names = [c["name"] for c in json.loads(out)["checkpoints"]]
    assert names == ["intersection-diffusion", "intersection-state-based", "cli"]
    code, out, err = run_cli(
        "checkpoints", "evaluate", "cli", "--episodes", "1", "--repeats", "1", *db
    )
    assert code == 0, err
    assert json.loads(out)["summary"]["episodes"] == 1
    code, out, _ = run_cli("checkpoints", "list", "--db", db_url)
    line = next(row for row in out.splitlines() if " cli " in row)
    assert "alone, any goal" in line and "(1 episode)" in line
    code, out, err = run_cli("checkpoints", "delete", "nobody", "--db", db_url)
    assert code == 2 and "error: no registered checkpoint 'nobody'" in err
    assert "Traceback" not in err
    junk = registry.parent / "junk.pt"
    junk.write_bytes(b"junk")
    code, out, err = run_cli("checkpoints", "register", str(junk), "--db", db_url)
    assert code == 2 and err.startswith(f"error: checkpoint {junk} is corrupt or truncated")
    code, out, _ = run_cli("checkpoints", "delete", str(made["id"]), "--db", db_url)
    assert code == 0 and json.loads(out) == {"deleted": made["id"], "name": "cli"}


def test_validate_leaves_a_registered_name_to_the_database(tmp_path: Path) -> None:
    from study.validate import check_study_config

    path = tmp_path / "s.toml"
    path.write_text(
        'task = "intersection"\n[[conditions]]\nlabel = "D"\ncopilot = "disco"\n'
        'checkpoint = "registry:my-policy"\n'
    )
    report = check_study_config(path)
    assert report.ok, report.lines()
    (note,) = report.warnings
    assert "registry:my-policy" in note and "checked when the study is created" in note


# ----------------------------------------------------------------------------- admin page
PASSWORD = "registry page password"


@pytest.fixture(scope="module")
def server(module_db_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from app.server import ServerSettings, build_server

    tmp = tmp_path_factory.mktemp("registry-page")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DISCO_REGISTRY_DIR", str(tmp / "registry"))
        mp.delenv("DISCO_CHECKPOINT_DIR", raising=False)
        s = build_server(
            ServerSettings(
                database_url=module_db_url,
                admin_password=PASSWORD,
                admin_file=tmp / "admin.json",
                demo_studies=False,
                view_port=0,
            )
        )
        yield s
        s.replays.shutdown()
        s.manager.shutdown()


@pytest.fixture(scope="module")
def client(server: Any) -> Iterator[TestClient]:
    from app.server import create_app

    with TestClient(create_app(server), base_url="http://127.0.0.1:8000") as c:
        yield c


@pytest.fixture(scope="module")
def csrf(client: TestClient) -> str:
    """Log ``client`` in; the session's CSRF token."""
    page = client.get("/admin/login")
    token = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)
    login = {"csrf": token, "password": PASSWORD}
    assert client.post("/admin/login", data=login, follow_redirects=False).status_code == 303
    return re.search(r'data-csrf="([^"]+)"', client.get("/admin").text).group(1)


def test_the_page_lists_each_tasks_checkpoints_and_is_linked(client: TestClient, csrf: str) -> None:
    page = client.get("/admin/checkpoints")
    assert page.status_code == 200
    assert '<a href="/admin/checkpoints">Checkpoints</a>' in client.get("/admin").text
    for task in ("intersection", "block-choice", "drawers"):
        assert f'id="checkpoints-{task}"' in page.text
    assert "<code>drawers-diffusion-epsilon</code>" in page.text
    assert page.text.count('<span class="tag">shipped</span>') == 8
    anon = TestClient(client.app, base_url="http://127.0.0.1:8000")
    r = anon.get("/admin/checkpoints", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/admin/login")


def test_registering_from_the_page_checks_the_path_and_the_token(
    client: TestClient, csrf: str, server: Any, tiny: dict[str, Path]
) -> None:
    registry = engine_registry_dir(server.engine)
    incoming = registry / "incoming"
    incoming.mkdir(parents=True, exist_ok=True)
    good = incoming / "page.pt"
    good.write_bytes(tiny["diffusion"].read_bytes())
    (incoming / "broken.pt").write_bytes(b"not a checkpoint")
    bad = [
        ({"path": ""}, "give the checkpoint file"),
        ({"path": str(tiny["diffusion"])}, "is outside the checkpoint folders"),
        ({"path": "/etc/passwd"}, "is outside the checkpoint folders"),
        ({"path": str(incoming / "broken.pt")}, "is corrupt or truncated"),
        ({"path": str(good), "name": "no way"}, "checkpoint name"),
        ({"path": "x" * 5000}, "too long"),
    ]
    for data, message in bad:
        r = client.post("/admin/checkpoints", data={"csrf": csrf, **data})
        assert r.status_code == 400, (data, r.status_code)
        assert message in r.text and 'id="error-message"' in r.text and "Traceback" not in r.text
    anon = TestClient(client.app, base_url="http://127.0.0.1:8000")
    assert anon.post("/admin/checkpoints", data={"path": str(good)}).status_code == 401
    for token in ({}, {"csrf": "wrong"}):
        r = client.post("/admin/checkpoints", data={"path": str(good), **token})
        assert r.status_code == 403 and "CSRF" in r.text
    assert list_checkpoints(server.engine, task="intersection", kind="diffusion")[1:] == []
    data = {"csrf": csrf, "path": str(good), "name": "from-page", "evaluate": "1"}
    r = client.post("/admin/checkpoints", data=data, follow_redirects=False)
    assert r.status_code == 303
    entry = get_checkpoint(server.engine, "from-page")
    assert r.headers["location"] == f"/admin/checkpoints#c{entry.id}"
    assert Path(entry.path) == good.resolve()  # already in the registry folder: not copied
    with transaction(server.engine) as db:
        job = db.scalars(select(TrainingJob).where(TrainingJob.checkpoint_id == entry.id)).one()
        assert (job.kind, job.status) == ("evaluate", "queued")
    row = re.search(rf'<tr id="c{entry.id}">.*?</tr>', client.get("/admin/checkpoints").text, re.S)
    assert "evaluation queued" in row.group(0) and "disabled" in row.group(0)


def test_evaluate_and_delete_buttons(
    client: TestClient, csrf: str, server: Any, tiny: dict[str, Path]
) -> None:
    entry_id = register_checkpoint(server.engine, tiny["state-based"], confine=False)
    url = f"/admin/checkpoints/{entry_id}"
    assert client.post(f"{url}/evaluate", data={"n": "1"}).status_code == 403
    r = client.post(f"{url}/evaluate", data={"csrf": csrf}, follow_redirects=False)
    assert r.status_code == 303
    with transaction(server.engine) as db:
        assert (
            db.scalar(
                select(func.count()).where(
                    TrainingJob.checkpoint_id == entry_id, TrainingJob.kind == "evaluate"
                )
            )
            == 1
        )
    r = client.post("/admin/checkpoints/99999/evaluate", data={"csrf": csrf})
    assert r.status_code == 404
    name = get_checkpoint(server.engine, entry_id).name
    study_id = create_study(
        server.engine,
        _study({"label": "S", "copilot": "state-based", "checkpoint": f"registry:{name}"}),
    )
    r = client.post(f"{url}/delete", data={"csrf": csrf})
    assert r.status_code == 409 and f"used by study {study_id}" in r.text
    shipped = get_checkpoint(server.engine, "drawers-diffusion")
    r = client.post(f"/admin/checkpoints/{shipped.id}/delete", data={"csrf": csrf})
    assert r.status_code == 400 and "shipped checkpoint" in r.text
    other = _variant(tiny["diffusion"], tiny["diffusion"].with_name("free.pt"), "free")
    free = register_checkpoint(server.engine, other, name="free", confine=False)
    assert client.post(f"/admin/checkpoints/{free}/delete", data={"n": "1"}).status_code == 403
    r = client.post(
        f"/admin/checkpoints/{free}/delete", data={"csrf": csrf}, follow_redirects=False
    )
    assert r.status_code == 303
    with pytest.raises(UnknownCheckpointError):
        get_checkpoint(server.engine, free)


def test_the_study_form_offers_the_tasks_registered_checkpoints(
    client: TestClient, csrf: str, server: Any, tiny: dict[str, Path]
) -> None:
    name = "form-disco"
    mine = _variant(tiny["diffusion"], tiny["diffusion"].with_name("form.pt"), "form")
    entry = get_checkpoint(
        server.engine, register_checkpoint(server.engine, mine, name=name, confine=False)
    )
    page = client.get("/admin/studies/new").text
    select_html = re.search(r'<select name="disco_checkpoint".*?</select>', page, re.S).group(0)
    assert '<option value="" selected>default (block-choice-diffusion.pt)</option>' in select_html
    assert f'value="registry:{name}" data-task="intersection"' in select_html
    assert 'value="registry:drawers-diffusion-epsilon" data-task="drawers"' in select_html
    assert "state-based" not in select_html  # the DiSCo choice holds diffusion policies only
    sb_html = re.search(r'<select name="sb_checkpoint".*?</select>', page, re.S).group(0)
    assert 'value="registry:intersection-state-based"' in sb_html
    form = {
        "csrf": csrf,
        "task": "intersection",
        "trials_per_condition": "1",
        "practice_s": "0",
        "c_none": "1",
        "c_disco": "1",
        "disco_checkpoint": f"registry:{name}",
    }
    r = client.post("/admin/studies", data=form, follow_redirects=False)
    assert r.status_code == 303, r.text
    study_id = int(r.headers["location"].rsplit("/", 1)[1])
    with transaction(server.engine) as db:
        cond = db.get(Study, study_id).config["conditions"][1]
    assert (cond["checkpoint"], cond["checkpoint_sha256"]) == (entry.path, entry.sha256)
    edit = client.get(f"/admin/studies/{study_id}/edit").text
    assert "edit-toml-note" not in edit  # the choice shows the stored checkpoint
    assert f'<option value="registry:{name}" data-task="intersection" selected>' in edit
    for value, message in (
        (str(SHIPPED_DIR / "intersection-diffusion.pt"), "choose a registered checkpoint"),
        ("registry:block-choice-diffusion", "trained for task &#39;block-choice&#39;"),
    ):
        r = client.post("/admin/studies", data={**form, "disco_checkpoint": value})
        assert r.status_code == 400 and message in r.text, (value, r.text[-600:])
