"""The copilot interface: levels, presets, blending, receding-horizon indexing, seeding, batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.checkpoint import Checkpoint, CheckpointError
from policies.copilots import (
    BatchCopilot,
    CopilotConfig,
    CopilotConfigError,
    CopilotInputError,
    diffusion_levels,
    hybrid_seed,
    make_batch_copilot,
    make_copilot,
    user_centric_seed,
)
from policies.diffusion.configuration import DiffusionConfig
from policies.diffusion.modeling import DiffusionModel
from policies.normalize import Normalizer
from policies.synthetic import synthetic_demos

N_OBS, D, P = 6, 4, 16
OBS_DIM, ACT_DIM = 4, 2


pytestmark = pytest.mark.usefixtures("one_thread")


def _checkpoint(kind: str = "diffusion", seed: int = 0) -> Checkpoint:
    demos = synthetic_demos(episodes=4, length=20, obs_dim=OBS_DIM, action_dim=ACT_DIM)
    if kind == "diffusion":
        cfg = DiffusionConfig(obs_dim=OBS_DIM, action_dim=ACT_DIM, down_dims=(8, 16), n_groups=4)
    else:
        cfg = DiffusionConfig.state_based(OBS_DIM, ACT_DIM, down_dims=(16,), n_groups=4)
    torch.manual_seed(seed)
    model = DiffusionModel(cfg)
    norm = Normalizer.fit(demos.obs, demos.actions)
    return Checkpoint(cfg, norm, model.state_dict(), {"task": "synthetic"})


@pytest.fixture(scope="module")
def disco_ckpt() -> Checkpoint:
    return _checkpoint("diffusion")


@pytest.fixture(scope="module")
def sb_ckpt() -> Checkpoint:
    return _checkpoint("state-based")


def _inputs(frames: int, n: int = 1, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-0.5, 0.5, (frames, n, OBS_DIM)).astype(np.float32)
    user = rng.uniform(-0.9, 0.9, (frames, n, ACT_DIM)).astype(np.float32)
    return obs, user


def _run(cop: BatchCopilot, frames: int, n: int = 1, seed: int = 0) -> tuple[np.ndarray, list]:
    obs, user = _inputs(frames, n, seed)
    cop.reset(obs[0])
    acts, infos = [], []
    for f in range(frames):
        a, info = cop.step(obs[f], user[f])
        acts.append(a)
        infos.append(info)
    return np.stack(acts), infos


def _disco(ckpt: Checkpoint, **kw: object) -> BatchCopilot:
    return make_batch_copilot(CopilotConfig(kind="disco", fast=False, **kw), ckpt)


# ---------------------------------------------------------------------------------- config
def test_levels_round_gamma_k_and_rho_k_sw() -> None:
    assert diffusion_levels(0.3, 1.0, 100) == (30, 30)
    assert diffusion_levels(0.3, 0.5, 100) == (30, 15)
    assert diffusion_levels(1.0, 0.9, 100) == (100, 90)
    assert diffusion_levels(0.25, 0.5, 100) == (25, 13)  # halves round up
    assert diffusion_levels(0.0, 1.0, 100) == (0, 0)


@pytest.mark.parametrize("field", ["gamma", "rho", "beta"])
@pytest.mark.parametrize("value", [-0.1, 1.5, float("nan")])
def test_ratios_outside_unit_interval_are_rejected(field: str, value: float) -> None:
    with pytest.raises(CopilotConfigError, match=field):
        CopilotConfig(**{field: value})


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"kind": "oracle"}, "unknown copilot"),
        ({"seeding": "future"}, "seeding"),
        ({"clock": "sundial"}, "clock"),
        ({"replan_interval": 0}, "replan_interval"),
        ({"inference_delay": -1}, "inference_delay"),
    ],
)
def test_bad_settings_are_rejected(kw: dict, match: str) -> None:
    with pytest.raises(CopilotConfigError, match=match):
        CopilotConfig(**kw)


def test_paper_presets() -> None:
    for task in ("block-choice", "drawers"):
        c = CopilotConfig.preset(task)
        assert (c.kind, c.gamma, c.rho, c.beta, c.seeding) == ("disco", 0.3, 1.0, 0.3, "user")
    c = CopilotConfig.preset("intersection")
    assert (c.gamma, c.rho, c.beta) == (0.3, 0.5, 0.0)
    sb = CopilotConfig.preset("drawers", "state-based")
    assert (sb.kind, sb.gamma, sb.beta) == ("state-based", 0.3, 0.0)
    assert CopilotConfig.preset("intersection", seeding="hybrid").seeding == "hybrid"
    # real time by measurement: plans are ready the next frame and requested every frame
    assert (c.inference_delay, c.replan_interval) == (1, 1)
    paper = CopilotConfig.preset("intersection", inference_delay=None, replan_interval=None)
    assert (paper.inference_delay, paper.replan_interval) == (None, None)  # D, O of the ckpt
    with pytest.raises(CopilotConfigError, match="preset"):
        CopilotConfig.preset("chess")


def test_factory_checks_the_checkpoint_kind(disco_ckpt: Checkpoint, sb_ckpt: Checkpoint) -> None:
    with pytest.raises(CheckpointError, match="state-based"):
        make_copilot(CopilotConfig(kind="disco", fast=False), sb_ckpt)
    with pytest.raises(CheckpointError, match="diffusion"):
        make_copilot(CopilotConfig(kind="state-based", fast=False), disco_ckpt)
    with pytest.raises(CopilotConfigError, match="needs"):
        make_copilot(CopilotConfig(kind="disco"))
    assert make_copilot(CopilotConfig(kind="none")).batch.policy is None
    with pytest.raises(CopilotConfigError, match="exceeds R"):
        make_copilot(CopilotConfig(kind="disco", fast=False, inference_delay=11), disco_ckpt)


# -------------------------------------------------------------------------------- blending
def test_no_copilot_and_beta_one_execute_the_user_action(
    disco_ckpt: Checkpoint, sb_ckpt: Checkpoint
) -> None:
    _, user = _inputs(20)
    cops = [
        make_batch_copilot(CopilotConfig(kind="none")),
        _disco(disco_ckpt, beta=1.0),
        make_batch_copilot(CopilotConfig(kind="state-based", beta=1.0, fast=False), sb_ckpt),
    ]
    for cop in cops:
        acts, _ = _run(cop, 20)
        np.testing.assert_allclose(acts, user, atol=1e-6)


def test_blend_uses_the_current_user_action(disco_ckpt: Checkpoint) -> None:
    _, user = _inputs(20)
    acts, infos = _run(_disco(disco_ckpt, beta=0.3, gamma=0.5, rho=0.5), 20)
    for f, info in enumerate(infos):
        if info.plan is not None:
            expected = 0.3 * user[f] + 0.7 * info.plan[:, info.row]
            np.testing.assert_allclose(acts[f], np.clip(expected, -1, 1), atol=1e-6)
    assert sum(i.plan is not None for i in infos) == 16


# --------------------------------------------------------------------- receding horizon (virtual)
def test_virtual_clock_plays_each_plan_from_t_plus_d_by_absolute_frame(
    disco_ckpt: Checkpoint,
) -> None:
    _, infos = _run(_disco(disco_ckpt), 40)
    for f, info in enumerate(infos):
        if f < D:
            assert info.warmup and not info.stutter and info.plan is None
            continue
        plan_frame = N_OBS * ((f - D) // N_OBS)
        assert info.plan_frame == plan_frame
        assert info.row == N_OBS - 1 + (f - plan_frame)  # rows O+D-1 … 2O+D-2
        assert not info.stutter and not info.warmup
    last = infos[-1].counters
    assert last["stutters"] == 0 and last["warmup_frames"] == D
    assert last["plans_requested"] == 7 and last["frames"] == 40


def test_autonomous_with_no_delay_never_executes_the_user(disco_ckpt: Checkpoint) -> None:
    # gamma 1, rho 0, beta 0 and D = 0 is the autonomous policy the success bars are judged on:
    # with D > 0 the warm-up frames execute the pilot's action, which can tell the policy the goal.
    def run(user_seed: int, delay: int) -> np.ndarray:
        cop = _disco(disco_ckpt, gamma=1.0, rho=0.0, beta=0.0, inference_delay=delay, seed=3)
        obs, _ = _inputs(12)
        _, user = _inputs(12, seed=user_seed)
        cop.reset(obs[0])
        return np.stack([cop.step(obs[f], user[f])[0] for f in range(12)])

    # the seed noised to level K - 1 keeps sqrt(alpha_bar) of itself: ~1e-5 in the actions
    np.testing.assert_allclose(run(1, 0), run(2, 0), atol=1e-4)
    assert np.abs(run(1, 2)[:2] - run(2, 2)[:2]).max() > 0.1  # the D = 2 warm-up frames


def test_gamma_zero_replays_the_user_centric_seed(disco_ckpt: Checkpoint) -> None:
    """γ = 0: the plan is the seed, so frame f plays u at its plan's request frame."""
    _, user = _inputs(30)
    acts, infos = _run(_disco(disco_ckpt, gamma=0.0, beta=0.0), 30)
    for f, info in enumerate(infos):
        expected = user[f] if f < D else user[info.plan_frame]
        np.testing.assert_allclose(acts[f], expected, atol=1e-5)


