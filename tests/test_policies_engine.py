"""The inference engines: fused C kernels, the channels-last U-Net body (batched plans) and the
fused C reverse loop (live, batch-1 plans).

Exactness is what matters: each must compute the network's function (GroupNorm → Mish →
FiLM / + residual, the U-Net's wiring) to float32 rounding, on every shape the configs allow,
and the sampler must give the same plans with and without them.
"""

from __future__ import annotations

import ctypes
import math
import os
import platform
import subprocess
import sys
import threading

import pytest
import torch
import torch.nn.functional as F

from core import cbuild
from policies.diffusion import engine as E
from policies.diffusion.configuration import DiffusionConfig
from policies.diffusion.loop import FusedReverseLoop
from policies.diffusion.modeling import DiffusionModel
from policies.sampler import PlanNoise, Sampler

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def lib() -> ctypes.CDLL:
    lib = E.load_kernels()
    if lib is None:
        if os.environ.get("CI"):
            pytest.fail(f"the fused kernels must build under CI: {E.kernel_status()}")
        pytest.skip(E.kernel_status())
    return lib


@pytest.fixture(scope="module", params=["native", "portable"])
def kernels(request: pytest.FixtureRequest, lib: ctypes.CDLL) -> ctypes.CDLL:
    """The kernels as this machine builds them, and built with ``DISCO_FUSED_KERNELS=portable``
    (the plain C path, which CPUs without AVX-512 take): both must compute the same."""
    if request.param == "native":
        return lib
    old = os.environ.get("DISCO_FUSED_KERNELS")
    os.environ["DISCO_FUSED_KERNELS"] = "portable"
    E._reset_for_tests()
    try:
        portable = E.load_kernels()
        assert portable is not None, E.kernel_status()
        assert "portable path" in E.kernel_status()
    finally:
        if old is None:
            del os.environ["DISCO_FUSED_KERNELS"]
        else:
            os.environ["DISCO_FUSED_KERNELS"] = old
        E._reset_for_tests()
    assert portable.disco_kernel_path() == b"portable"
    return portable


def test_the_native_build_takes_the_avx512_path_where_the_cpu_has_it(lib: ctypes.CDLL) -> None:
    has = " avx512f " in f" {cbuild.cpu_flags()} " and E._mode() == "native"
    assert lib.disco_kernel_path() == (b"avx512" if has else b"portable")


