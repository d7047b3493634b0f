"""Rays against a fixed set of line segments: the intersection's range sensor.

What is computed: for each ray (origin ``p``, unit direction ``d``) the smallest ``t >= 0`` at
which ``p + t d`` lies on one of the segments ``a + u e`` (``0 <= u <= 1``), capped at a maximum
range. For one segment, with ``A = a - p``, ``den = d × e``, ``t = (A × e) / den`` and
``u = (A × d) / den``; the segment counts when ``|den| > 1e-12`` and ``t``, ``u`` are in range.
The answer is the minimum of ``t`` over the segments that count.

How it is made fast without changing a bit: the roads never move, so the segments are bucketed
once into a uniform grid (:class:`SegmentGrid`): a cell lists every segment whose bounding box,
widened by :data:`PAD`, touches the cell. A ray walks the cells it crosses in order (a 2-D DDA:
at each step it enters the neighbour across the nearer grid line) and evaluates exactly the
reference expressions above for the segments listed there, so each ``t`` it finds is the same
float the brute force computes. It stops once its best ``t`` lies before the next cell by more
than :data:`MARGIN`, or once the next cell starts beyond the maximum range: a segment in a
later cell is hit only at a point in that cell, so its ``t`` cannot be smaller. Why this misses
nothing the brute force finds: a segment hit at a point of the ray is listed in the cell that
point lies in, and the walk visits every cell the ray runs through (rounding in the walk can
only cut a corner the ray passes within a rounding error of; the widening :data:`PAD` lists
segments near that corner in the cells the walk does visit). Origins outside the grid, which
extends the segments' bounding box by the maximum range plus a metre, see nothing within range.

The walk runs in C (:mod:`sim.intersection.kernels`: compiled on first use, rounding as numpy
does); without a compiler, or with ``DISCO_SIM_KERNELS=0``, :func:`cast_rays` uses the numpy
brute force (:func:`cast_rays_numpy`): the same numbers, slower.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kernels import load_library

#: Widening (m) of each segment's bounding box when it is listed in grid cells.
PAD = 1e-6
#: Rounding allowance (m) of the walk's stopping test.
MARGIN = 1e-6
#: Reach (m) of a grid beyond the segments' bounding box, on top of the maximum range.
REACH_SLACK = 1.0


@dataclass(frozen=True)
class SegmentGrid:
    """Segments bucketed into square cells (row-major, ``y`` outer), for :func:`cast_rays`.

    ``segments``: ``(S, 4)`` start x, start y and the vector to the end (x, y), contiguous;
    cell ``c`` lists ``items[start[c]:start[c + 1]]``; cell ``(ix, iy)`` spans
    ``[x0 + ix·cell, x0 + (ix + 1)·cell)`` and likewise in ``y``.
    """

    segments: np.ndarray
    start: np.ndarray  # (nx * ny + 1,) int32
    items: np.ndarray  # (K,) int32
    x0: float
    y0: float
    cell: float
    nx: int
    ny: int
    max_range: float  # rays are cast no farther than this on this grid


def build_segment_grid(segments: np.ndarray, max_range: float, cell: float = 2.0) -> SegmentGrid:
    """Bucket ``(S, 2, 2)`` segments (start, end) into a grid reaching ``max_range`` beyond them."""
    seg = np.asarray(segments, dtype=np.float64)
    a, b = seg[:, 0], seg[:, 1]
    vec = np.ascontiguousarray(np.concatenate([a, b - a], axis=1))
    reach = max_range + REACH_SLACK
    lo = np.minimum(a, b).min(axis=0) - reach
    hi = np.maximum(a, b).max(axis=0) + reach
    nx, ny = (int(k) for k in np.ceil((hi - lo) / cell))
    # cells each segment's widened bounding box touches (inclusive index ranges)
    first = np.floor((np.minimum(a, b) - PAD - lo) / cell).astype(np.int64)
    last = np.floor((np.maximum(a, b) + PAD - lo) / cell).astype(np.int64)
    first = np.maximum(first, 0)
    last = np.minimum(last, [nx - 1, ny - 1])
    lists: list[list[int]] = [[] for _ in range(nx * ny)]
    for k in range(len(seg)):
        for iy in range(first[k, 1], last[k, 1] + 1):
            for ix in range(first[k, 0], last[k, 0] + 1):
                lists[iy * nx + ix].append(k)
    counts = np.array([len(c) for c in lists], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    items = np.array([k for c in lists for k in c], dtype=np.int32)
    return SegmentGrid(vec, start, items, float(lo[0]), float(lo[1]), cell, nx, ny, max_range)


def ray_directions(
    cos_yaw: np.ndarray, sin_yaw: np.ndarray, angles_deg: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions ``(N, R)``: heading ``atan2(sin, cos)`` plus each angle."""
    yaw = np.arctan2(sin_yaw, cos_yaw)
    th = yaw[:, None] + np.radians(np.asarray(angles_deg, np.float64))[None]
    return np.cos(th), np.sin(th)


def cast_rays(
    grid: SegmentGrid, x: np.ndarray, y: np.ndarray, dx: np.ndarray, dy: np.ndarray
) -> np.ndarray:
    """Distance from each ``(x, y)`` (``(N,)``) along each ``(dx, dy)`` (``(N, R)``) to the
    nearest segment, capped at ``grid.max_range``: C grid walk, else the numpy brute force."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    dx = np.ascontiguousarray(dx, dtype=np.float64)
    dy = np.ascontiguousarray(dy, dtype=np.float64)
    lib = load_library()
    if lib is None:
        return cast_rays_numpy(grid.segments, x, y, dx, dy, grid.max_range)
    out = np.empty(dx.shape)
    n, r = dx.shape
    lib.disco_cast_rays(
        n, r, x.ctypes.data, y.ctypes.data, dx.ctypes.data, dy.ctypes.data,
        grid.segments.ctypes.data, grid.start.ctypes.data, grid.items.ctypes.data,
        grid.nx, grid.ny, grid.x0, grid.y0, grid.cell, grid.max_range, MARGIN,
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
    (bounded ``(chunk, R, S)`` temporaries). The reference the grid walk reproduces."""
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
