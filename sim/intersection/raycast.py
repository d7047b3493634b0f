"""Rays against a fixed set of line segments: the intersection's range sensor.

What is computed: for each ray (origin ``p``, unit direction ``d``) the smallest ``t >= 0`` at
which ``p + t d`` lies on one of the segments ``a + u e`` (``0 <= u <= 1``), capped at a maximum
range ``R``. For one segment, with ``A = a - p``, ``den = d × e``, ``t = (A × e) / den`` and
``u = (A × d) / den``; the segment counts when ``|den| > 1e-12`` and ``t``, ``u`` are in range.
The answer is the minimum of ``t`` over the segments that count (:func:`cast_rays_numpy`, the
brute force, evaluates every ray against every segment).

How it is made fast without changing a bit: the roads never move, so once per set of segments
a table (:class:`SectorTable`) lists, for every square cell of a grid and every sector of ray
directions (``2π / sectors`` wide), each segment that a ray starting in that cell with a
direction in that sector could reach within ``R``, with a lower bound on its distance from the
cell; each list is sorted by that bound. A ray evaluates exactly the expressions above for the
segments in its (cell, sector) list, in order, and stops at the first whose bound exceeds its
nearest hit so far (or ``R``): every ``t`` it computes is the float the brute force computes,
and a segment left out of the list, or after the stop, cannot give a smaller one.

Why a segment left out cannot be hit: a ray from ``p`` in cell ``C`` that hits ``q`` on the
segment within ``R`` has ``q - p = t d``, so ``q`` lies in ``C`` widened by ``R`` (the segment is
clipped to that window first) and ``d`` points along some ``q - p``: the directions from a
convex cell to a convex piece of segment disjoint from it span the cone of the 8 differences of
their corners (under π wide), and the table lists the segment in every sector that cone
touches. The cell is widened by :data:`PAD` and the cone by :data:`ANGLE_PAD`, far above the
rounding of the cell lookup, of the sector lookup from the heading and of the build itself.
Segments that touch the (widened) cell are listed in every sector with bound 0. Origins
outside the grid (which reaches ``R`` plus a metre past the segments) see nothing within ``R``.
The one case this argument does not cover is a ray within about 1e-8 rad of parallel to a
segment and within about 1e-6 m of it: there the brute force's own ``t`` carries rounding
errors above :data:`MARGIN` (``den`` is tiny), so the two could, in principle, differ — by
rounding noise of a reading along a line the ray grazes.

The lookups and evaluations run in C (:mod:`sim.intersection.kernels`: compiled on first use,
rounding as numpy does). :func:`ranges` computes the rays' directions in C as well where the C
library's ``atan2`` / ``cos`` / ``sin`` are bit-identical to numpy's (:func:`c_trig_is_numpys`,
checked once; numpy may use its own vectorized versions), else in numpy. Without a compiler, or
with ``DISCO_SIM_KERNELS=0``, :func:`cast_rays` uses the numpy brute force: the same numbers,
slower. The table is built on first use (once per process and set of segments).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .kernels import load_library

#: Widening (m) of each cell when its lists are built.
PAD = 1e-6
#: Widening (rad) of each segment's cone of directions from a cell.
ANGLE_PAD = 1e-6
#: Slack (m) of the lower bounds: the stop test and the build's distance rounding.
MARGIN = 1e-6
#: Reach (m) of a grid beyond the segments' bounding box, on top of the maximum range.
REACH_SLACK = 1.0
#: One list entry, as kernels.c's entry_t: a ray reads its list's bounds and segments together.
ENTRY = np.dtype([("bound", "<f4"), ("item", "<i4")])


@dataclass(frozen=True)
class SectorTable:
    """Per (cell, direction sector) candidate segments, for :func:`cast_rays`.

    ``segments``: ``(S, 4)`` start x, start y and the vector to the end (x, y), contiguous.
    Cell ``(ix, iy)`` spans ``[x0 + ix·cell, x0 + (ix + 1)·cell)`` (likewise in ``y``); sector
    ``k`` holds the directions whose angle mod 2π is in ``[k, k + 1)·2π / sectors``. List
    ``i = (iy·nx + ix)·sectors + k`` is ``entries[start[i]:start[i + 1]]``: segment indices
    (``item``) nearest ``bound`` first (a lower bound, m, on the distance from the cell to the
    segment).
    """

    segments: np.ndarray
    start: np.ndarray  # (nx * ny * sectors + 1,) int32
    entries: np.ndarray  # (K,) ENTRY: the lists, one after the other
    x0: float
    y0: float
    cell: float
    nx: int
    ny: int
    sectors: int
    max_range: float  # rays are cast no farther than this with this table

    @property
    def items(self) -> np.ndarray:
        """``(K,)`` segment index of each entry."""
        return self.entries["item"]

    @property
    def bound(self) -> np.ndarray:
        """``(K,)`` lower bound (m, float32 rounded down) on each entry's distance."""
        return self.entries["bound"]

    @functools.cached_property
    def pointers(self) -> tuple[int, int, int]:
        """Addresses of ``segments``, ``start``, ``entries`` (for the C calls)."""
        return tuple(a.ctypes.data for a in (self.segments, self.start, self.entries))

    def __getstate__(self) -> dict[str, object]:
        # addresses are valid in this process only: a copy or an unpickled table finds its own
        return {k: v for k, v in self.__dict__.items() if k != "pointers"}