def test_an_unknown_kernel_mode_is_refused_with_its_name(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("DISCO_FUSED_KERNELS", "portabel")
    E._reset_for_tests()
    try:
        assert E.load_kernels() is None
        assert "DISCO_FUSED_KERNELS='portabel'" in E.kernel_status()
    finally:
        monkeypatch.delenv("DISCO_FUSED_KERNELS")
        E._reset_for_tests()


def _kernel(
    lib: ctypes.CDLL,
    x: torch.Tensor,
    groups: int,
    gamma: torch.Tensor,
    beta: torch.Tensor,
    film: torch.Tensor | None = None,
    res: torch.Tensor | None = None,
) -> torch.Tensor:
    """Run the kernel on (B, L, C) ``x`` out of place; ``film`` (B, 2C) is (scale, shift)."""
    b, length, c = x.shape
    y = torch.empty_like(x)
    base = None if film is None else film.data_ptr()
    rc = lib.disco_group_norm_mish(
        y.data_ptr(),
        x.data_ptr(),
        b,
        length,
        c,
        groups,
        1e-5,
        gamma.data_ptr(),
        beta.data_ptr(),
        base,
        None if base is None else base + 4 * c,
        0 if film is None else film.shape[1],
        None if res is None else res.data_ptr(),
    )
    assert rc == 0
    return y


def _reference(x, groups, gamma, beta, film=None, res=None) -> torch.Tensor:
    c = x.shape[2]
    h = F.mish(F.group_norm(x.transpose(1, 2).double(), groups, gamma.double(), beta.double()))
    if film is not None:
        h = h * film[:, :c, None].double() + film[:, c:, None].double()
    h = h.transpose(1, 2)
    return (h if res is None else h + res.double()).float()


@pytest.mark.parametrize(
    "b,length,c,groups",
    [
        (7, 16, 32, 8),
        (5, 8, 64, 8),
        (3, 8, 128, 8),
        (2, 4, 256, 8),
        (4, 5, 24, 4),
        (3, 6, 48, 6),
        (2, 1, 16, 8),
        (1, 3, 6, 3),
    ],
)
@pytest.mark.parametrize("mode", ["plain", "film", "res", "film+res"])
def test_kernel_equals_group_norm_mish_film_residual(
    kernels: ctypes.CDLL, b: int, length: int, c: int, groups: int, mode: str
) -> None:
    g = torch.Generator().manual_seed(b * 100 + c)
    x = torch.randn(b, length, c, generator=g) * 3 + 1
    gamma, beta = torch.randn(c, generator=g), torch.randn(c, generator=g)
    film = torch.randn(b, 2 * c, generator=g) if "film" in mode else None
    res = torch.randn(b, length, c, generator=g) if "res" in mode else None
    got = _kernel(kernels, x, groups, gamma, beta, film, res)
    torch.testing.assert_close(
        got, _reference(x, groups, gamma, beta, film, res), atol=2e-5, rtol=1e-5
    )


def test_kernel_statistics_survive_a_large_channel_mean(kernels: ctypes.CDLL) -> None:
    """Values far from zero (mean 1000, spread 0.01): a float32 E[x²] - E[x]² would give a
    variance of pure rounding noise (or a negative one). The kernel must do at least as well as
    torch's own float32 GroupNorm against a float64 reference."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 8, 32, generator=g) * 0.01 + 1000.0
    gamma, beta = torch.ones(32), torch.zeros(32)
    want = _reference(x, 8, gamma, beta)
    torch_err = (
        (_reference(x, 8, gamma, beta) - F.mish(F.group_norm(x.transpose(1, 2), 8)).transpose(1, 2))
        .abs()
        .max()
    )
    err = (_kernel(kernels, x, 8, gamma, beta) - want).abs().max()
    assert torch.isfinite(err) and err <= torch_err + 1e-4, (err, torch_err)


@pytest.mark.parametrize("case", ["channels apart", "first row apart", "huge"])
def test_kernel_statistics_of_uneven_groups(kernels: ctypes.CDLL, case: str) -> None:
    """Group statistics where the kernel's shift (the first row) is a poor guess of the mean:
    channel means far apart within a group, a first row far from the rest, values near 1e18
    (their squares overflow float32). Same bound as torch's own GroupNorm where it is finite."""
    g = torch.Generator().manual_seed(5)
    x = torch.randn(4, 16, 32, generator=g)
    if case == "channels apart":
        x = x + torch.tensor([1e4, -1e4] * 16)
    elif case == "first row apart":
        x[:, 0] += 100.0
    else:
        x = (x * 0.1 + 1.0) * torch.tensor([3e18, -3e18] * 16)
    gamma, beta = torch.ones(32), torch.zeros(32)
    want = _reference(x, 8, gamma, beta)
    got = _kernel(kernels, x, 8, gamma, beta)
    assert torch.isfinite(got).all()
    theirs = F.mish(F.group_norm(x.transpose(1, 2), 8)).transpose(1, 2)
    torch_err = (theirs - want).abs().max()
    bound = torch_err if torch.isfinite(torch_err) else torch.tensor(0.0)
    assert (got - want).abs().max() <= bound + 1e-4, (case, (got - want).abs().max(), torch_err)


def test_kernel_in_place_and_refusals(kernels: ctypes.CDLL) -> None:
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 8, 16, generator=g)
    gamma, beta = torch.randn(16, generator=g), torch.randn(16, generator=g)
    want = _reference(x, 4, gamma, beta)
    fn = kernels.disco_group_norm_mish
    args = (3, 8, 16, 4, 1e-5, gamma.data_ptr(), beta.data_ptr(), None, None, 0, None)
    assert fn(x.data_ptr(), x.data_ptr(), *args) == 0
    torch.testing.assert_close(x, want, atol=2e-5, rtol=1e-5)
    bad_groups = (3, 8, 16, 5, 1e-5, gamma.data_ptr(), beta.data_ptr(), None, None, 0, None)
    assert fn(x.data_ptr(), x.data_ptr(), *bad_groups) == -1  # 16 channels in 5 groups
    half_film = (3, 8, 16, 4, 1e-5, gamma.data_ptr(), beta.data_ptr(), x.data_ptr(), None, 0, None)
    assert fn(x.data_ptr(), x.data_ptr(), *half_film) == -1  # a scale without a shift


