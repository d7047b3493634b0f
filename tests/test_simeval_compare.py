"""Simulated evaluation: per-episode noise, batched = unbatched, statistics, ``disco compare``."""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats as sps

from policies.copilots import CopilotConfig, make_batch_copilot, make_copilot
from policies.sampler import PlanNoise, SamplerError
from sim.intersection.world import OBS_DIM
from study.evaluation import episode_seeds
from study.simeval.compare import compare, condition_statistics, disco_lead, to_markdown
from study.simeval.conditions import Condition, paper_conditions, run_condition
from study.simeval.errors import SimEvalError

CliRunner = Callable[..., tuple[int, str, str]]
pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------ per-episode noise
def test_draw_rows_gives_each_row_its_own_stream() -> None:
    gens = [torch.Generator().manual_seed(s) for s in (3, 7, 11)]
    noise = PlanNoise.draw_rows((3, 16, 2), k_sw=5, k_ip=3, generators=gens)
    for b, s in enumerate((3, 7, 11)):
        alone = PlanNoise.draw((1, 16, 2), 5, 3, torch.Generator().manual_seed(s))
        assert torch.equal(noise.forward[b], alone.forward[0])
        assert torch.equal(noise.steps[:, b], alone.steps[:, 0])
        assert torch.equal(noise.inpaint[:, b], alone.inpaint[:, 0])
    with pytest.raises(SamplerError, match="one per row"):
        PlanNoise.draw_rows((2, 16, 2), 5, 3, gens)


@pytest.mark.parametrize("kind", ["disco", "state-based"])
def test_batch_row_with_its_seed_equals_a_single_episode_copilot(
    ckpts: dict[str, Path], kind: str
) -> None:
    path = ckpts["diffusion" if kind == "disco" else "state-based"]
    config = CopilotConfig.preset("intersection", kind)
    rng = np.random.default_rng(0)
    n, frames = 5, 20
    seeds = episode_seeds(0, 0, n)
    obs = rng.uniform(-1, 1, (frames, n, OBS_DIM)).astype(np.float32)
    user = rng.uniform(-1, 1, (frames, n, 2))
    batch = make_batch_copilot(config, path, task="intersection")
    batch.reset(obs[0], seeds=seeds)
    together = np.stack([batch.step(obs[f], user[f])[0] for f in range(frames)])
    single = make_copilot(config, path, task="intersection")
    for i in (0, 3):  # any row, wherever it sits in the batch
        single.reset(obs[0, i], seed=seeds[i])
        alone = np.stack([single.step(obs[f, i], user[f, i])[0] for f in range(frames)])
        np.testing.assert_allclose(together[:, i], alone, atol=1e-5)
    # the batch's first 2 rows alone: the same actions (noise does not depend on N)
    batch.reset(obs[0, :2], seeds=seeds[:2])
    small = np.stack([batch.step(obs[f, :2], user[f, :2])[0] for f in range(frames)])
    np.testing.assert_allclose(together[:, :2], small, atol=1e-5)


def test_seed_and_seeds_are_exclusive(ckpts: dict[str, Path]) -> None:
    cop = make_batch_copilot(
        CopilotConfig.preset("intersection", "disco"), ckpts["diffusion"], task="intersection"
    )
    obs = np.zeros((2, OBS_DIM), np.float32)
    with pytest.raises(ValueError, match="not both"):
        cop.reset(obs, seed=1, seeds=[1, 2])
    with pytest.raises(ValueError, match="one seed per episode"):
        cop.reset(obs, seeds=[1])


@pytest.mark.parametrize("kind", ["disco", "state-based"])
def test_batched_and_unbatched_rollouts_of_the_same_seeds_agree(
    ckpts: dict[str, Path], kind: str
) -> None:
    path = ckpts["diffusion" if kind == "disco" else "state-based"]
    config = CopilotConfig.preset("intersection", kind)
    n = 4 if kind == "disco" else 2  # the State-Based Copilot denoises every frame: slower
    kw = dict(record_positions=True)
    together = run_condition("intersection", "corrupted", config, n, 2, 5, path, batch_size=8, **kw)
    apart = run_condition("intersection", "corrupted", config, n, 2, 5, path, batch_size=1, **kw)
    for rep_a, rep_b in zip(together.repeats, apart.repeats, strict=True):
        assert [(e.seed, e.goal, e.outcome, e.frames) for e in rep_a] == [
            (e.seed, e.goal, e.outcome, e.frames) for e in rep_b
        ]
        for a, b in zip(rep_a, rep_b, strict=True):
            np.testing.assert_allclose(np.array(a.trajectory), np.array(b.trajectory), atol=1e-3)
    assert together.per_repeat() == apart.per_repeat()


