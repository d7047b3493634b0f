"""The noise schedule and the reverse loop: diffusers equivalence and DiSCo's indexing pitfalls."""

from __future__ import annotations

import pytest
import torch
from diffusers import DDPMScheduler

from policies.diffusion.configuration import DiffusionConfig
from policies.diffusion.modeling import DiffusionModel
from policies.sampler import PlanNoise, PlanTrace, Sampler, SamplerError
from policies.schedule import NoiseSchedule, ScheduleError

K = 100
N_OBS, P, A = 6, 16, 3


def _diffusers(prediction_type: str = "epsilon") -> DDPMScheduler:
    return DDPMScheduler(
        num_train_timesteps=K,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        prediction_type=prediction_type,
        variance_type="fixed_small",
    )


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model() -> DiffusionModel:
    torch.manual_seed(0)
    cfg = DiffusionConfig(obs_dim=5, action_dim=A, down_dims=(8, 16), n_groups=4)
    m = DiffusionModel(cfg).eval()
    with torch.no_grad():  # larger weights than the init, so ε varies visibly with x
        for p in m.parameters():
            p.mul_(2.0)
    return m


@pytest.fixture(scope="module")
def eager(model: DiffusionModel) -> Sampler:
    return Sampler(model, fast=False)


@pytest.fixture(scope="module")
def fast(model: DiffusionModel) -> Sampler:
    return Sampler(model, fast=True)


