"""Training windows, the training loop, checkpoints and the CLI entry point."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from core.hashing import file_sha256
from policies.checkpoint import (
    FORMAT,
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from policies.diffusion.configuration import ConfigError, DiffusionConfig
from policies.diffusion.modeling import DiffusionModel
from policies.normalize import MinMax, Normalizer, NormalizerError
from policies.synthetic import synthetic_demos
from policies.training import (
    TrainingError,
    ema_decay,
    lr_lambda,
    train,
    train_task,
    window_indices,
)
from sim.demos import DemoFileError

OBS_DIM, ACT_DIM = 4, 2


pytestmark = pytest.mark.usefixtures("one_thread")


def _tiny(**kw: object) -> DiffusionConfig:
    base = dict(down_dims=(8, 16), n_groups=4, batch_size=32, lr=3e-3, warmup_steps=10)
    base.update(kw)
    return DiffusionConfig(obs_dim=OBS_DIM, action_dim=ACT_DIM, **base)


@pytest.fixture(scope="module")
def trained() -> Checkpoint:
    demos = synthetic_demos(episodes=6, length=24)
    return train(demos, _tiny(), steps=120, seed=0, progress=False, log_every=1)


# ----------------------------------------------------------------------------------- windows
def test_windows_pad_with_edge_frames_and_end_the_obs_at_row_o_minus_1() -> None:
    obs_idx, act_idx = window_indices(np.array([5]), n_obs_steps=2, horizon=4, pad_after=1)
    # current frames t = 0 … 3: windows start at t - 1 and run to 5 - 4 + 1 = 2
    assert act_idx.tolist() == [[0, 0, 1, 2], [0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 4]]
    assert obs_idx.tolist() == [[0, 0], [0, 1], [1, 2], [2, 3]]
    assert (obs_idx == act_idx[:, :2]).all()  # o_{t-O+1} … o_t sit over rows 0 … O-1


def test_windows_never_cross_episode_boundaries() -> None:
    ends = np.array([7, 10, 30])
    obs_idx, act_idx = window_indices(ends, n_obs_steps=6, horizon=16, pad_after=5)
    starts = np.concatenate([[0], ends[:-1]])
    for o, a in zip(obs_idx, act_idx, strict=True):
        e = int(np.searchsorted(ends, a[0], side="right"))
        assert starts[e] <= a.min() and a.max() < ends[e]
        assert starts[e] <= o.min() and o.max() < ends[e]
    assert len(obs_idx) > 0


def test_state_based_windows_are_single_frames() -> None:
    obs_idx, act_idx = window_indices(np.array([4, 9]), n_obs_steps=1, horizon=1, pad_after=0)
    assert act_idx.ravel().tolist() == list(range(9)) and (obs_idx == act_idx).all()


def test_lr_and_ema_schedules() -> None:
    assert lr_lambda(0, 10, 100) == pytest.approx(0.1)
    assert lr_lambda(9, 10, 100) == pytest.approx(1.0)
    assert lr_lambda(55, 10, 100) == pytest.approx(0.5)
    assert lr_lambda(100, 10, 100) == pytest.approx(0.0)
    cfg = _tiny()
    assert ema_decay(1, cfg) == 0.0
    decays = [ema_decay(s, cfg) for s in (2, 10, 1000, 10**9)]
    assert decays == sorted(decays) and decays[-1] == cfg.ema_max_decay
    assert ema_decay(11, cfg) == pytest.approx(1 - 11**-0.75)


# ---------------------------------------------------------------------------------- training
def test_training_lowers_the_loss(trained: Checkpoint) -> None:
    log = trained.provenance["loss_log"]
    assert [s for s, _ in log] == list(range(1, 121))
    first = np.mean([v for _, v in log[:10]])
    last = np.mean([v for _, v in log[-10:]])
    assert last < 0.6 * first, (first, last)
    assert trained.provenance["final_loss"] == log[-1][1]


def test_training_is_deterministic_given_the_seed() -> None:
    demos = synthetic_demos(episodes=2, length=16)
    a = train(demos, _tiny(), steps=3, seed=5, progress=False)
    b = train(demos, _tiny(), steps=3, seed=5, progress=False)
    c = train(demos, _tiny(), steps=3, seed=6, progress=False)
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)
    assert not all(torch.equal(a.state_dict[k], c.state_dict[k]) for k in a.state_dict)


def test_state_based_model_trains() -> None:
    demos = synthetic_demos(episodes=2, length=16)
    cfg = DiffusionConfig.state_based(OBS_DIM, ACT_DIM, down_dims=(16,), n_groups=4, batch_size=16)
    ck = train(demos, cfg, steps=3, seed=0, progress=False)
    assert ck.kind == "state-based" and ck.provenance["windows"] == 32


def test_training_rejects_mismatched_dims() -> None:
    demos = synthetic_demos(episodes=2, length=16, obs_dim=5)
    with pytest.raises(TrainingError, match="obs"):
        train(demos, _tiny(), steps=1, progress=False)
    with pytest.raises(TrainingError, match="steps"):
        train(demos, None, steps=0, progress=False)
    with pytest.raises(TrainingError, match="threads"):
        train(demos, None, steps=1, threads=0, progress=False)


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="O \\+ D"):
        DiffusionConfig(obs_dim=2, action_dim=2, horizon=12)
    with pytest.raises(ConfigError, match="divisible"):
        DiffusionConfig(obs_dim=2, action_dim=2, down_dims=(8, 16, 32), horizon=18, n_groups=4)
    with pytest.raises(ConfigError, match="n_groups"):
        DiffusionConfig(obs_dim=2, action_dim=2, down_dims=(12, 24))
    with pytest.raises(ConfigError, match="unknown config fields"):
        _tiny().with_overrides(widths=3)
    assert DiffusionConfig.from_dict(_tiny().to_dict()) == _tiny()


def test_normalizer_round_trip_and_flat_dims() -> None:
    data = np.array([[0.0, 5.0], [2.0, 5.0], [1.0, 5.0]], dtype=np.float32)
    mm = MinMax.fit(data)
    y = mm.normalize(torch.from_numpy(data))
    assert y[:, 0].tolist() == [-1.0, 1.0, 0.0] and y[:, 1].tolist() == [0.0, 0.0, 0.0]
    torch.testing.assert_close(mm.unnormalize(y), torch.from_numpy(data))
    with pytest.raises(NormalizerError, match="last dimension"):
        mm.normalize(torch.zeros(3))
    with pytest.raises(NormalizerError, match="NaN"):
        MinMax(torch.tensor([float("nan")]), torch.tensor([1.0]))


# ------------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip(trained: Checkpoint, tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "p.pt", trained)
    raw = torch.load(path, weights_only=True)  # plain tensors and containers only
    assert raw["format"] == FORMAT
    back = load_checkpoint(path, kind="diffusion", obs_dim=OBS_DIM, action_dim=ACT_DIM)
    assert back.config == trained.config
    assert back.state_dict.keys() == trained.state_dict.keys()
    assert all(torch.equal(back.state_dict[k], trained.state_dict[k]) for k in back.state_dict)
    assert back.normalizer.state_dict()["action"]["max"].tolist() == (
        trained.normalizer.state_dict()["action"]["max"].tolist()
    )
    prov = back.provenance
    assert [tuple(x) for x in prov["loss_log"]] == [
        tuple(x) for x in trained.provenance["loss_log"]
    ]
    for key in ("seed", "steps", "final_loss", "code_version", "created", "demo_arrays_sha256"):
        assert key in prov
    assert prov["libraries"]["torch"] == torch.__version__
    obs = torch.zeros(2, 6, OBS_DIM)
    a = trained.policy(fast=False).predict_action_chunk(
        obs, generator=torch.Generator().manual_seed(1)
    )
    b = back.policy(fast=True).predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_policy_select_action_runs_autonomously(trained: Checkpoint) -> None:
    policy = trained.policy(fast=False)
    calls = []
    plan = policy.sampler.plan
    policy.sampler.plan = lambda *a, **kw: calls.append(kw) or plan(*a, **kw)  # type: ignore[method-assign]
    policy.reset()
    gen = torch.Generator().manual_seed(0)
    acts = [policy.select_action(torch.zeros(3, OBS_DIM), generator=gen) for _ in range(13)]
    assert all(a.shape == (3, ACT_DIM) for a in acts)
    assert len(calls) == 3 and calls[0]["k_sw"] == 100  # a full plan every O = 6 frames
    lo, hi = trained.normalizer.action.low, trained.normalizer.action.high
    assert all(((a >= lo - 1e-5) & (a <= hi + 1e-5)).all() for a in acts)  # clipped x0 → limits


def test_default_size_checkpoint_is_small(tmp_path: Path) -> None:
    cfg = DiffusionConfig(obs_dim=30, action_dim=7)  # the default network for a Panda task
    norm = Normalizer(
        MinMax(-torch.ones(30), torch.ones(30)), MinMax(-torch.ones(7), torch.ones(7))
    )
    ck = Checkpoint(cfg, norm, DiffusionModel(cfg).state_dict(), {"loss_log": [(1, 1.0)] * 500})
    size = save_checkpoint(tmp_path / "d.pt", ck).stat().st_size
    assert size < 3 * 2**20, size


def _bad(tmp_path: Path, trained: Checkpoint, name: str) -> Path:
    path = save_checkpoint(tmp_path / "good.pt", trained)
    bad = tmp_path / name
    data = path.read_bytes()
    if name == "truncated.pt":
        bad.write_bytes(data[: len(data) // 2])
    elif name == "garbage.pt":
        bad.write_bytes(b"not a checkpoint at all")
    else:
        payload = torch.load(path, weights_only=True)
        if name == "future.pt":
            payload["format"] = "disco-policy/99"
        elif name == "reshaped.pt":
            key = next(iter(payload["state_dict"]))
            payload["state_dict"][key] = torch.zeros(3, 3, 3)
        elif name == "notdict.pt":
            payload = [1, 2, 3]
        torch.save(payload, bad)
    return bad


@pytest.mark.parametrize(
    "name,match",
    [
        ("truncated.pt", "corrupt or truncated"),
        ("garbage.pt", "corrupt or truncated"),
        ("future.pt", "format 'disco-policy/99'"),
        ("reshaped.pt", "do not fit"),
        ("notdict.pt", "not a disco policy checkpoint"),
    ],
)
def test_bad_checkpoint_files_raise_naming_the_file(
    trained: Checkpoint, tmp_path: Path, name: str, match: str
) -> None:
    bad = _bad(tmp_path, trained, name)
    with pytest.raises(CheckpointError, match=match) as err:
        load_checkpoint(bad)
    assert str(bad) in str(err.value)


def test_checkpoint_that_does_not_fit_the_task_raises(trained: Checkpoint, tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "p.pt", trained)
    with pytest.raises(CheckpointError, match="not found") as err:
        load_checkpoint(tmp_path / "missing.pt")
    assert "missing.pt" in str(err.value)
    for kw, match in [
        ({"kind": "state-based"}, "holds a 'diffusion' policy"),
        ({"obs_dim": 9}, "obs_dim 4"),
        ({"action_dim": 7}, "action_dim 2"),
        ({"task": "drawers"}, "trained for task 'synthetic'"),
    ]:
        with pytest.raises(CheckpointError, match=match) as err:
            load_checkpoint(path, **kw)
        assert str(path) in str(err.value)


# ------------------------------------------------------------------------------ entry point
def test_train_task_writes_a_checkpoint_from_a_demo_file(tmp_path: Path) -> None:
    demos_path = synthetic_demos(episodes=2, length=16, task="block-choice").save(
        tmp_path / "d.npz"
    )
    out = train_task(
        "block-choice",
        "state-based",
        demos_path,
        steps=2,
        seed=0,
        out=tmp_path / "ckpts",
        overrides={"down_dims": (16,), "n_groups": 4, "batch_size": 8},
        progress=False,
    )
    assert out == tmp_path / "ckpts" / "block-choice-state-based.pt"
    ck = load_checkpoint(out, kind="state-based", task="block-choice", obs_dim=OBS_DIM)
    assert ck.provenance["demo_sha256"] == file_sha256(demos_path)
    assert ck.provenance["steps"] == 2 and ck.config.down_dims == (16,)
    assert ck.provenance["demo_path"] == str(demos_path.resolve())
    with pytest.raises(DemoFileError, match="holds task 'block-choice'"):
        train_task("drawers", "diffusion", demos_path, 1, 0, tmp_path / "x.pt", progress=False)
    with pytest.raises(TrainingError, match="unknown policy"):
        train_task("block-choice", "gpt", demos_path, 1, 0, tmp_path / "x.pt", progress=False)


def test_min_snr_weighting_downweights_only_the_nearly_clean_levels() -> None:
    model = DiffusionModel(_tiny(loss_weighting="min-snr", min_snr_gamma=5.0))
    k = torch.arange(model.schedule.num_train_timesteps)
    w = model.loss_weights(k)
    ab = model.schedule.alphas_cumprod
    snr = ab / (1 - ab)
    torch.testing.assert_close(w, torch.clamp(snr, max=5.0) / snr)
    assert torch.all(w[snr <= 5.0] == 1.0) and torch.all(w[snr > 5.0] < 1.0)
    assert torch.all(w[1:] >= w[:-1])  # noisier levels never weigh less
    assert torch.equal(DiffusionModel(_tiny()).loss_weights(k), torch.ones(len(k)))
    with pytest.raises(ConfigError, match="loss_weighting"):
        _tiny(loss_weighting="snr")


def _loss_and_its_draws(
    model: DiffusionModel,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """compute_loss on a fixed batch, and the levels, noise and network output it drew."""
    obs, act = torch.randn(8, 6, OBS_DIM), torch.rand(8, 16, ACT_DIM) * 2 - 1
    loss = model.compute_loss(obs, act, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)  # the same draws compute_loss makes, in its order
    k = torch.randint(0, model.config.num_train_timesteps, (8,), generator=g)
    noise = torch.randn(act.shape, generator=g)
    out = model.unet(model.schedule.q_sample(act, k, noise), k, model.global_condition(obs))
    return obs, act, loss, k, noise, out


def _trains(cfg: DiffusionConfig, steps: int = 120) -> Checkpoint:
    """Train ``cfg`` on tiny synthetic demos; the logged loss must fall by 40 %."""
    demos = synthetic_demos(episodes=6, length=24)
    ck = train(demos, cfg, steps=steps, seed=0, progress=False, log_every=1)
    log = [v for _, v in ck.provenance["loss_log"]]
    assert np.mean(log[-10:]) < 0.6 * np.mean(log[:10])
    return ck


def test_min_snr_loss_is_the_weighted_per_sample_eps_mse() -> None:
    cfg = _tiny(loss_weighting="min-snr")
    model = DiffusionModel(cfg)
    obs, act, loss, k, noise, out = _loss_and_its_draws(model)
    per_sample = ((out - noise) ** 2).mean(dim=(1, 2))
    torch.testing.assert_close(loss, (model.loss_weights(k) * per_sample).mean())
    uniform = DiffusionModel(_tiny())
    uniform.load_state_dict(model.state_dict())
    u = uniform.compute_loss(obs, act, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(u, per_sample.mean())
    assert (model.loss_weights(k) < 1).any()  # these draws include nearly clean levels
    assert loss < u
    ck = _trains(cfg)
    assert ck.config.loss_weighting == "min-snr"


def test_sample_prediction_regresses_the_clean_window() -> None:
    cfg = _tiny(prediction_type="sample")
    model = DiffusionModel(cfg)
    obs, act, loss, k, noise, out = _loss_and_its_draws(model)
    torch.testing.assert_close(loss, ((out - act) ** 2).mean())
    assert not torch.allclose(loss, ((out - noise) ** 2).mean())
    # min-SNR for x0-prediction weighs the x0-MSE by min(SNR, γ): the same weighting as
    # min(SNR, γ) / SNR on the ε-MSE, since the x0-MSE is the ε-MSE over SNR
    snr_model = DiffusionModel(_tiny(prediction_type="sample", loss_weighting="min-snr"))
    levels = torch.arange(cfg.num_train_timesteps)
    ab = snr_model.schedule.alphas_cumprod
    snr = ab / (1 - ab)
    torch.testing.assert_close(snr_model.loss_weights(levels), snr.clamp(max=5.0))
    eps_weights = DiffusionModel(_tiny(loss_weighting="min-snr")).loss_weights(levels)
    torch.testing.assert_close(snr_model.loss_weights(levels) / snr, eps_weights)
    v_model = DiffusionModel(_tiny(prediction_type="v_prediction", loss_weighting="min-snr"))
    torch.testing.assert_close(v_model.loss_weights(levels), snr.clamp(max=5.0) / (snr + 1))
    ck = _trains(cfg)
    assert ck.config.prediction_type == "sample"
    with pytest.raises(ConfigError, match="prediction_type must be one of"):
        _tiny(prediction_type="velocity")


def test_v_prediction_targets_the_velocity() -> None:
    cfg = _tiny(prediction_type="v_prediction")
    model = DiffusionModel(cfg)
    obs, act, loss, k, noise, out = _loss_and_its_draws(model)
    a = model.schedule.sqrt_alphas_cumprod[k].view(-1, 1, 1)
    s = model.schedule.sqrt_one_minus_alphas_cumprod[k].view(-1, 1, 1)
    torch.testing.assert_close(loss, ((out - (a * noise - s * act)) ** 2).mean())


def test_hybrid_prediction_targets_x0_at_the_high_levels_and_eps_below() -> None:
    cfg = _tiny(prediction_type="hybrid", hybrid_level=40)
    model = DiffusionModel(cfg)
    obs, act, loss, k, noise, out = _loss_and_its_draws(model)
    high = (k >= 40).view(-1, 1, 1)
    assert high.any() and (~high).any()  # these draws fall on both sides of the switch
    torch.testing.assert_close(loss, ((out - torch.where(high, act, noise)) ** 2).mean())
    # min-SNR weighs each level as its own prediction type would
    levels = torch.arange(cfg.num_train_timesteps)
    hybrid = DiffusionModel(
        _tiny(prediction_type="hybrid", hybrid_level=40, loss_weighting="min-snr")
    )
    eps_w = DiffusionModel(_tiny(loss_weighting="min-snr")).loss_weights(levels)
    x0_w = DiffusionModel(_tiny(prediction_type="sample", loss_weighting="min-snr")).loss_weights(
        levels
    )
    torch.testing.assert_close(hybrid.loss_weights(levels), torch.cat([eps_w[:40], x0_w[40:]]))
    ck = _trains(cfg, steps=300)  # the two targets' losses differ in scale: a noisier log
    assert (ck.config.prediction_type, ck.config.hybrid_level) == ("hybrid", 40)
    with pytest.raises(ConfigError, match="hybrid_level must be in 0"):
        _tiny(prediction_type="hybrid", hybrid_level=101)


def test_configs_saved_before_the_training_options_load_with_the_old_behaviour() -> None:
    old = _tiny().to_dict()
    for key in ("loss_weighting", "min_snr_gamma", "positional_channels"):
        old.pop(key)
    cfg = DiffusionConfig.from_dict(old)
    assert (cfg.loss_weighting, cfg.positional_channels) == ("uniform", 0)
    body = DiffusionModel(cfg).unet.body
    assert body.down[0][0].block1.conv.in_channels == ACT_DIM
    with pytest.raises(ConfigError, match="positional_channels"):
        _tiny(positional_channels=3)


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"kernel_size": "abc"}, "kernel_size must be int"),
        ({"positional_channels": 2.5}, "positional_channels must be int"),
        ({"min_snr_gamma": "5"}, "min_snr_gamma must be int or float"),
        ({"clip_sample": 1}, "clip_sample must be bool"),
        ({"n_groups": True}, "n_groups must be int"),
        ({"pad_after": "x"}, "pad_after must be int or None"),
        ({"down_dims": ("a", "b")}, "down_dims"),
    ],
)
def test_wrongly_typed_config_values_are_config_errors(override: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        _tiny(**override)
    assert _tiny(lr=1, pad_after=2).lr == 1  # an int where a float is expected is fine


def _recipe() -> dict[str, dict[str, str]]:
    """The ``declare -A NAME=([task]=value ...)`` tables scripts/make_checkpoints.sh evaluates
    (:func:`sim.tasks.recipe_shell`, the recipe's one home)."""
    import re

    from sim.tasks import recipe_shell

    script = (Path(__file__).parents[1] / "scripts" / "make_checkpoints.sh").read_text()
    assert "recipe_shell()" in script and 'eval "$recipe"' in script
    text = recipe_shell()
    tables = {}
    for name, body in re.findall(r"^declare -A (\w+)=\((.*)\)$", text, re.M):
        tables[name] = dict(re.findall(r'\[([\w-]+)\]="?([^"\s\]]*)"?', body))
    tables["STATE_STEPS"] = {"all": re.search(r"STATE_STEPS=\$\{STATE_STEPS:-(\d+)\}", text)[1]}
    return tables


@pytest.mark.parametrize("task", ["intersection", "block-choice", "drawers"])
def test_shipped_checkpoints_were_made_by_the_committed_recipe(task: str) -> None:
    # A recipe change in make_checkpoints.sh without retrained checkpoints (or the reverse)
    # would leave docs/copilots.md's "made by scripts/make_checkpoints.sh" untrue.
    from policies.checkpoint import default_checkpoint_path

    recipe = _recipe()
    want_type = dict(s.split("=") for s in [recipe["DIFFUSION_SET"][task]] if s)
    for kind, steps in (
        ("diffusion", recipe["DIFFUSION_STEPS"][task]),
        ("state-based", recipe["STATE_STEPS"]["all"]),
    ):
        ck = load_checkpoint(default_checkpoint_path(task, kind), kind=kind, task=task)
        prov = ck.provenance
        assert (prov["task"], prov["seed"], prov["steps"]) == (task, 0, int(steps))
        assert prov["demo_episodes"] == int(recipe["EPISODES"][task])
        own = want_type if kind == "diffusion" else {}
        assert ck.config.prediction_type == own.get("prediction_type", "epsilon")


@pytest.mark.parametrize("task", ["block-choice", "drawers"])
def test_shipped_epsilon_alternatives_were_made_by_the_committed_recipe(task: str) -> None:
    from policies.checkpoint import SHIPPED_DIR

    recipe = _recipe()
    path = SHIPPED_DIR / "epsilon" / f"{task}-diffusion.pt"
    ck = load_checkpoint(path, kind="diffusion", task=task)
    prov = ck.provenance
    assert (prov["seed"], prov["steps"]) == (0, int(recipe["EPSILON_STEPS"][task]))
    assert prov["demo_episodes"] == int(recipe["EPSILON_EPISODES"][task])
    assert ck.config.prediction_type == "epsilon"