def test_exp_and_mish_accuracy(kernels: ctypes.CDLL) -> None:
    xs = [i / 64.0 for i in range(-87 * 64, 20 * 64 + 1, 7)]
    worst = max(abs(kernels.disco_exp(v) / torch.tensor(v).double().exp().item() - 1) for v in xs)
    assert worst < 1e-6
    wide = [-1e4, -200.0, -87.5, -30.0, -1e-3, 0.0, 1e-3, 19.9, 20.5, 88.0, 1e4, *xs[::50]]
    for v in wide:
        got = kernels.disco_mish(v)
        want = F.mish(torch.tensor(v, dtype=torch.float64)).item()
        assert abs(got - want) <= 1e-6 * max(1.0, abs(want)), (v, got, want)
    # the vector path the kernel takes for rows of 16 channels (AVX-512 builds), same bound
    x = torch.tensor(wide + xs, dtype=torch.float32)
    x = torch.cat((x, x.new_zeros(-len(x) % 16)))
    y = torch.empty_like(x)
    kernels.disco_mish_array(y.data_ptr(), x.data_ptr(), len(x))
    want = F.mish(x.double())
    err = ((y.double() - want).abs() / want.abs().clamp(min=1.0)).max().item()
    assert err <= 1e-6, err
    # relative accuracy where Mish is small (x - 2x / (n + 2) would cancel there), and values
    # whose products overflow, by both paths
    neg = torch.linspace(-20.0, -1.0, 16 * 40)
    huge = torch.tensor([1e30, 2e38, 3.4e38, float("inf"), -1e30, -2e38, -3.4e38] + [0.0] * 9)
    for v in (neg, huge):
        out = torch.empty_like(v)
        kernels.disco_mish_array(out.data_ptr(), v.data_ptr(), len(v))
        scalar = torch.tensor([kernels.disco_mish(float(t)) for t in v])
        ref = torch.where(v < -100, torch.zeros_like(v).double(), F.mish(v.double()))
        for got in (out, scalar):
            if v is neg:
                rel = ((got.double() - ref).abs() / ref.abs()).max().item()
                assert rel <= 2e-6, rel
            else:
                torch.testing.assert_close(got[:3], v[:3], rtol=1e-6, atol=0)  # Mish(x) = x
                assert got[3] == float("inf"), got[3]
                assert (got[4:7].abs() < 1e-30).all(), got[4:7]  # and ~0 for very negative x


def test_loading_the_kernels_keeps_denormals(lib: ctypes.CDLL) -> None:
    """Linking with -ffast-math would set flush-to-zero for the whole process."""
    tiny = torch.tensor(1e-40, dtype=torch.float32)
    assert (tiny * 1.0).item() > 0.0


def _model(**kw: object) -> DiffusionModel:
    torch.manual_seed(3)
    cfg = DiffusionConfig(**{"obs_dim": 5, "action_dim": 3, **kw})
    model = DiffusionModel(cfg).eval()
    with torch.no_grad():  # GroupNorm's affine away from (1, 0), larger weights overall
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return model


NETWORKS = {
    "default": {},
    "three levels, kernel 3": {"down_dims": (8, 16, 32), "kernel_size": 3, "n_groups": 4},
    "arm-sized": {"action_dim": 7, "down_dims": (32, 64)},
    "short horizon": {"horizon": 8, "n_obs_steps": 2, "down_dims": (8, 16)},
}


