"""The intersection's range sensor (table lookup in C) against the brute force it replaced.

``ranges_reference`` is the sensor as it was first written: every ray against every solid-line
segment in numpy. The fast paths (C lookup with C or numpy trigonometry, and the numpy
fallback) must return the same floats, bit for bit: they evaluate the same expressions with
the same rounding on a subset of the segments that provably holds the nearest hit, so equality
is exact (``np.array_equal``), not a tolerance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from sim.intersection import IntersectionGeometry, RoadConfig, kernels, raycast
from sim.intersection.geometry import (
    RANGE_ANGLES_DEG,
    RANGE_MAX_M,
    exit_reached_numpy,
    rectangle_hits_numpy,
)

GEO = IntersectionGeometry.build()


def ranges_reference(
    geo: IntersectionGeometry,
    x: np.ndarray,
    y: np.ndarray,
    cos_yaw: np.ndarray,
    sin_yaw: np.ndarray,
    angles_deg: Sequence[float] = RANGE_ANGLES_DEG,
    max_range: float = RANGE_MAX_M,
) -> np.ndarray:
    """The original ``IntersectionGeometry.ranges``: brute force over all segments."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    yaw = np.arctan2(sin_yaw, cos_yaw)
    th = yaw[:, None] + np.radians(np.asarray(angles_deg, np.float64))[None]
    dx, dy = np.cos(th)[:, :, None], np.sin(th)[:, :, None]  # (N, R, 1)
    seg = geo.line_segments
    ex, ey = seg[:, 1, 0] - seg[:, 0, 0], seg[:, 1, 1] - seg[:, 0, 1]  # (S,)
    out = np.empty(th.shape)
    for lo in range(0, len(x), 256):  # bounded temporaries: (256, R, S)
        hi = lo + 256
        ax = (seg[:, 0, 0] - x[lo:hi, None])[:, None, :]  # (n, 1, S)
        ay = (seg[:, 0, 1] - y[lo:hi, None])[:, None, :]
        ddx, ddy = dx[lo:hi], dy[lo:hi]
        den = ddx * ey - ddy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ax * ey - ay * ex) / den  # distance along the ray
            u = (ax * ddy - ay * ddx) / den  # position along the segment
        ok = (np.abs(den) > 1e-12) & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
        out[lo:hi] = np.where(ok, t, np.inf).min(axis=2)
    return np.minimum(out, max_range)