def _inputs(b: int = 2, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    cond = torch.randn(b, N_OBS * 5, generator=g)
    user = torch.rand(b, P, A, generator=g) * 1.6 - 0.8
    return cond, user


# ------------------------------------------------------------------------------------ schedule
def test_schedule_matches_diffusers_exactly() -> None:
    ours, ref = NoiseSchedule(K), _diffusers()
    assert torch.equal(ours.alphas_cumprod, ref.alphas_cumprod)
    x0, noise = torch.randn(4, P, A), torch.randn(4, P, A)
    for k in (0, 1, 29, 99):
        assert torch.equal(ours.q_sample(x0, k, noise), ref.add_noise(x0, noise, torch.tensor([k])))
    ks = torch.tensor([0, 5, 50, 99])
    assert torch.equal(ours.q_sample(x0, ks, noise), ref.add_noise(x0, noise, ks))


@pytest.mark.parametrize("k", [99, 50, 1, 0])
def test_one_reverse_step_matches_diffusers(k: int) -> None:
    ours, ref = NoiseSchedule(K), _diffusers()
    g = torch.Generator().manual_seed(k)
    x, eps = 2 * torch.randn(3, P, A, generator=g), torch.randn(3, P, A, generator=g)
    a = ours.step(eps, k, x, generator=torch.Generator().manual_seed(7))
    b = ref.step(eps, k, x, generator=torch.Generator().manual_seed(7)).prev_sample
    torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("kind", ["sample", "v_prediction"])
@pytest.mark.parametrize("k", [99, 50, 1, 0])
def test_one_reverse_step_with_other_predictions_matches_diffusers(k: int, kind: str) -> None:
    ours, ref = NoiseSchedule(K, prediction_type=kind), _diffusers(kind)
    g = torch.Generator().manual_seed(k)
    x, x0 = 2 * torch.randn(3, P, A, generator=g), 1.5 * torch.randn(3, P, A, generator=g)
    given = x0.clone()
    a = ours.step(x0, k, x, generator=torch.Generator().manual_seed(7))
    b = ref.step(x0, k, x, generator=torch.Generator().manual_seed(7)).prev_sample
    torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
    assert torch.equal(x0, given)  # the caller's output is not clipped in place
    eps_step = NoiseSchedule(K).step(x0, k, x, generator=torch.Generator().manual_seed(7))
    assert not torch.allclose(a, eps_step)  # the output is read as x0 or v, not as ε
    if kind == "v_prediction":  # the training target is diffusers' velocity
        ks = torch.full((3,), k)
        torch.testing.assert_close(ours.target(x, x0, ks), ref.get_velocity(x, x0, ks))


@pytest.mark.parametrize("k", [99, 30, 29, 0])
def test_hybrid_reads_x0_from_its_switch_level_up_and_eps_below(k: int) -> None:
    ours = NoiseSchedule(K, prediction_type="hybrid", hybrid_level=30)
    ref = _diffusers("sample" if k >= 30 else "epsilon")
    g = torch.Generator().manual_seed(k)
    x, out = 2 * torch.randn(3, P, A, generator=g), 1.5 * torch.randn(3, P, A, generator=g)
    a = ours.step(out, k, x, generator=torch.Generator().manual_seed(7))
    b = ref.step(out, k, x, generator=torch.Generator().manual_seed(7)).prev_sample
    torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
    ks = torch.tensor([k, 0, 99])
    target = ours.target(x, out, ks)  # rows at levels >= 30 regress x0, the others ε
    torch.testing.assert_close(target[0], x[0] if k >= 30 else out[0])
    torch.testing.assert_close(target[1:], torch.stack([out[1], x[2]]))


def test_schedule_rejects_bad_levels() -> None:
    s = NoiseSchedule(K)
    with pytest.raises(ScheduleError, match="outside"):
        s.q_sample(torch.zeros(1), 100, torch.zeros(1))
    with pytest.raises(ScheduleError, match="outside"):
        s.step(torch.zeros(1), -1, torch.zeros(1))
    with pytest.raises(ScheduleError, match="beta_schedule"):
        NoiseSchedule(K, beta_schedule="linear")
    with pytest.raises(ScheduleError, match="prediction_type"):
        NoiseSchedule(K, prediction_type="velocity")
    with pytest.raises(ScheduleError, match="hybrid_level"):
        NoiseSchedule(K, prediction_type="hybrid", hybrid_level=-1)


# ------------------------------------------------------------------------- diffusers equivalence
def _diffusers_by_level(schedule: NoiseSchedule) -> list[DDPMScheduler]:
    """Per level, the diffusers scheduler reading the output as ``schedule`` reads it there
    (one type throughout, or for ``hybrid`` "sample" from ``hybrid_level`` up, "epsilon" below)."""
    if schedule.prediction_type != "hybrid":
        return [_diffusers(schedule.prediction_type)] * K
    eps, x0 = _diffusers("epsilon"), _diffusers("sample")
    return [x0 if k >= schedule.hybrid_level else eps for k in range(K)]


def _diffusers_disco(
    model: DiffusionModel,
    cond: torch.Tensor,
    seed: torch.Tensor,
    k_sw: int,
    k_ip: int,
    gen_seed: int,
) -> tuple[list[torch.Tensor], PlanNoise]:
    """The reference: diffusers' DDPMScheduler around the eager network, written literally.

    Returns the trajectory and the same noise as a PlanNoise for our sampler.
    """
    refs = _diffusers_by_level(model.schedule)
    ref = refs[k_sw - 1]
    g = torch.Generator().manual_seed(gen_seed)
    forward = torch.randn(seed.shape, generator=g)
    step_gen = torch.Generator().manual_seed(gen_seed + 1)
    copy_gen = torch.Generator().manual_seed(gen_seed + 1)  # replays diffusers' draws
    steps = [torch.randn(seed.shape, generator=copy_gen) for _ in range(k_sw - 1)]
    inpaint = [torch.randn(seed.shape, generator=g) for _ in range(max(0, min(k_ip, k_sw - 1)))]
    x = ref.add_noise(seed, forward, torch.tensor([k_sw - 1]))
    traj = []
    with torch.no_grad():
        for i, t in enumerate(range(k_sw - 1, -1, -1)):
            eps = model.predict_noise(x, t, cond)
            ref = refs[t]
            x = ref.step(eps, t, x, generator=step_gen).prev_sample
            if i < k_ip:
                if t - 1 >= 0:
                    noisy = ref.add_noise(
                        seed[:, :N_OBS], inpaint[i][:, :N_OBS], torch.tensor([t - 1])
                    )
                    x[:, :N_OBS] = noisy
                else:
                    x[:, :N_OBS] = seed[:, :N_OBS]
            traj.append(x.clone())
    empty = torch.empty(0, *seed.shape)
    noise = PlanNoise(
        forward=forward,
        steps=torch.stack(steps) if steps else empty,
        inpaint=torch.stack(inpaint) if inpaint else empty,
    )
    return traj, noise


@pytest.mark.parametrize("k_sw,k_ip", [(30, 0), (30, 15), (30, 30), (100, 0), (1, 1)])
def test_sampler_reproduces_the_diffusers_trajectory(
    model: DiffusionModel, eager: Sampler, fast: Sampler, k_sw: int, k_ip: int
) -> None:
    cond, seed = _inputs()
    traj, noise = _diffusers_disco(model, cond, seed, k_sw, k_ip, gen_seed=3)
    for sampler in (eager, fast):
        trace = PlanTrace()
        out = sampler.plan(
            cond, seed, k_sw=k_sw, k_ip=k_ip, n_known=N_OBS, noise=noise, trace=trace
        )
        assert len(trace.steps) == len(traj)
        for rec, ref_x in zip(trace.steps, traj, strict=True):
            torch.testing.assert_close(rec.x_out, ref_x, rtol=1e-4, atol=1e-5)
        # the untraced path (TorchScript loop, or at batch >= 2 the channels-last engine, whose
        # sums run in another order) gives the same plan to float32 rounding over 100 steps
        again = sampler.plan(cond, seed, k_sw=k_sw, k_ip=k_ip, n_known=N_OBS, noise=noise)
        torch.testing.assert_close(again, out, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(out, traj[-1], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("kind", ["sample", "v_prediction", "hybrid"])
@pytest.mark.parametrize("k_sw,k_ip", [(30, 15), (100, 0), (45, 20)])
def test_other_predictions_reproduce_the_diffusers_trajectory(
    k_sw: int, k_ip: int, kind: str
) -> None:
    torch.manual_seed(0)
    cfg = DiffusionConfig(
        obs_dim=5, action_dim=A, down_dims=(8, 16), n_groups=4, prediction_type=kind
    )
    model = DiffusionModel(cfg).eval()
    cond, seed = _inputs(b=2)
    traj, noise = _diffusers_disco(model, cond, seed, k_sw, k_ip, gen_seed=3)
    for sampler in (Sampler(model, fast=False), Sampler(model, fast=True)):
        trace = PlanTrace()
        sampler.plan(cond, seed, k_sw=k_sw, k_ip=k_ip, n_known=N_OBS, noise=noise, trace=trace)
        for rec, ref_x in zip(trace.steps, traj, strict=True):
            torch.testing.assert_close(rec.x_out, ref_x, rtol=1e-4, atol=1e-5)
        again = sampler.plan(cond, seed, k_sw=k_sw, k_ip=k_ip, n_known=N_OBS, noise=noise)
        torch.testing.assert_close(again, traj[-1], rtol=1e-4, atol=1e-5)
        one = sampler.plan(
            cond[:1],
            seed[:1],
            k_sw=k_sw,
            k_ip=k_ip,
            n_known=N_OBS,
            noise=PlanNoise(noise.forward[:1], noise.steps[:, :1], noise.inpaint[:, :1]),
        )
        torch.testing.assert_close(one, traj[-1][:1], rtol=1e-4, atol=1e-5)  # batch 1: fused C loop


def test_pure_noise_sampling_is_diffusion_policy(model: DiffusionModel, fast: Sampler) -> None:
    cond, seed = _inputs(b=1)
    traj, noise = _diffusers_disco(model, cond, torch.zeros_like(seed), K, 0, gen_seed=5)
    # diffusers' Diffusion Policy starts from N(0, I); ours with seed=None starts from noise.forward
    ref, x = _diffusers(), noise.forward.clone()
    g = torch.Generator().manual_seed(6)
    with torch.no_grad():
        for t in range(K - 1, -1, -1):
            x = ref.step(model.predict_noise(x, t, cond), t, x, generator=g).prev_sample
    g2 = torch.Generator().manual_seed(6)
    steps = torch.stack([torch.randn(x.shape, generator=g2) for _ in range(K - 1)])
    out = fast.plan(cond, None, k_sw=K, noise=PlanNoise(noise.forward, steps, noise.inpaint))
    torch.testing.assert_close(out, x, rtol=1e-4, atol=1e-5)


def test_fast_paths_equal_the_eager_network(model: DiffusionModel, fast: Sampler) -> None:
    cond, seed = _inputs(b=3)
    levels = [29, 7, 0]
    films = fast.film(levels, cond)
    with torch.inference_mode():
        for i, k in enumerate(levels):
            kk = torch.full((3,), k)
            eager_film = model.unet.film(model.unet.condition(kk, cond))
            torch.testing.assert_close(films[i], eager_film, rtol=1e-5, atol=1e-6)
            eps_fast = fast._body(seed, films[i])
            torch.testing.assert_close(eps_fast, model.unet(seed, kk, cond), rtol=1e-5, atol=1e-5)
        # the reverse-loop level list takes the table-view path and agrees with the gather
        full = fast.film(list(range(29, -1, -1)), cond)
        torch.testing.assert_close(full[[0, 22, 29]], films, rtol=0, atol=0)


@pytest.mark.parametrize("k_sw,k_ip", [(30, 0), (30, 15), (30, 30)])
def test_scripted_loop_equals_python_loop_in_a_batch(
    eager: Sampler, fast: Sampler, k_sw: int, k_ip: int
) -> None:
    cond, seed = _inputs(b=4, seed=9)
    a = eager.plan(
        cond, seed, k_sw=k_sw, k_ip=k_ip, n_known=N_OBS, generator=torch.Generator().manual_seed(2)
    )
    b = fast.plan(
        cond, seed, k_sw=k_sw, k_ip=k_ip, n_known=N_OBS, generator=torch.Generator().manual_seed(2)
    )
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------ DiSCo pitfalls
def _trace(sampler: Sampler, k_sw: int, k_ip: int) -> tuple[PlanTrace, torch.Tensor, PlanNoise]:
    cond, seed = _inputs()
    noise = PlanNoise.draw(tuple(seed.shape), k_sw, k_ip, torch.Generator().manual_seed(4))
    trace = PlanTrace()
    out = sampler.plan(cond, seed, k_sw=k_sw, k_ip=k_ip, n_known=N_OBS, noise=noise, trace=trace)
    return trace, out, noise


def test_reverse_loop_starts_at_the_level_the_seed_was_noised_to(eager: Sampler) -> None:
    trace, _, noise = _trace(eager, 30, 0)
    _, seed = _inputs()
    # noised to level k_sw-1 = 29, and the first reverse step runs at level 29 (not 28)
    assert trace.start_level == 29
    assert trace.levels[0] == trace.start_level
    torch.testing.assert_close(
        trace.x_start, NoiseSchedule(K).q_sample(seed, 29, noise.forward), rtol=0, atol=0
    )
    torch.testing.assert_close(trace.steps[0].x_in, trace.x_start, rtol=0, atol=0)


def test_step_list_is_every_level_down_to_zero(eager: Sampler) -> None:
    for k_sw in (1, 2, 30, 100):
        trace, _, _ = _trace(eager, k_sw, 0)
        # contiguous, includes the start level and level 0, exactly k_sw steps
        assert trace.levels == list(range(k_sw - 1, -1, -1))


def test_inpainting_runs_during_the_first_rho_k_sw_steps(eager: Sampler) -> None:
    trace, _, _ = _trace(eager, 30, 15)
    inpainted = [s.inpaint_level is not None for s in trace.steps]
    assert inpainted == [True] * 15 + [False] * 15  # the first ρ·k_sw, not the last (1-ρ)·k_sw
    assert trace.inpaint_levels[:15] == list(range(28, 13, -1))  # each step's new level


def test_known_rows_are_re_noised_before_the_last_step_and_clean_after_it(eager: Sampler) -> None:
    trace, out, noise = _trace(eager, 30, 30)
    _, seed = _inputs()
    sched = NoiseSchedule(K)
    for i, rec in enumerate(trace.steps[:-1]):
        expected = sched.q_sample(seed[:, :N_OBS], rec.level - 1, noise.inpaint[i][:, :N_OBS])
        torch.testing.assert_close(rec.x_out[:, :N_OBS], expected, rtol=0, atol=0)
        assert not torch.allclose(rec.x_out[:, :N_OBS], seed[:, :N_OBS], atol=1e-3)
    assert trace.inpaint_levels[-1] == -1
    assert torch.equal(trace.steps[-1].x_out[:, :N_OBS], seed[:, :N_OBS])
    assert torch.equal(out[:, :N_OBS], seed[:, :N_OBS])


def test_rho_one_returns_the_users_past_rows_exactly(eager: Sampler, fast: Sampler) -> None:
    cond, seed = _inputs(b=3)
    for sampler in (eager, fast):
        out = sampler.plan(
            cond, seed, k_sw=100, k_ip=100, n_known=N_OBS, generator=torch.Generator()
        )
        assert torch.equal(out[:, :N_OBS], seed[:, :N_OBS])
        assert not torch.allclose(
            out[:, N_OBS:], seed[:, N_OBS:], atol=1e-2
        )  # the future was planned


def test_rho_zero_does_no_inpainting(eager: Sampler) -> None:
    trace, out, noise = _trace(eager, 30, 0)
    assert trace.inpaint_levels == [None] * 30
    cond, seed = _inputs()
    # same as a plan that knows no rows at all
    plain = eager.plan(cond, seed, k_sw=30, k_ip=0, n_known=0, noise=noise)
    assert torch.equal(out, plain)
    assert not torch.equal(out[:, :N_OBS], seed[:, :N_OBS])


def test_gamma_zero_returns_the_seed(eager: Sampler, fast: Sampler) -> None:
    cond, seed = _inputs()
    for sampler in (eager, fast):
        trace = PlanTrace()
        out = sampler.plan(cond, seed, k_sw=0, k_ip=0, n_known=N_OBS, trace=trace)
        assert torch.equal(out, seed)
        assert trace.steps == [] and trace.start_level is None


def test_same_generator_seed_same_plan(fast: Sampler) -> None:
    cond, seed = _inputs()
    a = fast.plan(
        cond, seed, k_sw=30, k_ip=30, n_known=N_OBS, generator=torch.Generator().manual_seed(1)
    )
    b = fast.plan(
        cond, seed, k_sw=30, k_ip=30, n_known=N_OBS, generator=torch.Generator().manual_seed(1)
    )
    c = fast.plan(
        cond, seed, k_sw=30, k_ip=30, n_known=N_OBS, generator=torch.Generator().manual_seed(2)
    )
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_bad_plan_arguments_raise(eager: Sampler) -> None:
    cond, seed = _inputs()
    with pytest.raises(SamplerError, match="k_ip"):
        eager.plan(cond, seed, k_sw=10, k_ip=11, n_known=N_OBS)
    with pytest.raises(SamplerError, match="k_sw"):
        eager.plan(cond, seed, k_sw=101, n_known=N_OBS)
    with pytest.raises(SamplerError, match="seed must be"):
        eager.plan(cond, seed[:, :8], k_sw=10, n_known=N_OBS)
    with pytest.raises(SamplerError, match="global_cond"):
        eager.plan(cond[:, :4], seed, k_sw=10, n_known=N_OBS)
    with pytest.raises(SamplerError, match="need a seed"):
        eager.plan(cond, None, k_sw=10, k_ip=5, n_known=N_OBS)


def test_inference_mish_equals_torchs_and_training_keeps_the_autograd_one() -> None:
    import torch.nn.functional as F

    from policies.diffusion.modeling import mish

    x = torch.cat((torch.linspace(-60.0, 60.0, 20001), torch.randn(5000) * 3))
    with torch.inference_mode():
        fast = mish(x.clone())  # the one-exp path (a large tensor)
        small = mish(x[:1000].clone())  # ATen's kernel
    assert torch.allclose(fast, F.mish(x), rtol=1e-6, atol=2e-6)
    assert torch.isfinite(fast).all() and torch.equal(small, F.mish(x[:1000]))
    y = x.clone().requires_grad_(True)
    out = mish(y)
    out.sum().backward()  # the autograd path: F.mish, not in place
    assert torch.equal(out.detach(), F.mish(x)) and y.grad is not None