def test_rho_one_plans_keep_the_users_past_actions(disco_ckpt: Checkpoint) -> None:
    _, user = _inputs(30)
    _, infos = _run(_disco(disco_ckpt, gamma=1.0, rho=1.0), 30)
    checked = 0
    for info in infos:
        if info.plan is None or info.row != N_OBS - 1 + D:
            continue
        t = info.plan_frame
        past = np.stack([user[max(0, t - N_OBS + 1 + j)] for j in range(N_OBS)], axis=1)
        np.testing.assert_allclose(info.plan[:, :N_OBS], past, atol=1e-5)
        assert not np.allclose(info.plan[:, N_OBS:], user[t][:, None], atol=1e-2)
        checked += 1
    assert checked == 5


def test_late_plans_are_counted_as_stutters(disco_ckpt: Checkpoint) -> None:
    # replan every 20 frames: plan@0 covers frames 4 … 10 (rows 9 … 15), plan@20 starts at 24
    _, infos = _run(_disco(disco_ckpt, replan_interval=20), 26)
    stutter = [f for f, i in enumerate(infos) if i.stutter]
    assert stutter == list(range(11, 24))
    assert infos[-1].counters["stutters"] == 13
    assert all(infos[f].plan is None for f in stutter)


# -------------------------------------------------------------------------------------- seeding
def test_user_centric_seed_repeats_the_current_action() -> None:
    past = torch.arange(N_OBS, dtype=torch.float32).reshape(1, N_OBS, 1)
    seed = user_centric_seed(past, P)
    assert seed[0, :, 0].tolist() == [0, 1, 2, 3, 4, 5] + [5] * 10


