"""One home for every default: a study, ``disco evaluate`` and ``disco compare`` run a task's
copilots at the same settings — the task's preset in the registry (``sim.tasks``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from core.kinds import COPILOT_KINDS, SEEDINGS
from core.settings import SettingsError, env_name, get_settings
from policies.copilots import REAL_TIME_PRESET, CopilotConfig
from sim.tasks import TASK_NAMES, task_spec
from study.config import ConditionConfig, StudyConfig
from study.evaluation import copilot_config as evaluate_config
from study.runner import copilot_config as trial_config
from study.simeval.conditions import paper_conditions


def _study_configs(task: str) -> dict[str, CopilotConfig]:
    """The copilot each bare condition of a default study runs, per kind (resolved first)."""
    study = StudyConfig(
        task=task,
        conditions=(
            ConditionConfig(label="sb", copilot="state-based"),
            ConditionConfig(label="disco", copilot="disco"),
        ),
    ).resolved()
    return {c.copilot: trial_config(c, task, seed=0, clock="virtual") for c in study.conditions}


def _compare_configs(task: str) -> dict[str, list[CopilotConfig]]:
    out: dict[str, list[CopilotConfig]] = {}
    for cond in paper_conditions(task):
        out.setdefault(cond.kind, []).append(cond.copilot)
    return out


@pytest.mark.parametrize("task", TASK_NAMES)
def test_study_evaluate_and_compare_build_the_same_copilots(task: str) -> None:
    spec = task_spec(task)
    study = _study_configs(task)
    # what `disco evaluate TASK --copilot KIND` builds: the CLI passes None for each unset option
    unset = dict(gamma=None, rho=None, beta=None, seeding=None)
    unset |= dict(inference_delay=None, replan_interval=None)
    evaluate = {kind: evaluate_config(task, kind, **unset) for kind in ("state-based", "disco")}
    compare = _compare_configs(task)

    disco = study["disco"]
    assert disco == evaluate["disco"]
    assert disco in compare["disco"]  # one of the compared DiSCo conditions is the preset
    assert (disco.gamma, disco.rho, disco.beta, disco.seeding) == (
        spec.disco.gamma,
        spec.disco.rho,
        spec.disco.beta,
        spec.disco.seeding,
    )
    assert (disco.inference_delay, disco.replan_interval) == (
        REAL_TIME_PRESET["inference_delay"],
        REAL_TIME_PRESET["replan_interval"],
    )

    sb = study["state-based"]
    assert sb == evaluate["state-based"] == compare["state-based"][0]
    assert len(compare["state-based"]) == 1
    assert sb.gamma == spec.state_based_gamma
    assert compare["none"] == [evaluate_config(task, "none")]


def test_the_intersection_default_is_the_papers_metadrive_setting() -> None:
    disco = _study_configs("intersection")["disco"]
    assert (disco.gamma, disco.rho, disco.beta, disco.seeding) == (0.3, 0.5, 0.0, "user")
    for task in ("block-choice", "drawers"):
        disco = _study_configs(task)["disco"]
        assert (disco.gamma, disco.rho, disco.beta, disco.seeding) == (0.3, 1.0, 0.3, "user")


def test_a_resolved_study_stores_the_preset_and_keeps_what_it_was_given() -> None:
    cfg = StudyConfig(
        task="intersection",
        conditions=(
            ConditionConfig(label="preset", copilot="disco"),
            ConditionConfig(label="own", copilot="disco", rho=0.9, seeding="hybrid"),
        ),
    )
    assert cfg.conditions[0].gamma is None  # left out until resolved
    preset, own = cfg.resolved().conditions
    assert (preset.gamma, preset.rho, preset.beta, preset.seeding) == (0.3, 0.5, 0.0, "user")
    assert (own.gamma, own.rho, own.beta, own.seeding) == (0.3, 0.9, 0.0, "hybrid")
    assert preset.replan_interval is None  # the copilot's real-time preset
    snap = cfg.resolved().snapshot()["conditions"][0]
    assert (snap["gamma"], snap["rho"], snap["beta"], snap["seeding"]) == (0.3, 0.5, 0.0, "user")


def test_the_default_study_resolves_to_each_tasks_preset() -> None:
    for task in TASK_NAMES:
        spec = task_spec(task)
        by_kind = {c.copilot: c for c in StudyConfig(task=task).resolved().conditions}
        assert set(by_kind) == set(COPILOT_KINDS)
        d = by_kind["disco"]
        assert (d.gamma, d.rho, d.beta, d.seeding) == tuple(spec.disco.as_dict().values())
        assert by_kind["state-based"].gamma == spec.state_based_gamma
        assert by_kind["state-based"].rho is None and by_kind["none"].gamma is None


def test_compare_conditions_and_sweep_seedings_come_from_the_registry() -> None:
    for task in TASK_NAMES:
        spec = task_spec(task)
        got = [c.copilot for c in paper_conditions(task) if c.kind == "disco"]
        want = [CopilotConfig.preset(task, "disco", **p.as_dict()) for p in spec.compare]
        assert got == want
        assert set(spec.compared_seedings) <= set(SEEDINGS)
    assert task_spec("intersection").compared_seedings == ("user",)
    assert task_spec("drawers").compared_seedings == ("user", "hybrid")


def test_overrides_win_over_the_preset() -> None:
    cfg = evaluate_config("intersection", "disco", gamma=None, beta=0.3)
    assert (cfg.gamma, cfg.rho, cfg.beta) == (0.3, 0.5, 0.3)
    cond = ConditionConfig(label="x", copilot="disco", beta=0.3)
    got = trial_config(cond, "intersection")
    assert got == replace(cfg, seed=0)


def test_settings_read_the_environment_at_call_time(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISCO_DATABASE_URL", raising=False)
    assert get_settings().database_url == "sqlite:///./disco.db"
    monkeypatch.setenv("DISCO_DATABASE_URL", "sqlite:///elsewhere.db")
    assert get_settings().database_url == "sqlite:///elsewhere.db"
    monkeypatch.setenv("DISCO_DATABASE_URL", "")  # empty counts as unset
    assert get_settings().database_url == "sqlite:///./disco.db"
    monkeypatch.setenv("DISCO_FUSED_KERNELS", "PORTABLE")
    assert get_settings().fused_kernels == "portable"
    monkeypatch.setenv("DISCO_FUSED_KERNELS", "foo")
    with pytest.raises(SettingsError, match=r"DISCO_FUSED_KERNELS='foo': expected 1"):
        get_settings()
    monkeypatch.delenv("DISCO_FUSED_KERNELS")
    assert get_settings({"DISCO_SIM_KERNELS": "0"}).sim_kernels is False
    assert get_settings({"DISCO_SIM_KERNELS": "on"}).sim_kernels is True
    with pytest.raises(
        SettingsError, match=r"DISCO_SIM_KERNELS='portable': expected 1 \(default\) or 0"
    ):
        get_settings({"DISCO_SIM_KERNELS": "portable"})
    # an explicit mapping is read instead of the process environment
    got = get_settings({"DISCO_ADMIN_PASSWORD": "secret-123", "OTHER": "x"})
    assert got.admin_password is not None and got.admin_password.get_secret_value() == "secret-123"
    assert "secret-123" not in repr(got)
    assert env_name("checkpoint_dir") == "DISCO_CHECKPOINT_DIR"
    with pytest.raises(KeyError):
        env_name("nope")


def test_the_admin_form_shows_and_uses_each_tasks_preset() -> None:
    import json

    from app.study_forms import (
        NEW_STUDY_DEFAULTS,
        config_from_form,
        edit_form_values,
        form_context,
        form_values,
    )
    from app.web import Form

    context = form_context()
    assert json.loads(context["presets_json"]) == context["presets"]
    assert tuple(context["seedings"]) == SEEDINGS
    for task in TASK_NAMES:
        spec = task_spec(task)
        shown = context["presets"][task]
        assert float(shown["disco_gamma"]) == spec.disco.gamma
        assert float(shown["disco_rho"]) == spec.disco.rho
        assert float(shown["disco_beta"]) == spec.disco.beta
        assert shown["disco_seeding"] == spec.disco.seeding
        assert float(shown["sb_gamma"]) == spec.state_based_gamma
        # the new-study form leaves the parameters blank: the study gets the task's preset
        form = Form(list({**NEW_STUDY_DEFAULTS, "task": task}.items()))
        cfg = config_from_form(form).resolved()
        assert _study_configs(task) == {
            c.copilot: trial_config(c, task) for c in cfg.conditions if c.copilot != "none"
        }
        # a stored study at the preset shows blank fields, and saving it again changes nothing
        values, needs_toml = edit_form_values(cfg)
        assert not needs_toml
        assert values["disco_rho"] == values["disco_beta"] == values["sb_gamma"] == ""
    own = StudyConfig(
        task="intersection", conditions=(ConditionConfig(label="DiSCo", copilot="disco", rho=1.0),)
    ).resolved()
    values = form_values(own)
    assert (values["disco_rho"], values["disco_beta"]) == ("1", "")
    assert edit_form_values(own)[1] is False


def test_the_admin_page_renders_every_tasks_preset_and_stores_the_resolved_values(
    tmp_path: Path,
) -> None:
    import html
    import json
    import re

    from fastapi.testclient import TestClient
    from sqlalchemy import select

    from app.server import ServerSettings, build_server, create_app
    from app.study_forms import NEW_STUDY_DEFAULTS
    from study.db import transaction
    from study.models import Condition

    server = build_server(
        ServerSettings(
            database_url=f"sqlite:///{tmp_path}/app.db",
            admin_password="defaults password",
            admin_file=tmp_path / "admin.json",
            demo_studies=False,
            view_port=0,
        )
    )
    try:
        with TestClient(create_app(server), base_url="http://127.0.0.1:8000") as c:
            page = c.get("/admin/login")
            csrf = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)
            login = {"csrf": csrf, "password": "defaults password"}
            assert c.post("/admin/login", data=login, follow_redirects=False).status_code == 303
            csrf = re.search(r'data-csrf="([^"]+)"', c.get("/admin").text).group(1)
            page = c.get("/admin/studies/new").text
            data = re.search(r'data-presets="([^"]*)"', page).group(1)
            presets = json.loads(html.unescape(data))
            assert set(presets) == set(TASK_NAMES)
            assert presets["intersection"]["disco_beta"] == "0"
            assert presets["intersection"]["disco_rho"] == "0.5"
            chosen = presets[NEW_STUDY_DEFAULTS["task"]]
            field = re.search(r'<input[^>]*name="disco_rho"[^>]*>', page).group(0)
            assert f'placeholder="{chosen["disco_rho"]}"' in field and 'value=""' in field
            assert '<script src="/static/study_form.js"></script>' in page
            assert c.get("/static/study_form.js").status_code == 200
            form = {
                "csrf": csrf,
                "task": "intersection",
                "trials_per_condition": "1",
                "practice_s": "0",
                "c_sb": "1",
                "c_disco": "1",
            }
            r = c.post("/admin/studies", data=form, follow_redirects=False)
            assert r.status_code == 303, r.text
            study_id = int(r.headers["location"].rsplit("/", 1)[1])
        with transaction(server.engine) as db:
            rows = db.scalars(
                select(Condition).where(Condition.study_id == study_id, ~Condition.is_practice)
            ).all()
            got = {r.copilot: (r.gamma, r.rho, r.beta, r.seeding) for r in rows}
        assert got == {"state-based": (0.3, None, None, None), "disco": (0.3, 0.5, 0.0, "user")}
    finally:
        server.replays.shutdown()
        server.manager.shutdown()


def test_only_the_settings_object_reads_disco_variables() -> None:
    import re

    root = Path(__file__).resolve().parent.parent
    reads = re.compile(r"""(environ(\.get)?\s*[\[(]|getenv\()\s*["']DISCO_""")
    offenders = [
        str(path.relative_to(root))
        for package in ("sim", "policies", "study", "app", "analysis", "migrations")
        for path in (root / package).rglob("*.py")
        if reads.search(path.read_text(encoding="utf-8"))
    ]
    assert offenders == []
