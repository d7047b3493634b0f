"""Where the 3-D view looks from.

A scene's camera is ``{"mode": "fixed", "position", "look_at", "up", "fov_deg"}`` or
``{"mode": "chase", "body": name}``. :class:`ChaseCamera` follows a body from behind and above;
:class:`TableCamera` replaces a fixed camera over a table (the Panda tasks, found by
:func:`table_top`) with one that frames the whole table and the arm's workspace above it;
:func:`view_heading_deg` is the heading of a fixed camera, which the arm's input map turns by.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.viewer.geometry import SceneBuildError, quat_rotate, unit_quat
from sim.scene import SceneDescription
from sim.tasks import ARM_VIEW_AZIMUTH_DEG, ARM_VIEW_ELEVATION_DEG, view_direction


@dataclass
class ChaseCamera:
    """Follow a body from behind and above; ``smoothing`` is the share of the old camera kept
    per control period (0 = rigidly attached; the lag's time constant is ``-dt / ln(smoothing)``,
    so the default 0.7 at a 0.1 s period is about 0.28 s); a batch covering a share ``f`` of
    the period keeps ``smoothing ** f`` (:meth:`app.viewer.scene.SceneView.update`)."""

    distance: float = 10.0
    height: float = 5.0
    look_ahead: float = 8.0
    look_height: float = 0.5
    smoothing: float = 0.7

    def __post_init__(self) -> None:
        if not 0.0 <= self.smoothing < 1.0:
            raise ValueError(f"smoothing must be in [0, 1), got {self.smoothing}")
        for name in ("distance", "height", "look_ahead", "look_height"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")

    def target(self, pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unsmoothed (camera position, look-at point) for a body at ``pos`` / ``quat``."""
        fwd = quat_rotate(quat, np.array([1.0, 0.0, 0.0]))
        fwd[2] = 0.0
        n = float(np.linalg.norm(fwd))
        fwd = fwd / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])
        up = np.array([0.0, 0.0, 1.0])
        cam = pos - self.distance * fwd + self.height * up
        look = pos + self.look_ahead * fwd + self.look_height * up
        return cam, look


TABLE_GEOM = "table"  # the box geom (in a static body) that a table camera frames


def table_top(scene: SceneDescription) -> tuple[np.ndarray, np.ndarray] | None:
    """World bounds ``(lo, hi)`` of the scene's table: the box geom named ``table`` in a static
    body (the Panda tasks' world body, whose frame is the world's); ``hi[2]`` is the top.
    ``None`` when the scene has no table."""
    for body in scene.bodies:
        if not body.static:
            continue
        for g in body.geoms:
            if g.kind != "box" or g.name != TABLE_GEOM or len(g.size) != 3:
                continue
            half = np.abs(np.asarray(g.size, dtype=np.float64))
            quat = unit_quat(g.quat)
            signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
            corners = signs * half
            if quat is not None:
                corners = np.array([quat_rotate(quat, c) for c in corners])
            corners = corners + np.asarray(g.pos, dtype=np.float64)
            if np.all(np.isfinite(corners)):
                return corners.min(axis=0), corners.max(axis=0)
    return None