def test_hybrid_seed_aligns_the_previous_plan_by_absolute_frame() -> None:
    past = -torch.ones(1, N_OBS, 1)
    prev = torch.arange(P, dtype=torch.float32).reshape(1, P, 1)  # value = row index
    # previous plan requested at frame 0, new one at frame 6: frame 7 is row 5 + 7 = 12
    seed = hybrid_seed(past, P, prev, prev_frame=0, frame=6)
    assert seed[0, :N_OBS, 0].tolist() == [-1] * N_OBS
    assert seed[0, N_OBS:, 0].tolist() == [12, 13, 14, 15] + [15] * 6
    seed = hybrid_seed(past, P, prev, prev_frame=4, frame=6)  # a later previous plan
    assert seed[0, N_OBS:, 0].tolist() == [8, 9, 10, 11, 12, 13, 14, 15, 15, 15]
    assert torch.equal(hybrid_seed(past, P, None, 0, 6), user_centric_seed(past, P))


def test_hybrid_copilot_seeds_from_the_plan_in_use(disco_ckpt: Checkpoint) -> None:
    user_acts, _ = _run(_disco(disco_ckpt, beta=0.0, seed=3), 20)
    hyb = _disco(disco_ckpt, beta=0.0, seed=3, seeding="hybrid")
    seeds = []
    plan_at = hyb.seed_actions
    hyb.seed_actions = lambda frame: seeds.append((frame, hyb.plan_in_use)) or plan_at(frame)  # type: ignore[method-assign]
    hyb_acts, _ = _run(hyb, 20)
    # the first plan has no previous plan: identical to user-centric until plan@6 plays (frame 10)
    np.testing.assert_allclose(hyb_acts[:10], user_acts[:10], atol=1e-6)
    assert not np.allclose(hyb_acts[10:], user_acts[10:])
    assert [(f, None if p is None else p.frame) for f, p in seeds] == [
        (0, None),
        (6, 0),
        (12, 6),
        (18, 12),
    ]