# ------------------------------------------------------------------------------ statistics
def _known() -> dict[str, dict[str, list[float | None]]]:
    a = [0.10, 0.12, 0.08, 0.14, 0.06, 0.11]
    b = [0.20, 0.22, 0.18, 0.25, 0.19, 0.21]
    c = [0.40, 0.44, 0.38, 0.46, 0.41, 0.39]
    out = {}
    for label, vals in (("No Copilot", a), ("State-Based", b), ("DiSCo", c)):
        out[label] = {
            "success_rate": vals,
            "crash_rate": [1 - v for v in vals],
            "wrong_rate": [0.0] * 6,
            "timeout_rate": [0.0] * 6,
            "mean_time_s": [10.0 + v for v in vals],
        }
    return out


def test_statistics_on_known_inputs() -> None:
    per = _known()
    kruskal, pairs = condition_statistics("intersection", per, "mannwhitney", 0.01)
    groups = [per[k]["success_rate"] for k in per]
    h, p = sps.kruskal(*groups)
    success = next(k for k in kruskal if k["measure"] == "success_rate")
    assert success["H"] == pytest.approx(h) and success["p"] == pytest.approx(p)
    assert success["df"] == 2 and success["significant"]
    wrong = next(k for k in kruskal if k["measure"] == "wrong_rate")
    assert wrong["H"] is None and "not testable" in wrong["note"]  # all equal: no test, no NaN
    sp = [t for t in pairs if t["measure"] == "success_rate"]
    assert [(t["a"], t["b"]) for t in sp] == [
        ("No Copilot", "State-Based"),
        ("No Copilot", "DiSCo"),
        ("State-Based", "DiSCo"),
    ]
    raw = sps.mannwhitneyu(groups[0], groups[2], method="asymptotic", use_continuity=False)
    assert sp[1]["p"] == pytest.approx(raw.pvalue)
    assert sp[1]["p_holm"] == pytest.approx(min(1.0, 3 * raw.pvalue))  # all three p equal here
    assert sp[1]["statistic"] < 0 and sp[1]["mean_b"] == pytest.approx(np.mean(groups[2]))
    _, ranks = condition_statistics("intersection", per, "ranksums", 0.01)
    z, p_rs = sps.ranksums(groups[1], groups[2])
    row = next(t for t in ranks if t["measure"] == "success_rate" and t["a"] == "State-Based")
    assert row["statistic"] == pytest.approx(z) and row["p"] == pytest.approx(p_rs)
    # 6 vs 6 fully separated: z = -2.88, p = 0.0039, Holm x3 = 0.012 -> not below 0.01
    conds = [
        {"label": k, "copilot": c, "success_rate": float(np.mean(per[k]["success_rate"]))}
        for k, c in (("No Copilot", "none"), ("State-Based", "state-based"), ("DiSCo", "disco"))
    ]
    lead = disco_lead(conds, pairs, alpha=0.01)
    assert [v["baseline"] for v in lead[0]["vs"]] == ["No Copilot", "State-Based"]
    assert all(v["higher"] for v in lead[0]["vs"]) and not lead[0]["leads_all_baselines"]
    assert disco_lead(conds, pairs, alpha=0.05)[0]["leads_all_baselines"]


# ---------------------------------------------------------------------------------- compare
def test_paper_conditions() -> None:
    car = paper_conditions("intersection")
    assert [c.label for c in car] == [
        "No Copilot",
        "State-Based (γ=0.3)",
        "DiSCo (γ=0.3, ρ=0.0)",
        "DiSCo (γ=0.3, ρ=0.5)",
        "DiSCo (γ=1.0, ρ=0.9)",
    ]
    assert [(c.copilot.beta, c.copilot.seeding) for c in car[2:]] == [(0.0, "user")] * 3
    arm = paper_conditions("drawers")
    assert [(c.kind, c.params()["seeding"]) for c in arm] == [
        ("none", None),
        ("state-based", None),
        ("disco", "user"),
        ("disco", "hybrid"),
    ]
    assert {(c.copilot.gamma, c.copilot.rho, c.copilot.beta) for c in arm[2:]} == {(0.3, 1.0, 0.3)}
    assert arm[1].params() == {
        "copilot": "state-based",
        "gamma": 0.3,
        "rho": None,
        "beta": 0.0,
        "seeding": None,
    }