@pytest.mark.parametrize("name", sorted(NETWORKS))
@pytest.mark.parametrize("batch", [1, 5])
def test_engine_equals_the_unet_body(lib: ctypes.CDLL, name: str, batch: int) -> None:
    model = _model(**NETWORKS[name])
    cfg, body = model.config, model.unet.body
    engine = E.ChannelsLastBody(body, lib)
    g = torch.Generator().manual_seed(batch)
    x = torch.randn(batch, cfg.horizon, cfg.action_dim, generator=g)
    film = torch.randn(batch, model.unet.film_dim, 1, generator=g)
    with torch.inference_mode():
        want = body(x, film)
        got = engine(x, film)
    assert got.shape == want.shape and got.is_contiguous()
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_sampler_plans_the_same_with_and_without_the_engine(lib: ctypes.CDLL) -> None:
    model = _model(down_dims=(8, 16), n_groups=4)
    cfg = model.config
    with_engine = Sampler(model, fast=True)
    assert with_engine._engine is None  # not built before a batched plan asks for it
    assert with_engine.batched_engine() is not None
    without = Sampler(model, fast=True)
    without._engine_tried = True  # never build it: the frozen TorchScript loop
    g = torch.Generator().manual_seed(0)
    b = 6
    cond = torch.randn(b, cfg.global_cond_dim, generator=g)
    seed = torch.rand(b, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1
    for k_sw, k_ip in [(30, 15), (100, 0), (1, 1)]:
        noise = PlanNoise.draw(seed.shape, k_sw, k_ip, g)
        kw = {"k_sw": k_sw, "k_ip": k_ip, "n_known": cfg.n_obs_steps, "noise": noise}
        torch.testing.assert_close(
            with_engine.plan(cond, seed, **kw), without.plan(cond, seed, **kw), atol=1e-5, rtol=1e-4
        )


def test_without_a_compiler_the_sampler_falls_back(
    monkeypatch: pytest.MonkeyPatch, tmp_path: object
) -> None:
    monkeypatch.setenv("DISCO_KERNEL_CACHE", str(tmp_path))
    model = _model(down_dims=(8, 16), n_groups=4)
    cfg = model.config
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(3, cfg.global_cond_dim, generator=g)
    for env, why in [
        ({"CC": "false"}, "failed"),  # a compiler that fails
        ({"CC": "/nonexistent/cc"}, "not an executable"),
        ({"DISCO_FUSED_KERNELS": "0"}, "disabled"),
    ]:
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        E._reset_for_tests()
        try:
            assert E.load_kernels() is None
            assert why in E.kernel_status() and "TorchScript only" in E.kernel_status()
            sampler = Sampler(model, fast=True)
            assert sampler.batched_engine() is None and sampler.live_loop() is None
            assert sampler.plan(cond, None, k_sw=5, generator=g).shape == (3, cfg.horizon, 3)
            assert sampler.plan(cond[:1], None, k_sw=5, generator=g).shape == (1, cfg.horizon, 3)
        finally:
            for k in env:
                monkeypatch.delenv(k)
            E._reset_for_tests()
    assert E.load_kernels() is not None or not os.environ.get("CI")


def test_engine_refuses_layers_it_does_not_run(lib: ctypes.CDLL) -> None:
    model = _model(down_dims=(8, 16), n_groups=4)
    body = model.unet.body
    body.down[0][2].padding_mode = "reflect"  # a reflect-padded downsampling convolution
    with pytest.raises(E.EngineError, match="unsupported"):
        E.ChannelsLastBody(body, lib)
    # ... and the sampler then plans on the TorchScript path, from its first batched plan on
    sampler = Sampler(model, fast=True)
    assert sampler.batched_engine() is None
    assert "TorchScript only for this network" in E.kernel_status()
    E._reset_for_tests()
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(3, model.config.global_cond_dim, generator=g)
    assert Sampler(model, fast=True).plan(cond, None, k_sw=3, generator=g).shape[0] == 3


def _small_engine(
    lib: ctypes.CDLL, batch: int, seed: int
) -> tuple[DiffusionModel, E.ChannelsLastBody, torch.Tensor, torch.Generator]:
    """A small network, its engine, a batch of samples and the generator that drew them."""
    model = _model(down_dims=(8, 16), n_groups=4)
    engine = E.ChannelsLastBody(model.unet.body, lib)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, model.config.horizon, model.config.action_dim, generator=g)
    return model, engine, x, g


def test_engine_is_a_snapshot_of_the_weights(lib: ctypes.CDLL) -> None:
    """Every weight is copied (a 1x1 kernel's channels-last view would alias the model's)."""
    model, engine, x, g = _small_engine(lib, batch=3, seed=2)
    body = model.unet.body
    film = torch.randn(3, model.unet.film_dim, generator=g)
    with torch.inference_mode():
        before = engine(x, film)
    with torch.no_grad():
        for p in body.parameters():
            p.add_(1.0)
    with torch.inference_mode():
        torch.testing.assert_close(engine(x, film), before, atol=0, rtol=0)