def _clip(a: np.ndarray, e: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """Clip segments ``a + u e`` (``0 <= u <= 1``; rows ``(P, 2)``) to boxes ``[lo, hi]``:
    (start, end, non-empty) of each clipped piece (Liang–Barsky)."""
    u0 = np.zeros(len(a))
    u1 = np.ones(len(a))
    keep = np.ones(len(a), dtype=bool)
    for ax in range(2):
        ea, aa = e[:, ax], a[:, ax]
        flat = ea == 0.0
        keep &= ~flat | ((aa >= lo[:, ax]) & (aa <= hi[:, ax]))
        with np.errstate(divide="ignore", invalid="ignore"):
            ua = (lo[:, ax] - aa) / ea
            ub = (hi[:, ax] - aa) / ea
        u0 = np.where(flat, u0, np.maximum(u0, np.minimum(ua, ub)))
        u1 = np.where(flat, u1, np.minimum(u1, np.maximum(ua, ub)))
    keep &= u0 <= u1
    return a + u0[:, None] * e, a + u1[:, None] * e, keep


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = b - a
    ee = np.einsum("ij,ij->i", e, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(ee > 0, np.einsum("ij,ij->i", p - a, e) / ee, 0.0)
    q = a + np.clip(u, 0.0, 1.0)[:, None] * e
    return np.hypot(*(p - q).T)


def _segment_box_distance(
    a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Distance between segments ``ab`` and boxes ``[lo, hi]`` (0 where they meet)."""
    _, _, meet = _clip(a, b - a, lo, hi)
    d = np.full(len(a), np.inf)
    for p in (a, b):  # segment ends to the box
        gap = np.maximum(np.maximum(lo - p, p - hi), 0.0)
        d = np.minimum(d, np.hypot(gap[:, 0], gap[:, 1]))
    for cx, cy in (
        (lo[:, 0], lo[:, 1]),
        (hi[:, 0], lo[:, 1]),
        (lo[:, 0], hi[:, 1]),
        (hi[:, 0], hi[:, 1]),
    ):
        d = np.minimum(d, _point_segment_distance(np.stack([cx, cy], axis=1), a, b))
    return np.where(meet, 0.0, d)


def _direction_cones(
    a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Angles (rad, ``first <= last``, ``last - first < π``) bounding every direction from a
    point of box ``[lo, hi]`` to a point of segment ``ab`` disjoint from it: the cone of the 8
    corner differences, measured from the direction between the two centres (inside it)."""
    ref = np.arctan2(*(0.5 * (a + b) - 0.5 * (lo + hi))[:, ::-1].T)
    rel = []
    for p in (a, b):
        for cx, cy in (
            (lo[:, 0], lo[:, 1]),
            (hi[:, 0], lo[:, 1]),
            (lo[:, 0], hi[:, 1]),
            (hi[:, 0], hi[:, 1]),
        ):
            ang = np.arctan2(p[:, 1] - cy, p[:, 0] - cx)
            rel.append(np.remainder(ang - ref + math.pi, 2 * math.pi) - math.pi)
    r = np.stack(rel)
    return ref + r.min(axis=0), ref + r.max(axis=0)


def build_sector_table(
    segments: np.ndarray, max_range: float, cell: float = 2.0, sectors: int = 64
) -> SectorTable:
    """The candidate lists of ``(S, 2, 2)`` segments (start, end) for rays of ``max_range``."""
    seg = np.asarray(segments, dtype=np.float64)
    a_all, b_all = seg[:, 0], seg[:, 1]
    reach = max_range + REACH_SLACK
    glo = np.minimum(a_all, b_all).min(axis=0) - reach
    ghi = np.maximum(a_all, b_all).max(axis=0) + reach
    nx, ny = (int(k) for k in np.ceil((ghi - glo) / cell))
    # every (segment, cell) pair with the cell within reach of the segment's bounding box
    pairs = []
    for k in range(len(seg)):
        first = np.floor((np.minimum(a_all[k], b_all[k]) - reach - glo) / cell).astype(int)
        last = np.floor((np.maximum(a_all[k], b_all[k]) + reach - glo) / cell).astype(int)
        first, last = np.maximum(first, 0), np.minimum(last, [nx - 1, ny - 1])
        iy, ix = np.mgrid[first[1] : last[1] + 1, first[0] : last[0] + 1]
        pairs.append(np.stack([np.full(ix.size, k), ix.ravel(), iy.ravel()], axis=1))
    sk, ix, iy = np.concatenate(pairs).T
    lo = glo + np.stack([ix, iy], axis=1) * cell - PAD
    hi = lo + cell + 2 * PAD
    # the part of each segment a ray from the cell can reach: within the cell widened by reach
    a, b, keep = _clip(a_all[sk], b_all[sk] - a_all[sk], lo - reach, hi + reach)
    bound = _segment_box_distance(a, b, lo, hi) - MARGIN
    keep &= bound <= max_range
    sk, ix, iy, a, b, lo, hi, bound = (v[keep] for v in (sk, ix, iy, a, b, lo, hi, bound))
    by_bound = np.argsort(bound, kind="stable")  # so each list comes out nearest first
    sk, ix, iy, a, b, lo, hi, bound = (v[by_bound] for v in (sk, ix, iy, a, b, lo, hi, bound))
    touch = bound <= 0.0
    bound = np.maximum(bound, 0.0)
    first, last = _direction_cones(a, b, lo, hi)
    width = 2 * math.pi / sectors
    k0 = np.floor((first - ANGLE_PAD) / width).astype(np.int64)
    k1 = np.floor((last + ANGLE_PAD) / width).astype(np.int64)
    count = np.where(touch, sectors, np.minimum(k1 - k0 + 1, sectors))
    k0 = np.where(touch, 0, k0)
    # one entry per (pair, sector), grouped by list (stable: nearest bound first within each)
    rep = np.repeat(np.arange(len(sk)), count)
    offset = np.arange(len(rep)) - np.repeat(np.cumsum(count) - count, count)
    sector = np.remainder(k0[rep] + offset, sectors)
    key = (iy[rep] * nx + ix[rep]) * sectors + sector
    rep = rep[np.argsort(key, kind="stable")]
    sizes = np.bincount(key, minlength=nx * ny * sectors)
    start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32)
    vec = np.ascontiguousarray(np.concatenate([a_all, b_all - a_all], axis=1))
    entries = np.empty(len(rep), dtype=ENTRY)
    entries["item"] = sk[rep]
    b32 = bound[rep].astype(np.float32)  # rounded down, so still a lower bound
    entries["bound"] = np.where(b32 > bound[rep], np.nextafter(b32, np.float32(-np.inf)), b32)
    return SectorTable(
        segments=vec,
        start=start,
        entries=entries,
        x0=float(glo[0]),
        y0=float(glo[1]),
        cell=float(cell),
        nx=nx,
        ny=ny,
        sectors=sectors,
        max_range=float(max_range),
    )


def ray_directions(
    cos_yaw: np.ndarray, sin_yaw: np.ndarray, angles_deg: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray angles and unit directions ``(N, R)``: heading ``atan2(sin, cos)`` plus each angle."""
    yaw = np.arctan2(sin_yaw, cos_yaw)
    th = yaw[:, None] + np.radians(np.asarray(angles_deg, np.float64))[None]
    return th, np.cos(th), np.sin(th)


def ranges(
    table: SectorTable,
    x: np.ndarray,
    y: np.ndarray,
    cos_yaw: np.ndarray,
    sin_yaw: np.ndarray,
    angles_deg: tuple[float, ...],
) -> np.ndarray:
    """Distance from each ``(x, y)`` along rays at ``angles_deg`` from the heading
    ``atan2(sin_yaw, cos_yaw)`` (all ``(N,)``) to the nearest segment, capped at
    ``table.max_range``, ``(N, R)``: one C call where the C library's trigonometry is numpy's
    (:func:`c_trig_is_numpys`), else numpy's ray directions and the C lookup, else numpy only."""
    x, y, c, s = (np.ascontiguousarray(v, dtype=np.float64) for v in (x, y, cos_yaw, sin_yaw))
    lib = load_library()
    if lib is None or not c_trig_is_numpys():
        th, dx, dy = ray_directions(c, s, np.asarray(angles_deg, np.float64))
        return cast_rays(table, x, y, th, dx, dy)
    angles, angles_at = radians(tuple(float(a) for a in angles_deg))
    out = np.empty((len(x), len(angles)))
    t = table
    lib.disco_ranges(
        len(x), len(angles), x.ctypes.data, y.ctypes.data, c.ctypes.data, s.ctypes.data,
        angles_at, *t.pointers, t.nx, t.ny, t.sectors, t.x0, t.y0, t.cell,
        t.max_range, MARGIN, out.ctypes.data,
    )  # fmt: skip
    return out


@functools.lru_cache(maxsize=16)
def radians(angles_deg: tuple[float, ...]) -> tuple[np.ndarray, int]:
    """The ray angles in radians as numpy converts them, and the array's address."""
    a = np.ascontiguousarray(np.radians(np.asarray(angles_deg, np.float64)))
    return a, a.ctypes.data


_TRIG: dict[str, bool] = {}


def c_trig_is_numpys() -> bool:
    """Whether the C library's ``atan2``, ``cos`` and ``sin`` give numpy's results, bit for bit,
    on a sample of headings and ray angles (numpy may use its own vectorized versions, e.g.
    on AVX-512 CPUs; then the rays' directions are computed in numpy). Checked once."""
    if "ok" not in _TRIG:
        lib = load_library()
        ok = False
        if lib is not None:
            rng = np.random.default_rng(0)
            yaw = np.concatenate(
                [rng.uniform(-math.pi, math.pi, 4096), [0.0, math.pi, -math.pi, math.pi / 2]]
            )
            c, s = np.cos(yaw), np.sin(yaw)
            angles_deg = np.array([-180.0, -90.0, -60.0, -30.0, -15.0, -1.0, 0.0, 1.0, 15.0])
            angles_deg = np.concatenate([angles_deg, -angles_deg[:-3], [720.0, 1e5]])
            angles = np.radians(angles_deg)
            got = [np.empty((len(yaw), len(angles))) for _ in range(3)]
            lib.disco_ray_directions(
                len(yaw), len(angles), c.ctypes.data, s.ctypes.data, angles.ctypes.data,
                *(g.ctypes.data for g in got),
            )  # fmt: skip
            want = ray_directions(c, s, angles_deg)
            ok = all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
        _TRIG["ok"] = ok
    return _TRIG["ok"]


def cast_rays(
    table: SectorTable,
    x: np.ndarray,
    y: np.ndarray,
    th: np.ndarray,
    dx: np.ndarray,
    dy: np.ndarray,
) -> np.ndarray:
    """Distance from each ``(x, y)`` (``(N,)``) along each ray (``(N, R)`` angle ``th``,
    direction ``(dx, dy)`` = its cosine and sine) to the nearest segment, capped at
    ``table.max_range``: the C table lookup, else the numpy brute force."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    th, dx, dy = (np.ascontiguousarray(v, dtype=np.float64) for v in (th, dx, dy))
    lib = load_library()
    if lib is None:
        return cast_rays_numpy(table.segments, x, y, dx, dy, table.max_range)
    out = np.empty(dx.shape)
    n, r = dx.shape
    t = table
    lib.disco_cast_rays(
        n, r, x.ctypes.data, y.ctypes.data, th.ctypes.data, dx.ctypes.data, dy.ctypes.data,
        *t.pointers, t.nx, t.ny, t.sectors, t.x0, t.y0, t.cell, t.max_range, MARGIN,
        out.ctypes.data,
    )  # fmt: skip
    return out


def cast_rays_numpy(
    segments: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    dx: np.ndarray,
    dy: np.ndarray,
    max_range: float,
    chunk: int = 256,
) -> np.ndarray:
    """The brute force: every ray against every ``(S, 4)`` segment, in chunks of ``chunk`` origins
    (bounded ``(chunk, R, S)`` temporaries). The reference the table lookup reproduces."""
    sx, sy = segments[:, 0], segments[:, 1]
    ex, ey = segments[:, 2], segments[:, 3]
    out = np.empty(dx.shape)
    for lo in range(0, len(x), chunk):
        hi = lo + chunk
        ax = (sx - x[lo:hi, None])[:, None, :]  # (n, 1, S)
        ay = (sy - y[lo:hi, None])[:, None, :]
        ddx, ddy = dx[lo:hi, :, None], dy[lo:hi, :, None]  # (n, R, 1)
        den = ddx * ey - ddy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ax * ey - ay * ex) / den  # distance along the ray
            u = (ax * ddy - ay * ddx) / den  # position along the segment
        ok = (np.abs(den) > 1e-12) & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
        out[lo:hi] = np.where(ok, t, np.inf).min(axis=2)
    return np.minimum(out, max_range)