@dataclass(frozen=True)
class TableCamera:
    """A fixed camera that shows a scene's whole table (the Panda tasks: the table, both blocks
    or the cabinet, both drawers and both objects, and the arm with its gripper).

    It looks at the middle of the box made of the table top and ``headroom`` metres above it
    (where the gripper works), heading ``azimuth_deg`` from +x about +z and ``elevation_deg``
    below the horizontal, from the nearest distance at which that whole box fits a view of
    ``fov_deg`` (vertical) and aspect ratio ``aspect`` (the narrowest view expected; 1.2 is the
    participant page's view beside its panel in an 1100 px window) less ``margin`` of each half.

    The default, heading +y from the robot's right side, sees the arm from the side: from behind
    it (along +x) the arm hides the middle of the workspace. 40° down rather than 45° keeps a
    block right behind the gripper's start pose visible under its fingers. The arm's input map
    follows the heading (:func:`view_heading_deg`, :func:`app.input.mapping.arm_action`), so
    "forward" still moves the gripper away from the participant.
    """

    azimuth_deg: float = ARM_VIEW_AZIMUTH_DEG
    elevation_deg: float = ARM_VIEW_ELEVATION_DEG
    fov_deg: float = 40.0
    aspect: float = 1.2
    margin: float = 0.04
    headroom: float = 0.5

    def __post_init__(self) -> None:
        if not (-180.0 <= self.azimuth_deg <= 180.0 and 5.0 <= self.elevation_deg <= 85.0):
            raise ValueError("azimuth must be in [-180, 180] and elevation in [5, 85] degrees")
        if not (10.0 <= self.fov_deg <= 120.0 and self.aspect > 0 and 0 <= self.margin < 0.5):
            raise ValueError("fov must be 10-120 degrees, aspect > 0 and margin in [0, 0.5)")
        if not 0.0 <= self.headroom < 10.0:
            raise ValueError("headroom must be in [0, 10) m")

    def direction(self) -> np.ndarray:
        """The unit view direction (camera towards the look-at point)."""
        return np.array(view_direction(self.azimuth_deg, self.elevation_deg))

    def fits(self, position: np.ndarray, look_at: np.ndarray, points: np.ndarray) -> bool:
        """Whether every point of ``points`` (K, 3) is in view, inside the margin."""
        fwd = look_at - position
        fwd = fwd / np.linalg.norm(fwd)
        right = np.cross(fwd, (0.0, 0.0, 1.0))
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        v = np.asarray(points, dtype=np.float64) - position
        depth = v @ fwd
        if np.any(depth <= 0.05):
            return False
        t = math.tan(math.radians(self.fov_deg) / 2) * (1.0 - self.margin)
        return bool(
            np.all(np.abs(v @ up) <= t * depth)
            and np.all(np.abs(v @ right) <= self.aspect * t * depth)
        )

    def camera(self, scene: SceneDescription) -> dict[str, Any] | None:
        """The fixed camera (``SceneDescription.camera`` form) for ``scene``; ``None`` without
        a table (:func:`table_top`)."""
        bounds = table_top(scene)
        if bounds is None:
            return None
        lo, hi = bounds
        top = float(hi[2])
        look = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, top + self.headroom / 2])
        rect = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        points = np.concatenate(
            [np.c_[rect, np.full(4, top)], np.c_[rect, np.full(4, top + self.headroom)]]
        )
        d = self.direction()
        near, far = 0.05, 1.0
        while not self.fits(look - far * d, look, points):
            near, far = far, 2.0 * far
            if far > 1e4:
                raise SceneBuildError("the table cannot be framed (degenerate size)")
        for _ in range(40):  # bisect the smallest distance that fits
            mid = 0.5 * (near + far)
            near, far = (mid, far) if not self.fits(look - mid * d, look, points) else (near, mid)
        pos = look - (far + 1e-3) * d  # 1 mm out: still fits once rounded
        return {
            "mode": "fixed",
            "position": tuple(round(float(x), 4) for x in pos),
            "look_at": tuple(round(float(x), 4) for x in look),
            "up": (0.0, 0.0, 1.0),
            "fov_deg": float(self.fov_deg),
        }


def view_heading_deg(camera: dict[str, Any]) -> float:
    """The heading (degrees from +x about +z) of a fixed camera's view; 0 for any other mode
    or a camera looking straight down."""
    if camera.get("mode", "fixed") != "fixed":
        return 0.0
    d = np.asarray(camera.get("look_at", (0.0, 0.0, 0.0)), dtype=np.float64) - np.asarray(
        camera.get("position", (0.0, 0.0, 0.0)), dtype=np.float64
    )
    if d.shape != (3,) or not np.all(np.isfinite(d)) or math.hypot(d[0], d[1]) < 1e-9:
        return 0.0
    return math.degrees(math.atan2(d[1], d[0]))