def test_engine_film_shapes(lib: ctypes.CDLL) -> None:
    model, engine, x, g = _small_engine(lib, batch=4, seed=4)
    body = model.unet.body
    one = torch.randn(1, model.unet.film_dim, 1, generator=g)  # broadcast over the batch
    with torch.inference_mode():
        torch.testing.assert_close(engine(x, one), body(x, one), atol=1e-5, rtol=1e-5)
        with pytest.raises(E.EngineError, match="FiLM must be"):
            engine(x, torch.randn(4, model.unet.film_dim - 2))
        with pytest.raises(E.EngineError, match="FiLM must be"):
            engine(x, torch.randn(3, model.unet.film_dim))


def test_an_unwritable_cache_falls_back_to_a_temp_dir(
    monkeypatch: pytest.MonkeyPatch, tmp_path: object
) -> None:
    blocker = tmp_path / "file"  # a cache "directory" below a regular file cannot be created
    blocker.write_text("x")
    monkeypatch.setenv("DISCO_KERNEL_CACHE", str(blocker / "kernels"))
    E._reset_for_tests()
    try:
        lib = E.load_kernels()
        if lib is None and not os.environ.get("CI"):
            pytest.skip(E.kernel_status())
        assert lib is not None, E.kernel_status()
        assert "disco-study-kernels-" in E.kernel_status()
    finally:
        E._reset_for_tests()


def test_a_damaged_cached_library_is_rebuilt(
    monkeypatch: pytest.MonkeyPatch, tmp_path: object
) -> None:
    """A cached library that does not load (a full disk, say) is built again, not trusted."""
    monkeypatch.setenv("DISCO_KERNEL_CACHE", str(tmp_path))
    E._reset_for_tests()
    try:
        if E.load_kernels() is None and not os.environ.get("CI"):
            pytest.skip(E.kernel_status())
        (built,) = list(tmp_path.glob("disco_kernels_*.so"))
        junk = tmp_path / "junk"
        junk.write_bytes(b"not a shared library")
        os.replace(junk, built)  # a new file: this process keeps its mapping of the old one
        # dlopen would hand this process its loaded copy again, so load in a fresh one
        code = "from policies.diffusion.engine import kernel_status; print(kernel_status())"
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
        ).stdout
        assert out.startswith("fused C kernels"), out
        assert built.stat().st_size > 1000
    finally:
        E._reset_for_tests()