@pytest.fixture(params=["c", "c-lookup-numpy-trig", "numpy"])
def path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each way ``ranges`` can run: all in C, numpy directions + C lookup, numpy only."""
    if request.param == "numpy":
        monkeypatch.setattr(raycast, "load_library", lambda: None)
        monkeypatch.setattr("sim.intersection.geometry.load_library", lambda: None)
    else:
        if kernels.load_library() is None:
            pytest.skip(f"no C kernels: {kernels.status()}")
        if request.param == "c-lookup-numpy-trig":
            monkeypatch.setattr(raycast, "c_trig_is_numpys", lambda: False)
        elif not raycast.c_trig_is_numpys():
            pytest.skip("the C library's trigonometry is not numpy's here")
    return request.param


def _random_poses(n: int, seed: int) -> tuple[np.ndarray, ...]:
    """Positions over the whole map and 25 m beyond (off-road, in the box, past the road
    ends), uniform headings."""
    rng = np.random.default_rng(seed)
    reach = GEO.box_half + max(GEO.road_lengths.values()) + 25.0
    x = rng.uniform(-reach, reach, n)
    y = rng.uniform(-reach, reach, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    return x, y, np.cos(yaw), np.sin(yaw)


def _near_lines(n: int, seed: int) -> tuple[np.ndarray, ...]:
    """Poses on and around the solid lines: at segment ends (polyline vertices), on the lines
    (exactly and within 1e-9 m .. 1 m), headings along the segments and the axes."""
    rng = np.random.default_rng(seed)
    seg = GEO.line_segments
    k = rng.integers(0, len(seg), n)
    u = rng.choice([0.0, 1.0, 0.5, rng.uniform()], n)
    a, e = seg[k, 0], seg[k, 1] - seg[k, 0]
    p = a + u[:, None] * e
    normal = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]
    off = rng.choice([0.0, 0.0, 1e-12, -1e-9, 1e-6, 0.3, -1.0], n)
    p = p + off[:, None] * normal
    along = np.arctan2(e[:, 1], e[:, 0])
    yaw = np.where(
        rng.uniform(size=n) < 0.5,
        along + rng.choice([0.0, math.pi, 0.5 * math.pi, 1e-9], n),
        rng.choice([0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi, 0.25 * math.pi], n),
    )
    return p[:, 0], p[:, 1], np.cos(yaw), np.sin(yaw)


def _at_vertices() -> tuple[np.ndarray, ...]:
    """Rays aimed exactly at every polyline vertex from a few origins (a ray through the
    joint of two chords, or past the open end of a line)."""
    ends = np.concatenate([GEO.line_segments[:, 0], GEO.line_segments[:, 1]])
    origins = np.array([[0.0, 0.0], [5.25, -30.0], [-3.0, 12.0], [20.0, -5.0], [-15.0, -15.0]])
    p = np.repeat(origins, len(ends), axis=0)
    q = np.tile(ends, (len(origins), 1))
    yaw = np.arctan2(q[:, 1] - p[:, 1], q[:, 0] - p[:, 0])
    return p[:, 0], p[:, 1], np.cos(yaw), np.sin(yaw)


def _assert_same(got: np.ndarray, want: np.ndarray) -> None:
    bad = ~((got == want) | (np.isnan(got) & np.isnan(want)))
    assert not bad.any(), (
        f"{int(bad.sum())} of {bad.size} readings differ, e.g. got {got[bad][:5]} "
        f"want {want[bad][:5]}"
    )


def test_random_poses_match_the_brute_force(path: str) -> None:
    n = 20_000 if path != "numpy" else 3_000
    x, y, c, s = _random_poses(n, seed=1)
    got = GEO.ranges(x, y, c, s)
    _assert_same(got, ranges_reference(GEO, x, y, c, s))
    # the sample covers near, far and capped readings
    assert (got < 1.0).any() and (got == RANGE_MAX_M).mean() > 0.3


def test_poses_on_and_near_the_lines_match(path: str) -> None:
    x, y, c, s = _near_lines(6_000 if path != "numpy" else 1_500, seed=2)
    got = GEO.ranges(x, y, c, s)
    _assert_same(got, ranges_reference(GEO, x, y, c, s))
    assert (got == 0.0).any()  # standing on a line reads 0


def test_rays_through_vertices_match(path: str) -> None:
    x, y, c, s = _at_vertices()
    _assert_same(GEO.ranges(x, y, c, s), ranges_reference(GEO, x, y, c, s))


def test_far_away_and_degenerate_inputs(path: str) -> None:
    x = np.array([1e3, -1e3, 0.0, 1e7, 80.0, np.nan, 0.0, 0.0, 5.0])
    y = np.array([0.0, 1e3, -1e5, 1e7, 80.0, 0.0, np.nan, -30.0, -30.0])
    c = np.array([1.0, 0.0, -1.0, 0.6, 1.0, 1.0, 1.0, 3.0, np.nan])  # unnormalized, NaN
    s = np.array([0.0, 1.0, 0.0, 0.8, 0.0, 0.0, 0.0, 4.0, 1.0])
    got = GEO.ranges(x, y, c, s)
    _assert_same(got, ranges_reference(GEO, x, y, c, s))
    assert (got[:7] == RANGE_MAX_M).all()  # beyond reach (or NaN): capped at 20 m


@pytest.mark.parametrize(
    ("angles", "max_range"),
    [
        (tuple(range(-180, 180, 7)), RANGE_MAX_M),
        (RANGE_ANGLES_DEG, 5.0),
        (RANGE_ANGLES_DEG, 60.0),
        ((0.0, 720.0, -1e5, 1e5 + 0.5), RANGE_MAX_M),  # angles far outside ±π
    ],
)
def test_other_angles_and_ranges_match(
    path: str, angles: tuple[float, ...], max_range: float
) -> None:
    x, y, c, s = _random_poses(2_000 if path != "numpy" else 400, seed=3)
    got = GEO.ranges(x, y, c, s, angles_deg=angles, max_range=max_range)
    want = ranges_reference(GEO, x, y, c, s, angles_deg=angles, max_range=max_range)
    _assert_same(got, want)


def test_another_road_layout_matches() -> None:
    geo = IntersectionGeometry.build(RoadConfig(lane_width=3.0, right_turn_radius=15.0))
    x, y, c, s = _random_poses(5_000, seed=4)
    _assert_same(geo.ranges(x, y, c, s), ranges_reference(geo, x, y, c, s))


def test_table_lists_cover_every_reachable_segment() -> None:
    """The property the exactness rests on, checked directly: every segment that the brute
    force hits within range from a sampled pose is in that ray's (cell, sector) list."""
    table = GEO.sector_table()
    x, y, c, s = _random_poses(1_500, seed=5)
    th, dx, dy = raycast.ray_directions(c, s, np.asarray(RANGE_ANGLES_DEG))
    seg = GEO.line_segments
    a, e = seg[:, 0], seg[:, 1] - seg[:, 0]
    ax, ay = a[:, 0] - x[:, None, None], a[:, 1] - y[:, None, None]
    den = dx[..., None] * e[:, 1] - dy[..., None] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ax * e[:, 1] - ay * e[:, 0]) / den
        u = (ax * dy[..., None] - ay * dx[..., None]) / den
    hit = (np.abs(den) > 1e-12) & (t >= 0) & (u >= 0) & (u <= 1) & (t < RANGE_MAX_M)
    ix = np.floor((x - table.x0) / table.cell).astype(int)
    iy = np.floor((y - table.y0) / table.cell).astype(int)
    sector = np.floor(np.remainder(th, 2 * math.pi) / (2 * math.pi) * table.sectors).astype(int)
    for i, j, k in zip(*np.nonzero(hit), strict=True):
        lst = ((iy[i] * table.nx + ix[i]) * table.sectors) + sector[i, j]
        members = table.items[table.start[lst] : table.start[lst + 1]]
        assert k in members
        assert table.bound[table.start[lst] : table.start[lst + 1]][members == k][0] <= t[i, j, k]