# ----------------------------------------------------------------------------- state-based copilot
def test_state_based_noises_the_user_action_and_denoises_k_sw_steps(sb_ckpt: Checkpoint) -> None:
    cop = make_batch_copilot(
        CopilotConfig(kind="state-based", gamma=0.3, beta=0.0, fast=False), sb_ckpt
    )
    calls = []
    plan = cop.policy.sampler.plan

    def spy(cond: torch.Tensor, seed: torch.Tensor, **kw: object) -> torch.Tensor:
        calls.append((cond.clone(), seed.clone(), kw))
        return plan(cond, seed, **kw)

    cop.policy.sampler.plan = spy  # type: ignore[method-assign]
    obs, user = _inputs(5)
    _run(cop, 5)
    assert len(calls) == 5  # every frame
    norm = sb_ckpt.normalizer
    for f, (cond, seed, kw) in enumerate(calls):
        assert kw["k_sw"] == 30 and kw["k_ip"] == 0
        torch.testing.assert_close(seed[:, 0], norm.action.normalize(torch.from_numpy(user[f])))
        torch.testing.assert_close(cond, norm.obs.normalize(torch.from_numpy(obs[f])))


def test_state_based_gamma_zero_returns_the_user_action(sb_ckpt: Checkpoint) -> None:
    _, user = _inputs(8)
    cop = make_batch_copilot(
        CopilotConfig(kind="state-based", gamma=0.0, beta=0.0, fast=False), sb_ckpt
    )
    acts, infos = _run(cop, 8)
    np.testing.assert_allclose(acts, user, atol=1e-5)
    assert all(i.latency_ms is not None and not i.stutter for i in infos)


# ------------------------------------------------------------------------- determinism, batches
def test_same_seed_same_actions(disco_ckpt: Checkpoint, sb_ckpt: Checkpoint) -> None:
    cfg = CopilotConfig(kind="disco", gamma=0.5, rho=0.5, seed=11)  # fast (scripted) path
    a, _ = _run(make_batch_copilot(cfg, disco_ckpt), 20)
    b, _ = _run(make_batch_copilot(cfg, disco_ckpt), 20)
    c, _ = _run(make_batch_copilot(cfg.with_overrides(seed=12), disco_ckpt), 20)
    assert np.array_equal(a, b)
    assert not np.allclose(a[D:], c[D:])
    sb = CopilotConfig(kind="state-based", seed=5, fast=False)
    x, _ = _run(make_batch_copilot(sb, sb_ckpt), 10)
    y, _ = _run(make_batch_copilot(sb, sb_ckpt), 10)
    assert np.array_equal(x, y)


def test_reset_with_a_seed_replays_an_episode(disco_ckpt: Checkpoint) -> None:
    cop = _disco(disco_ckpt, gamma=0.5)
    obs, user = _inputs(12)
    runs = []
    for _ in range(2):
        cop.reset(obs[0], seed=4)
        runs.append(np.stack([cop.step(obs[f], user[f])[0] for f in range(12)]))
    assert np.array_equal(runs[0], runs[1])


