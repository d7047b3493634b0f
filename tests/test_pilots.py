"""Surrogate pilots: the clean expert succeeds, the corrupted pilot markedly less (measured gap)."""

from __future__ import annotations

import numpy as np
import pytest

from study.evaluation import evaluate
from study.pilots import HumanModel, PilotConfig, PilotConfigError, SurrogatePilots


def test_named_pilots_and_validation() -> None:
    assert PilotConfig.named("clean").corruption.kind == "none"
    assert PilotConfig.named("clean").human == HumanModel.perfect()
    assert PilotConfig.named("corrupted").corruption.delay_prob == 0.95
    assert PilotConfig.named("broken-pedal").corruption.pedal_zero_prob == 0.85
    with pytest.raises(PilotConfigError, match="unknown pilot"):
        PilotConfig.named("drunk")
    with pytest.raises(PilotConfigError, match="gain"):
        HumanModel(gain=0)


def test_pilot_batch_equals_single_episodes() -> None:
    from sim.tasks import make_env

    seeds, goals = [11, 12, 13], ["left", "right", "straight"]
    envs = [make_env("intersection") for _ in seeds]
    obs = np.stack(
        [
            e.reset(seed=s, options={"goal": g})[0]
            for e, s, g in zip(envs, seeds, goals, strict=True)
        ]
    )
    batch = SurrogatePilots("intersection", PilotConfig.named("corrupted"), seeds)
    batch.reset(goals, obs)
    singles = [SurrogatePilots("intersection", PilotConfig.named("corrupted"), [s]) for s in seeds]
    for p, g, o in zip(singles, goals, obs, strict=True):
        p.reset([g], o[None])
    for _ in range(40):
        raw_b, cor_b = batch.act(obs)
        for i, p in enumerate(singles):
            raw_s, cor_s = p.act(obs[i][None])
            np.testing.assert_allclose(raw_b[i], raw_s[0])
            np.testing.assert_allclose(cor_b[i], cor_s[0])
        obs = np.stack([e.step(a)[0] for e, a in zip(envs, cor_b, strict=True)])


def test_corrupted_pilot_succeeds_markedly_less_on_intersection() -> None:
    clean = evaluate("intersection", pilot="clean", episodes=40, seed=0)
    corrupted = evaluate("intersection", pilot="corrupted", episodes=40, seed=0)
    assert clean["success_rate"] >= 0.95
    assert clean["success_rate"] - corrupted["success_rate"] >= 0.3


def test_evaluation_is_reproducible_and_records_its_settings() -> None:
    a = evaluate("intersection", pilot="corrupted", episodes=8, repeats=2, seed=5)
    b = evaluate("intersection", pilot="corrupted", episodes=8, repeats=2, seed=5)
    assert a == b
    assert a["seed"] == 5 and a["pilot_config"]["corruption"]["delay_prob"] == 0.95
    assert len(a["per_repeat"]) == 2
    assert {"success_rate", "wrong_rate", "crash_rate", "timeout_rate", "mean_time_s"} <= set(a)


def test_corrupted_pilot_succeeds_markedly_less_on_drawers() -> None:
    # Measured at seed 0: the clean pilot always succeeds and the corrupted one rarely does, so a
    # gap of 0.5 leaves a wide margin. Block Choice shows no such gap with the default arm human
    # model (gain 0.4): its corrupted pilot still succeeds.
    clean = evaluate("drawers", pilot="clean", episodes=4, seed=0)
    corrupted = evaluate("drawers", pilot="corrupted", episodes=8, seed=0)
    assert clean["success_rate"] == 1.0
    assert clean["success_rate"] - corrupted["success_rate"] >= 0.5