_FAULTS_SCRIPT = """
import resource, torch
from policies.diffusion import engine as E
from policies.diffusion.configuration import DiffusionConfig
from policies.diffusion.modeling import DiffusionModel
torch.set_num_threads(1)
torch.manual_seed(0)
model = DiffusionModel(DiffusionConfig(obs_dim=5, action_dim=3, down_dims=(32, 64))).eval()
engine = E.ChannelsLastBody(model.unet.body, E.load_kernels())  # not create(): glibc as is
x = torch.randn(400, model.config.horizon, 3)
film = torch.randn(400, model.unet.film_dim)
def faults():  # per forward, the fewest of three rounds (a loaded machine adds stray faults)
    rounds = []
    with torch.inference_mode():
        engine(x, film)
        for _ in range(3):
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(3):
                engine(x, film)
            rounds.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) // 3)
    return min(rounds)
default = faults()
assert E.keep_freed_memory(), E.kernel_status()
print(default, faults())
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the allocator tuning is glibc's")
def test_a_batched_engine_does_not_fault_its_activations_in_again(lib: ctypes.CDLL) -> None:
    """After keep_freed_memory (which create() calls), repeated batched forwards reuse freed
    memory instead of faulting fresh pages in for every activation (fresh process: the
    setting is process-wide)."""
    out = subprocess.run(
        [sys.executable, "-c", _FAULTS_SCRIPT],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout
    default, tuned = (int(v) for v in out.split())
    assert default >= 100, f"this setup no longer shows the page faults it guards against: {out}"
    assert tuned * 10 <= default, (default, tuned)
    E._reset_for_tests()  # create() must apply it (not an earlier test of this process)
    try:
        model = _model(down_dims=(8, 16), n_groups=4)
        assert E.ChannelsLastBody.create(model.unet.body) is not None
        assert "glibc keeps freed memory" in E.kernel_status()
    finally:
        E._reset_for_tests()


def test_positional_channels_run_the_same_on_the_engine_and_torchscript(lib: ctypes.CDLL) -> None:
    model = _model(down_dims=(8, 16), n_groups=4, positional_channels=4)
    body = model.unet.body
    rows = torch.arange(16) / 15.0
    want_pos = torch.stack(
        [torch.sin(math.pi * rows), torch.sin(2 * math.pi * rows)]
        + [torch.cos(math.pi * rows), torch.cos(2 * math.pi * rows)]
    )
    torch.testing.assert_close(body.positions, want_pos)
    assert body.down[0][0].block1.conv.in_channels == 3 + 4
    g = torch.Generator().manual_seed(1)
    x = torch.randn(5, 16, 3, generator=g)
    film = torch.randn(5, model.unet.film_dim, 1, generator=g)
    with torch.no_grad():
        want = body(x, film)
        # the rows' encodings matter: the same sample gives a different ε without them
        plain = body.positions.clone()
        body.positions.zero_()
        assert not torch.allclose(body(x, film), want, atol=1e-3)
        body.positions.copy_(plain)
    engine = E.ChannelsLastBody.create(body)
    assert engine is not None
    torch.testing.assert_close(engine(x, film), want, atol=1e-5, rtol=1e-5)
    frozen = torch.jit.freeze(torch.jit.script(body))
    torch.testing.assert_close(frozen(x, film), want, atol=1e-6, rtol=1e-6)
    with pytest.raises(E.EngineError, match="rows"):
        engine(torch.randn(5, 8, 3), film)


# ------------------------------------------------------------------ the fused (batch-1) loop
LOOP_NETWORKS = {
    **NETWORKS,
    "positional channels": {"down_dims": (8, 16), "n_groups": 4, "positional_channels": 4},
    # 24 = one vector + 8 leftover channels, 48 = three vectors: the kernel's uneven paths
    "uneven widths": {"down_dims": (24, 48), "n_groups": 4},
    "wide": {"action_dim": 7, "down_dims": (64, 128)},  # 64-channel tiles, several of them
}


def _fused(model: DiffusionModel, lib: ctypes.CDLL) -> FusedReverseLoop:
    cfg = model.config
    return FusedReverseLoop(model.unet.body, cfg.horizon, cfg.action_dim, lib)


@pytest.mark.parametrize("name", [*sorted(LOOP_NETWORKS), "state-based"])
def test_fused_forward_equals_the_unet_body(kernels: ctypes.CDLL, name: str) -> None:
    if name == "state-based":  # O = P = 1, 1x1 convolutions, one level of 128 channels
        torch.manual_seed(3)
        model = DiffusionModel(DiffusionConfig.state_based(obs_dim=5, action_dim=7)).eval()
    else:
        model = _model(**LOOP_NETWORKS[name])
    cfg, body = model.config, model.unet.body
    fused = _fused(model, kernels)
    g = torch.Generator().manual_seed(7)
    for _ in range(3):
        x = torch.randn(1, cfg.horizon, cfg.action_dim, generator=g)
        film = torch.randn(1, model.unet.film_dim, 1, generator=g)
        with torch.inference_mode():
            want = body(x, film)
        got = fused.forward(x, film)
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def _scripted(model: DiffusionModel) -> Sampler:
    sampler = Sampler(model, fast=True)
    sampler._fused_tried = True  # never build it: the frozen TorchScript loop at batch 1
    sampler._fused = None
    return sampler


@pytest.mark.parametrize("kind", ["epsilon", "sample", "v_prediction", "hybrid", "no clip"])
def test_fused_loop_plans_the_same_as_the_scripted_loop(lib: ctypes.CDLL, kind: str) -> None:
    extra = {"clip_sample": False} if kind == "no clip" else {"prediction_type": kind}
    model = _model(down_dims=(16, 32), n_groups=4, **extra)
    cfg = model.config
    fused, scripted = Sampler(model, fast=True), _scripted(model)
    assert fused.live_loop() is not None and scripted.live_loop() is None
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(1, cfg.global_cond_dim, generator=g)
    seed = torch.rand(1, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1
    for k_sw, k_ip in [(30, 15), (30, 30), (100, 0), (100, 100), (2, 1), (1, 1), (1, 0)]:
        noise = PlanNoise.draw(seed.shape, k_sw, k_ip, g)
        kw = {"k_sw": k_sw, "k_ip": k_ip, "n_known": cfg.n_obs_steps, "noise": noise}
        got, want = fused.plan(cond, seed, **kw), scripted.plan(cond, seed, **kw)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
        if k_ip == k_sw:  # ρ = 1: the user's past rows come back bit for bit
            assert torch.equal(got[:, : cfg.n_obs_steps], seed[:, : cfg.n_obs_steps])
    noise = PlanNoise.draw(seed.shape, 100, 0, g)  # Diffusion Policy: from pure noise
    torch.testing.assert_close(
        fused.plan(cond, None, k_sw=100, noise=noise),
        scripted.plan(cond, None, k_sw=100, noise=noise),
        atol=1e-5,
        rtol=1e-4,
    )


def test_live_plans_take_the_fused_loop_and_batches_do_not(
    lib: ctypes.CDLL, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = _model(down_dims=(8, 16), n_groups=4)
    cfg = model.config
    sampler = Sampler(model, fast=True)
    calls: list[int] = []
    real = FusedReverseLoop.__call__

    def spy(self: FusedReverseLoop, x: torch.Tensor, *args: object) -> torch.Tensor:
        calls.append(x.shape[0])
        return real(self, x, *args)

    monkeypatch.setattr(FusedReverseLoop, "__call__", spy)
    g = torch.Generator().manual_seed(0)
    for b in (1, 3, 1):
        cond = torch.randn(b, cfg.global_cond_dim, generator=g)
        sampler.plan(cond, None, k_sw=10, generator=g)
    assert calls == [1, 1]


def test_fused_loop_is_a_snapshot_and_refresh_rebuilds_it(lib: ctypes.CDLL) -> None:
    model = _model(down_dims=(8, 16), n_groups=4)
    cfg = model.config
    sampler = Sampler(model, fast=True)
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(1, cfg.global_cond_dim, generator=g)
    noise = PlanNoise.draw((1, cfg.horizon, cfg.action_dim), 20, 0, g)
    before = sampler.plan(cond, None, k_sw=20, noise=noise)
    with torch.no_grad():
        for p in model.unet.body.parameters():
            p.mul_(1.5)
    torch.testing.assert_close(
        sampler.plan(cond, None, k_sw=20, noise=noise), before, atol=0, rtol=0
    )
    sampler.refresh()
    after = sampler.plan(cond, None, k_sw=20, noise=noise)
    assert not torch.allclose(after, before, atol=1e-3)
    torch.testing.assert_close(
        after, _scripted(model).plan(cond, None, k_sw=20, noise=noise), atol=1e-5, rtol=1e-4
    )


def test_the_portable_build_runs_the_narrower_loop_vectors(kernels: ctypes.CDLL) -> None:
    """Native AVX-512 builds use 16 lanes; the portable build takes the 8-lane tiles (4 without
    AVX), so the paths CPUs without AVX-512 compile are the ones the forward tests compare."""
    flags = f" {cbuild.cpu_flags()} "
    lanes = kernels.disco_loop_vector_lanes()
    if kernels.disco_kernel_path() == b"avx512":
        assert lanes == 16
    else:
        assert lanes == (8 if " avx " in flags else 4)


def test_other_dtypes_fall_back_to_torchscript_and_the_loop_refuses_them(lib: ctypes.CDLL) -> None:
    model = _model(down_dims=(8, 16), n_groups=4)
    cfg = model.config
    fused, scripted = Sampler(model, fast=True), _scripted(model)
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(1, cfg.global_cond_dim, generator=g)
    seed = torch.rand(1, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1
    noise = PlanNoise.draw(seed.shape, 20, 10, g)
    double = PlanNoise(noise.forward, noise.steps.double(), noise.inpaint.double())
    kw = {"k_sw": 20, "k_ip": 10, "n_known": cfg.n_obs_steps, "noise": double}
    torch.testing.assert_close(fused.plan(cond, seed, **kw), scripted.plan(cond, seed, **kw))
    loop = fused.live_loop()
    assert loop is not None
    x = torch.randn(1, 16, 3)
    films = torch.randn(3, 1, model.unet.film_dim, 1)
    steps, ip = torch.randn(2, 1, 16, 3), torch.randn(2, 1, 16, 3)
    coefs = [[1.0] * 3] * 5
    with pytest.raises(E.EngineError, match="films must be float32"):
        loop.prepare(
            x, films.half(), *coefs, steps, x[:, :6], [1.0] * 3, [0.0] * 3, ip, 3, 1.0, [0] * 3
        )
    with pytest.raises(E.EngineError, match="values per step"):  # no inpainting coefficients
        loop.prepare(x, films, *coefs, steps, x[:, :6], [], [], ip, 3, 1.0, [0] * 3)
    with pytest.raises(E.EngineError, match="step noise must be"):  # enough values, wrong shape
        loop.prepare(
            x,
            films,
            *coefs,
            steps.reshape(1, 2, 16, 3),
            x[:, :6],
            [1.0] * 3,
            [0.0] * 3,
            ip,
            3,
            1.0,
            [0] * 3,
        )
    assert FusedReverseLoop.create(model.unet.body.double(), 16, 3) is None


def test_fused_loop_refuses_what_it_does_not_run(lib: ctypes.CDLL) -> None:
    model = _model(down_dims=(8, 16), n_groups=4)
    fused = _fused(model, lib)
    film = torch.randn(1, model.unet.film_dim)
    with pytest.raises(E.EngineError, match="float32 \\(1, 16, 3\\)"):
        fused.forward(torch.randn(2, 16, 3), film)
    with pytest.raises(E.EngineError, match="FiLM must hold"):
        fused.forward(torch.randn(1, 16, 3), film[:, :-1])
    x = torch.randn(1, 16, 3)
    films = torch.randn(5, 1, model.unet.film_dim, 1)
    steps, known = torch.randn(4, 1, 16, 3), x[:, :6]
    good = (films, *([[1.0] * 5] * 5), steps, known, [1.0] * 5, [0.0] * 5)
    assert fused(x, *good, torch.randn(4, 1, 16, 3), 5, 1.0, [0] * 5).shape == x.shape
    with pytest.raises(E.EngineError, match="inpainting noise"):  # 3 draws for 4 steps
        fused(x, *good, torch.randn(3, 1, 16, 3), 5, 1.0, [0] * 5)
    with pytest.raises(E.EngineError, match="output kind"):
        fused(x, *good, torch.randn(4, 1, 16, 3), 5, 1.0, [0, 1, 2, 3, 0])
    with pytest.raises(E.EngineError, match="step noise"):
        fused(
            x,
            films,
            *([[1.0] * 5] * 5),
            steps[:3],
            known,
            [1.0] * 5,
            [0.0] * 5,
            torch.randn(4, 1, 16, 3),
            5,
            1.0,
            [0] * 5,
        )
    body = model.unet.body
    body.down[0][2].padding_mode = "reflect"
    with pytest.raises(E.EngineError, match="padding mode"):
        _fused(model, lib)
    assert FusedReverseLoop.create(body, 16, 3) is None  # the sampler then keeps TorchScript


def test_a_fused_plan_does_not_hold_the_interpreter_lock(lib: ctypes.CDLL) -> None:
    """While one thread is inside a fused plan, another runs Python (the study's control loop
    shares the lock with its copilot's planning thread). With a 30 s switch interval a lock
    held through the C call would let the main thread run only after the planner finished."""
    model = _model(down_dims=(32, 64))
    cfg = model.config
    sampler = Sampler(model, fast=True)
    loop = sampler.live_loop()
    assert loop is not None
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(1, cfg.global_cond_dim, generator=g)
    noise = PlanNoise.draw((1, cfg.horizon, cfg.action_dim), 100, 0, g)
    films = sampler.film(list(range(99, -1, -1)), cond)
    args = (noise.forward, films, *([[1.0] * 100] * 4), [0.0] * 100, noise.steps)
    args += (noise.forward[:, :0], [1.0] * 100, [0.0] * 100, noise.inpaint, 0, 1.0, [0] * 100)
    plan = loop.prepare(*args)  # no torch call between the plans (torch releases the lock too)
    started, ran, done = threading.Event(), threading.Event(), threading.Event()

    def planner() -> None:
        started.set()
        for _ in range(40):
            loop.run(plan)
            if ran.is_set():
                break
        done.set()

    before = sys.getswitchinterval()
    sys.setswitchinterval(30.0)
    try:
        thread = threading.Thread(target=planner)
        thread.start()
        started.wait()
        ran_while_planning = not done.is_set()
        ran.set()
        thread.join()
    finally:
        sys.setswitchinterval(before)
    assert ran_while_planning
