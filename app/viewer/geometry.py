"""Geometry for the 3-D view: meshes for the geoms viser has no primitive for, and quaternions.

:func:`triangulate_polygon` fills a flat polygon (ear clipping; road surfaces),
:func:`capsule_mesh` and :func:`plane_mesh` build the capsule and plane geoms as meshes;
:func:`unit_quat` / :func:`quat_rotate` are the (w, x, y, z) quaternion helpers the cameras and
the scene share. :class:`SceneBuildError` is what anything that cannot be drawn raises.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class SceneBuildError(ValueError):
    """A geom or body that cannot be drawn (bad kind, size or vertex array)."""


def triangulate_polygon(vertices: np.ndarray) -> np.ndarray:
    """Faces (K-2, 3) filling the planar simple polygon ``vertices`` (K, 3), by ear clipping.

    The polygon is projected onto its best-fit plane (Newell normal), so either winding works;
    faces come out counter-clockwise about that normal (render flat polygons two-sided).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise SceneBuildError(f"a polygon needs (K >= 3, 3) vertices, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise SceneBuildError("polygon vertices must be finite")
    normal = np.zeros(3)
    for i in range(len(v)):
        a, b = v[i], v[(i + 1) % len(v)]
        normal += np.array(
            [
                (a[1] - b[1]) * (a[2] + b[2]),
                (a[2] - b[2]) * (a[0] + b[0]),
                (a[0] - b[0]) * (a[1] + b[1]),
            ]
        )
    norm = float(np.linalg.norm(normal))
    if norm < 1e-12:
        raise SceneBuildError("polygon is degenerate (zero area)")
    normal /= norm
    # 2-D coordinates in the polygon's plane, counter-clockwise about ``normal``
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    p = np.stack([v @ u, v @ w], axis=1)
    idx = list(range(len(p)))
    faces: list[tuple[int, int, int]] = []

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    guard = 0
    while len(idx) > 3 and guard < 4 * len(p) * len(p):
        guard += 1
        n = len(idx)
        for j in range(n):
            i0, i1, i2 = idx[j - 1], idx[j], idx[(j + 1) % n]
            a, b, c = p[i0], p[i1], p[i2]
            if cross(a, b, c) <= 1e-12:  # reflex or collinear corner: not an ear
                continue
            inside = False
            for k in idx:
                if k in (i0, i1, i2):
                    continue
                q = p[k]
                if cross(a, b, q) >= 0 and cross(b, c, q) >= 0 and cross(c, a, q) >= 0:
                    inside = True
                    break
            if inside:
                continue
            faces.append((i0, i1, i2))
            del idx[j]
            break
        else:  # no ear found (self-intersecting or numerically awkward): fan the rest
            for j in range(1, len(idx) - 1):
                faces.append((idx[0], idx[j], idx[j + 1]))
            idx = []
            break
    if len(idx) == 3:
        faces.append((idx[0], idx[1], idx[2]))
    return np.asarray(faces, dtype=np.uint32).reshape(-1, 3)


def capsule_mesh(
    radius: float, half_length: float, segments: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a capsule along z: a cylinder of ``2 * half_length`` with caps."""
    if not (radius > 0 and half_length >= 0):
        raise SceneBuildError(
            f"capsule needs radius > 0 and half-length >= 0, got {radius}, {half_length}"
        )
    rings = max(2, segments // 4)
    lat: list[tuple[float, float]] = []  # (z offset, ring radius), from the top pole down
    for i in range(rings + 1):
        phi = 0.5 * math.pi * i / rings
        lat.append((half_length + radius * math.cos(phi), radius * math.sin(phi)))
    for i in range(rings + 1):
        phi = 0.5 * math.pi * (1.0 - i / rings)
        lat.append((-half_length - radius * math.cos(phi), radius * math.sin(phi)))
    theta = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    verts = [
        np.stack([r * np.cos(theta), r * np.sin(theta), np.full(segments, z)], axis=1)
        for z, r in lat
    ]
    vertices = np.concatenate(verts)
    faces = []
    for i in range(len(lat) - 1):
        for j in range(segments):
            a = i * segments + j
            b = i * segments + (j + 1) % segments
            c = a + segments
            d = b + segments
            faces.append((a, c, b))
            faces.append((b, c, d))
    return vertices.astype(np.float32), np.asarray(faces, dtype=np.uint32)


def plane_mesh(half_x: float, half_y: float) -> tuple[np.ndarray, np.ndarray]:
    """A quad in the z = 0 plane, facing +z."""
    v = np.array(
        [
            [-half_x, -half_y, 0.0],
            [half_x, -half_y, 0.0],
            [half_x, half_y, 0.0],
            [-half_x, half_y, 0.0],
        ],
        dtype=np.float32,
    )
    return v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)


def unit_quat(q: Any) -> np.ndarray | None:
    """``q`` (w, x, y, z) scaled to unit length; ``None`` unless 4 finite numbers, not near 0."""
    a = np.asarray(q, dtype=np.float64).reshape(-1)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        return None
    n = float(np.linalg.norm(a))
    return None if n < 1e-9 else a / n


def all_close(a: Any, b: Any, rtol: float = 1e-5, atol: float = 1e-8) -> bool:
    """``np.allclose(a, b, rtol, atol)`` for short finite vectors (``|a − b| <= atol + rtol ·
    |b|`` everywhere, NaN never close), in plain floats: numpy's call costs tens of
    microseconds on three numbers, and the viewer makes several per client and frame.
    Unlike numpy, an infinity is never close (the viewer's points are finite)."""
    xs = a.tolist() if isinstance(a, np.ndarray) else a
    ys = b.tolist() if isinstance(b, np.ndarray) else b
    if len(xs) != len(ys):
        raise ValueError(f"shapes differ: {len(xs)} and {len(ys)}")
    return all(abs(x - y) <= atol + rtol * abs(y) for x, y in zip(xs, ys, strict=True))


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` (3,) rotated by the unit quaternion ``q`` (w, x, y, z)."""
    w, x, y, z = q
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r @ v