def test_rectangle_hits_and_exits_match_numpy() -> None:
    if kernels.load_library() is None:
        pytest.skip(f"no C kernels: {kernels.status()}")
    x, y, c, s = _random_poses(20_000, seed=6)
    x[:2000] = np.round(x[:2000] * 4) / 4  # on grid lines: exactly touching boxes and lines
    y[:2000] = np.round(y[:2000] * 4) / 4
    c[:1000], s[:1000] = np.round(c[:1000]), np.round(s[:1000])
    for half in ((2.25, 0.925), (0.0, 0.0), (10.0, 3.0)):
        got = GEO.rectangle_hits(x, y, c, s, *half)
        want = rectangle_hits_numpy(GEO.forbidden_boxes, GEO.forbidden_discs, x, y, c, s, *half)
        assert got.dtype == want.dtype and np.array_equal(got, want)
    eb = GEO.exit_bounds
    xe = np.concatenate([x, eb[:, 0], eb[:, 1]])  # on the regions' edges too
    ye = np.concatenate([y, eb[:, 2], eb[:, 3]])
    assert np.array_equal(GEO.exit_reached(xe, ye), exit_reached_numpy(eb, xe, ye))


def test_kernels_can_be_switched_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DISCO_SIM_KERNELS", "0")
    kernels._reset_for_tests()
    try:
        assert kernels.load_library() is None
        assert "DISCO_SIM_KERNELS" in kernels.status()
        x, y, c, s = _random_poses(300, seed=7)
        _assert_same(GEO.ranges(x, y, c, s), ranges_reference(GEO, x, y, c, s))
    finally:
        monkeypatch.delenv("DISCO_SIM_KERNELS")
        kernels._reset_for_tests()


def test_observe_is_the_three_detectors(path: str) -> None:
    """The world step's fused pass equals footprint test, exit test and sensor taken apart."""
    x, y, c, s = _random_poses(5_000, seed=8)
    x[:500] = np.repeat(GEO.exit_bounds[:, 0], 125)  # on the exit regions' edges
    off, half_len, half_wid = 0.5 * (1.05 - 1.42), 2.25, 0.925
    crash, reached, ranges = GEO.observe(x, y, c, s, off, half_len, half_wid)
    assert np.array_equal(
        crash,
        rectangle_hits_numpy(
            GEO.forbidden_boxes, GEO.forbidden_discs, x + off * c, y + off * s, c, s,
            half_len, half_wid,
        ),
    )  # fmt: skip
    assert np.array_equal(reached, exit_reached_numpy(GEO.exit_bounds, x, y))
    _assert_same(ranges, ranges_reference(GEO, x, y, c, s))
    assert crash.any() and not crash.all() and (reached >= 0).any()


@pytest.mark.parametrize("rate", [None, 90.0])
def test_c_bicycle_step_matches_numpy(rate: float | None) -> None:
    """The world's other C kernel: the bicycle step equals the numpy one bit for bit."""
    from sim.intersection import world as world_mod

    if not world_mod._c_bicycle_is_numpys():
        pytest.skip("no C kernels, or the C library's trigonometry is not numpy's here")
    cfg = world_mod.IntersectionConfig(vehicle=world_mod.VehicleConfig(steer_rate_deg_s=rate))
    rng = np.random.default_rng(9)
    n = 20_000
    a = rng.uniform(-1, 1, (n, 2))
    a[:100] = np.array([[0.0, 0.0], [1.0, -1.0], [-1.0, 1.0], [0.0, -0.0]]).repeat(25, axis=0)
    running = rng.uniform(size=n) < 0.8
    state = (
        rng.uniform(-70, 70, n),
        rng.uniform(-70, 70, n),
        np.concatenate([[math.pi, -math.pi, 0.0], rng.uniform(-math.pi, math.pi, n - 3)]),
        np.where(rng.uniform(size=n) < 0.2, 0.0, rng.uniform(0, 23, n)),
        rng.uniform(-0.7, 0.7, n),
    )
    got = world_mod._bicycle_c(cfg, a, running, state)
    want = world_mod._bicycle_numpy(cfg, a, running, state)
    for g, w in zip(got, want, strict=True):
        assert np.array_equal(g, w)


def test_copies_and_pickles_do_not_carry_addresses() -> None:
    """The C kernels' cached array addresses stay in their process and object: a deep copy or
    an unpickled world (another process's, say) finds its own and reads the same."""
    import copy
    import pickle

    from sim.intersection import IntersectionWorld

    w = IntersectionWorld(50)
    w.reset("left", seed=0)
    w.step(np.zeros((50, 2)))  # fills the caches
    others = (copy.deepcopy(w), pickle.loads(pickle.dumps(w)))
    a = np.random.default_rng(0).uniform(-1, 1, (50, 2))
    want = w.step(a).obs
    for other in others:
        assert "_c_arrays" not in other.geometry.__dict__
        assert np.array_equal(other.step(a).obs, want)