def test_a_batch_plans_all_episodes_in_one_network_call_per_step(disco_ckpt: Checkpoint) -> None:
    cop = _disco(disco_ckpt, gamma=0.3)
    body = cop.policy.sampler._body
    shapes = []

    def counting(x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        shapes.append(tuple(x.shape))
        return body(x, film)

    cop.policy.sampler._body = counting
    acts, infos = _run(cop, 13, n=5)
    assert acts.shape == (13, 5, ACT_DIM)
    assert infos[-1].counters["plans_requested"] == 3
    assert shapes == [(5, P, ACT_DIM)] * (3 * 30)  # k_sw calls per plan, all 5 episodes each
    assert not np.allclose(acts[-1, 0], acts[-1, 1])


@pytest.mark.parametrize("kind", ["disco", "state-based"])
def test_finished_episodes_leave_the_batch_and_the_rest_do_not_notice(
    kind: str, disco_ckpt: Checkpoint, sb_ckpt: Checkpoint
) -> None:
    ckpt = disco_ckpt if kind == "disco" else sb_ckpt
    cfg = CopilotConfig(kind=kind, gamma=0.5, rho=0.5, seed=3)
    obs, user = _inputs(14, n=4)
    seeds = [10, 11, 12, 13]
    full = make_batch_copilot(cfg, ckpt)
    full.reset(obs[0], seeds=seeds)
    masked = make_batch_copilot(cfg, ckpt)
    masked.reset(obs[0], seeds=seeds)
    planned_rows: list[int] = []
    plan = masked.policy.sampler.plan

    def counting_plan(cond: torch.Tensor, seed: torch.Tensor, **kw: object) -> torch.Tensor:
        planned_rows.append(int(cond.shape[0]))
        return plan(cond, seed, **kw)

    masked.policy.sampler.plan = counting_plan  # type: ignore[method-assign]
    for f in range(14):
        active = np.array([True, f < 5, True, f < 9])
        a, full_info = full.step(obs[f], user[f])
        b, info = masked.step(obs[f], user[f], active=active)
        # the running episodes get exactly what they get in the full batch
        assert np.allclose(a[active], b[active], atol=1e-5), f
        # a finished one gets the user's action back and costs no network rows
        assert np.array_equal(b[~active], user[f][~active].astype(np.float64))
    planned = info.counters["plans_requested"]
    assert full_info.counters["plan_rows"] == 4 * planned  # every row, every plan
    assert info.counters["plan_rows"] < 4 * planned  # the finished ones were left out
    assert sum(planned_rows) == info.counters["plan_rows"]  # ... and the network saw only those
    assert min(planned_rows) == 2 and max(planned_rows) <= 4
    with pytest.raises(CopilotInputError, match="active"):
        masked.step(obs[0], user[0], active=np.ones(3, dtype=bool))


def test_single_episode_copilot_has_one_dimensional_arrays(disco_ckpt: Checkpoint) -> None:
    cop = make_copilot(CopilotConfig(kind="disco", fast=False), disco_ckpt)
    obs, user = _inputs(6)
    cop.reset(obs[0, 0])
    a, info = cop.step(obs[0, 0], user[0, 0])
    assert a.shape == (ACT_DIM,) and info.warmup
    with pytest.raises(CopilotInputError, match="1-D"):
        cop.step(obs[0, 0], user[0])


def test_bad_inputs_raise(disco_ckpt: Checkpoint) -> None:
    cop = _disco(disco_ckpt)
    obs, user = _inputs(2, n=2)
    with pytest.raises(CopilotInputError, match="reset"):
        cop.step(obs[0], user[0])
    cop.reset(obs[0])
    with pytest.raises(CopilotInputError, match="observations"):
        cop.step(obs[0][:, :3], user[0])
    with pytest.raises(CopilotInputError, match="N = 2"):
        cop.step(obs[0][:1], user[0][:1])
    bad = obs[0].copy()
    bad[0, 0] = np.nan
    with pytest.raises(CopilotInputError, match="NaN"):
        cop.step(bad, user[0])
    with pytest.raises(ValueError, match="shape"):
        cop.step(obs[0], user[0][:, :1])