def test_compare_cli_json_and_out_files(
    ckpts: dict[str, Path], tmp_path: Path, run_cli: CliRunner
) -> None:
    out = tmp_path / "report"
    args = ["compare", "intersection", "--episodes", "2", "--repeats", "3", "--seed", "2"]
    args += ["--checkpoint", str(ckpts["diffusion"])]
    args += ["--state-based-checkpoint", str(ckpts["state-based"])]
    code, stdout, _ = run_cli(*args, "--workers", "1", "--json", "--out", str(out))
    assert code == 0
    result = json.loads(stdout)
    assert {k: result[k] for k in ("task", "pilot", "episodes", "repeats", "seed")} == {
        "task": "intersection",
        "pilot": "corrupted",
        "episodes": 2,
        "repeats": 3,
        "seed": 2,
    }
    labels = [c["label"] for c in result["conditions"]]
    assert labels == [c.label for c in paper_conditions("intersection")]
    for c in result["conditions"]:
        assert {"copilot", "gamma", "rho", "beta", "seeding", "success_rate"} <= set(c)
        assert len(c["per_repeat_success"]) == 3
        assert c["success_rate"] == pytest.approx(np.mean(c["per_repeat_success"]))
    assert result["conditions"][0]["gamma"] is None  # No Copilot has no γ
    assert result["tests"] and {"measure", "a", "b", "statistic", "p"} <= set(result["tests"][0])
    assert len([t for t in result["tests"] if t["measure"] == "success_rate"]) == 10
    assert len(result["disco_lead"]) == 3 and not result["failures"]
    names = sorted(p.name for p in out.iterdir())
    assert names == ["compare.csv", "compare.json", "compare.md", "compare_tests.csv"]
    assert json.loads((out / "compare.json").read_text())["conditions"] == result["conditions"]
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert [r["label"] for r in rows] == labels
    assert float(rows[0]["success_rate"]) == pytest.approx(result["conditions"][0]["success_rate"])
    tests = list(csv.DictReader((out / "compare_tests.csv").open()))
    assert tests[0]["test"] == "kruskal-wallis" and tests[-1]["test"] == "mannwhitney"
    md = (out / "compare.md").read_text()
    assert "| Condition | Success ↑ | Crash ↓ |" in md and "Kruskal-Wallis" in md
    # the same seeds give the same table (and the No Copilot row matches disco evaluate's seeds)
    again = compare(
        "intersection",
        episodes=2,
        repeats=3,
        seed=2,
        conditions=[Condition("No Copilot", CopilotConfig.preset("intersection", "none"))],
        workers=1,
    )
    assert (
        again["conditions"][0]["per_repeat_success"]
        == result["conditions"][0]["per_repeat_success"]
    )
    assert "No Copilot" in to_markdown(again)


@pytest.mark.parametrize(
    "args, message",
    [
        (["compare", "highway"], "unknown task 'highway'"),
        (["compare", "intersection", "--pilot", "drunk"], "unknown pilot 'drunk'"),
        (["compare", "intersection", "--episodes", "0"], "episodes must be"),
        (["sweep", "intersection", "--gammas", "0,1.5", "--rhos", "0"], "gamma must be in [0, 1]"),
        (["sweep", "intersection", "--gammas", "0.3", "--rhos", "-0.1"], "rho must be in [0, 1]"),
        (["sweep", "intersection", "--gammas", "", "--rhos", "0"], "gammas must list"),
        (["sweep", "intersection", "--gammas", "a", "--rhos", "0"], "'a' is not a number"),
        (["sweep", "intersection", "--gammas", "0", "--rhos", "0", "--seedings", "x"], "seedings"),
        (["plot-trajectories", "intersection", "--goal", "home"], "unknown goal 'home'"),
    ],
)
def test_bad_input_is_one_line_exit_2(
    args: list[str], message: str, tmp_path: Path, run_cli: CliRunner
) -> None:
    if args[0] == "sweep":
        args = [*args, "--out", str(tmp_path / "sw")]
    if args[0] == "plot-trajectories":
        args = [*args, "--out", str(tmp_path / "t.png")]
    code, _, err = run_cli(*args)
    assert code == 2
    assert err.startswith("error: ") and message in err and err.count("\n") == 1


def test_unwritable_out_and_missing_checkpoint(tmp_path: Path, run_cli: CliRunner) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, _, err = run_cli("compare", "intersection", "--out", str(blocker / "sub"))
    assert code == 2 and err.startswith("error: cannot create") and err.count("\n") == 1
    missing = ["--checkpoint", str(tmp_path / "missing-d.pt")]
    missing += ["--state-based-checkpoint", str(tmp_path / "missing-s.pt")]
    code, _, err = run_cli("compare", "intersection", *missing)
    assert code == 2 and "checkpoint not found" in err and "missing-" in err
    assert err.count("\n") == 1
    with pytest.raises(SimEvalError, match="unique"):
        compare("intersection", conditions=[paper_conditions("intersection")[0]] * 2)
