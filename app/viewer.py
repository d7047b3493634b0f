"""The viser side of a session: build a :class:`~sim.scene.SceneDescription` once, stream poses.

:class:`SceneView` turns every body of a renderer-neutral scene into a viser frame (one node per
body, named ``/disco/<body>``) with its geoms as children, keeps the handles, and on
:meth:`SceneView.update` moves only the bodies whose pose changed, inside ``server.atomic()`` so
a client applies one frame's poses together. Geoms: ``box`` / ``sphere`` / ``cylinder`` map to
viser primitives; ``capsule`` and ``plane`` become generated meshes; ``mesh`` goes to
``add_mesh_simple``; ``polygon`` is triangulated (ear clipping) into a flat two-sided mesh, so
road surfaces render; ``polyline`` becomes line segments. An alpha below 1 becomes opacity.

Camera per client: ``{"mode": "fixed", "position", "look_at", "up", "fov_deg"}`` is applied
when a client connects; ``{"mode": "chase", "body": name}`` follows that body from behind and
above (:class:`ChaseCamera`), smoothed per update, and is pushed to every connected client.
A scene with a fixed camera and a table (the Panda tasks) is shown from :class:`TableCamera`
instead: computed from the table geom, the whole table and the arm's workspace above it in view,
from the robot's right side, 40° down (:meth:`SceneView.heading_deg` tells the input map which
way "forward" is).

Goal marker (optional): geoms named ``<prefix><goal>`` (the intersection's ``exit:<goal>``) are
shown in a highlight colour and the other ``<prefix>*`` geoms are hidden; see
:meth:`SceneView.set_goal`.

:class:`LiveViewer` is one viser server per session, bound to 127.0.0.1 on a free port, no share
button; the FastAPI app reaches it through :mod:`app.proxy`.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import numpy as np
import viser

from sim.scene import Body, Geom, Poses, SceneDescription

log = logging.getLogger(__name__)

ROOT = "/disco"
GOAL_RGB = (40, 230, 90)
GROUND_RGB = (78, 92, 74)
DEFAULT_LINE_THICKNESS = 0.15  # metres: a road marking
_POSE_ATOL = 1e-6

GeomHandle = (
    viser.BoxHandle
    | viser.IcosphereHandle
    | viser.CylinderHandle
    | viser.MeshHandle
    | viser.LineSegmentsHandle
)


class SceneBuildError(ValueError):
    """A geom or body that cannot be drawn (bad kind, size or vertex array)."""


# ----------------------------------------------------------------------------- geometry helpers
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


def _rgb(rgba: Iterable[float]) -> tuple[int, int, int]:
    c = [float(x) for x in rgba]
    if len(c) not in (3, 4) or not all(math.isfinite(x) for x in c):
        raise SceneBuildError(f"rgba must be 3 or 4 finite numbers, got {c}")
    return tuple(int(round(255 * min(max(x, 0.0), 1.0))) for x in c[:3])  # type: ignore[return-value]


def _opacity(rgba: tuple[float, ...]) -> float | None:
    a = float(rgba[3]) if len(rgba) > 3 else 1.0
    return None if a >= 0.999 else max(0.0, a)


def _node_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text) or "_"


def _unit_quat(q: Any) -> np.ndarray | None:
    a = np.asarray(q, dtype=np.float64).reshape(-1)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        return None
    n = float(np.linalg.norm(a))
    return None if n < 1e-9 else a / n


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r @ v


# ----------------------------------------------------------------------------- camera
@dataclass
class ChaseCamera:
    """Follow a body from behind and above; ``smoothing`` is the share of the old camera kept
    per update (0 = rigidly attached; the lag's time constant is ``-dt / ln(smoothing)``, so the
    default 0.7 at 10 Hz updates is about 0.28 s)."""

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
        fwd = _quat_rotate(quat, np.array([1.0, 0.0, 0.0]))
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
            quat = _unit_quat(g.quat)
            signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
            corners = signs * half
            if quat is not None:
                corners = np.array([_quat_rotate(quat, c) for c in corners])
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
    follows the heading (:func:`view_heading_deg`, :func:`app.input.arm_action`), so "forward"
    still moves the gripper away from the participant.
    """

    azimuth_deg: float = 90.0
    elevation_deg: float = 40.0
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
        a, e = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), -math.sin(e)])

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


@dataclass
class BodyHandles:
    """The viser nodes of one body: its frame (moved per update) and its geoms."""

    name: str
    static: bool
    frame: viser.FrameHandle
    geoms: dict[str, GeomHandle] = field(default_factory=dict)
    last_pos: np.ndarray | None = None
    last_quat: np.ndarray | None = None


# ----------------------------------------------------------------------------- the bridge
class SceneView:
    """Build ``scene`` in ``server`` once; :meth:`update` streams poses (thread-safe).

    Args:
        server: a running viser server.
        scene: the task's scene.
        goal: optional goal to mark (see :meth:`set_goal`).
        goal_prefix: name prefix of the goal-marker geoms (``exit:`` for the intersection).
        line_thickness: polyline thickness in metres when a polyline geom gives no ``size``.
        chase: chase-camera parameters (used when the scene camera's mode is ``chase``).
        table_camera: a scene with a fixed camera and a table (:func:`table_top`; the Panda
            tasks) is shown from :meth:`TableCamera.camera` instead — the whole table in view;
            ``None`` keeps the scene's own camera.
        ground: add a ground quad under the scene; ``None`` = only if the scene has no plane.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        scene: SceneDescription,
        *,
        goal: str | None = None,
        goal_prefix: str = "exit:",
        line_thickness: float = DEFAULT_LINE_THICKNESS,
        chase: ChaseCamera | None = None,
        table_camera: TableCamera | None = TableCamera(),
        ground: bool | None = None,
    ) -> None:
        if not isinstance(scene, SceneDescription):
            raise TypeError(f"scene must be a SceneDescription, got {type(scene).__name__}")
        if not (line_thickness > 0 and math.isfinite(line_thickness)):
            raise ValueError(f"line_thickness must be > 0, got {line_thickness}")
        self.server = server
        self.scene = scene
        self.goal_prefix = goal_prefix
        self.line_thickness = float(line_thickness)
        self.chase = chase if chase is not None else ChaseCamera()
        self.bodies: dict[str, BodyHandles] = {}
        self.goal: str | None = None
        self.updates = 0
        self.rejected: dict[str, int] = {}  # body name -> poses skipped (unknown / non-finite)
        self._lock = threading.Lock()
        self._marker_colors: dict[tuple[str, str], tuple[Any, Any]] = {}  # colour, opacity
        self._cam: tuple[np.ndarray, np.ndarray] | None = None  # smoothed chase camera
        camera = scene.camera
        if table_camera is not None and (camera or {}).get("mode", "fixed") == "fixed":
            camera = table_camera.camera(scene) or camera
        self._camera = self._check_camera(camera)
        names = [b.name for b in scene.bodies]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise SceneBuildError(f"duplicate body names: {dupes}")
        if self._camera["mode"] == "chase" and self._camera["body"] not in names:
            raise SceneBuildError(f"chase camera follows unknown body {self._camera['body']!r}")
        server.scene.set_up_direction("+z")
        with server.atomic():
            if ground or (ground is None and not self._has_plane()):
                self._add_ground()
            for body in scene.bodies:
                self.bodies[body.name] = self._build_body(body)
        if goal is not None:
            self.set_goal(goal)
        self._apply_initial_camera()
        server.on_client_connect(self._on_connect)

    # --- building
    @staticmethod
    def _check_camera(camera: dict) -> dict[str, Any]:
        cam = dict(camera or {})
        mode = cam.get("mode", "fixed")
        if mode == "chase":
            if not isinstance(cam.get("body"), str):
                raise SceneBuildError("a chase camera needs 'body': <body name>")
            return cam
        if mode != "fixed":
            raise SceneBuildError(f"unknown camera mode {mode!r}; expected 'fixed' or 'chase'")
        cam["mode"] = "fixed"
        for key, default in (("position", (3.0, -3.0, 2.5)), ("look_at", (0.0, 0.0, 0.0))):
            v = np.asarray(cam.get(key, default), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise SceneBuildError(f"camera {key} must be 3 finite numbers, got {cam.get(key)}")
            cam[key] = v
        cam["up"] = np.asarray(cam.get("up", (0.0, 0.0, 1.0)), dtype=np.float64)
        if np.allclose(cam["position"], cam["look_at"]):
            raise SceneBuildError("camera position equals look_at")
        return cam

    def _has_plane(self) -> bool:
        return any(g.kind == "plane" for b in self.scene.bodies for g in b.geoms)

    def _add_ground(self) -> None:
        pts = [
            np.asarray(g.vertices, dtype=np.float64)[:, :2]
            for b in self.scene.bodies
            for g in b.geoms
            if g.vertices is not None and len(g.vertices)
        ]
        if pts:
            allp = np.concatenate(pts)
            lo, hi = allp.min(axis=0) - 60.0, allp.max(axis=0) + 60.0
        else:
            lo, hi = np.array([-50.0, -50.0]), np.array([50.0, 50.0])
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        v, f = plane_mesh(float(half[0]), float(half[1]))
        self.server.scene.add_mesh_simple(
            f"{ROOT}_ground",
            v,
            f,
            color=GROUND_RGB,
            side="double",
            position=(float(centre[0]), float(centre[1]), -0.05),
            cast_shadow=False,
        )

    def _build_body(self, body: Body) -> BodyHandles:
        if not isinstance(body, Body):
            raise SceneBuildError(f"scene bodies must be Body, got {type(body).__name__}")
        path = f"{ROOT}/{_node_name(body.name)}"
        frame = self.server.scene.add_frame(path, show_axes=False)
        handles = BodyHandles(body.name, bool(body.static), frame)
        for k, geom in enumerate(body.geoms):
            label = geom.name or f"{geom.kind}{k}"
            node = f"{path}/{k}_{_node_name(label)}"
            try:
                handles.geoms[label if label not in handles.geoms else f"{label}#{k}"] = (
                    self._build_geom(node, geom)
                )
            except SceneBuildError as exc:
                raise SceneBuildError(f"body {body.name!r}, geom {k} ({label!r}): {exc}") from None
            except (TypeError, ValueError, AssertionError) as exc:
                raise SceneBuildError(
                    f"body {body.name!r}, geom {k} ({label!r}): cannot draw {geom.kind}: {exc}"
                ) from None
        return handles

    def _build_geom(self, node: str, g: Geom) -> GeomHandle:
        sc = self.server.scene
        color = _rgb(g.rgba)
        opacity = _opacity(tuple(g.rgba))
        pos = tuple(float(x) for x in g.pos)
        quat = _unit_quat(g.quat)
        if len(pos) != 3 or not all(math.isfinite(x) for x in pos) or quat is None:
            raise SceneBuildError("pos must be 3 finite numbers and quat a non-zero quaternion")
        pose = {"position": pos, "wxyz": tuple(float(x) for x in quat)}
        size = tuple(float(s) for s in g.size)
        if not all(math.isfinite(s) for s in size):
            raise SceneBuildError(f"size must be finite, got {size}")

        def need(n: int) -> None:
            if len(size) < n or any(s < 0 for s in size[:n]):
                raise SceneBuildError(f"{g.kind} needs {n} non-negative size values, got {size}")

        if g.kind == "box":
            need(3)
            dims = (2 * size[0], 2 * size[1], 2 * size[2])
            return sc.add_box(node, color=color, dimensions=dims, opacity=opacity, **pose)
        if g.kind == "sphere":
            need(1)
            return sc.add_icosphere(node, radius=size[0], color=color, opacity=opacity, **pose)
        if g.kind == "cylinder":
            need(2)
            return sc.add_cylinder(
                node, radius=size[0], height=2 * size[1], color=color, opacity=opacity, **pose
            )
        if g.kind == "capsule":
            need(2)
            v, f = capsule_mesh(size[0], size[1])
            return sc.add_mesh_simple(node, v, f, color=color, opacity=opacity, **pose)
        if g.kind == "plane":
            hx = size[0] if len(size) > 0 and size[0] > 0 else 50.0
            hy = size[1] if len(size) > 1 and size[1] > 0 else hx
            v, f = plane_mesh(hx, hy)
            return sc.add_mesh_simple(
                node, v, f, color=color, opacity=opacity, side="double", cast_shadow=False, **pose
            )
        if g.kind == "mesh":
            v = self._vertices(g, 3)
            f = np.asarray(g.faces if g.faces is not None else [], dtype=np.int64)
            if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
                raise SceneBuildError(f"mesh faces must be (F >= 1, 3), got shape {f.shape}")
            if f.min() < 0 or f.max() >= len(v):
                raise SceneBuildError(f"mesh face index out of range [0, {len(v)})")
            return sc.add_mesh_simple(
                node,
                v.astype(np.float32),
                f.astype(np.uint32),
                color=color,
                opacity=opacity,
                **pose,
            )
        if g.kind == "polygon":
            v = self._vertices(g, 3)
            f = triangulate_polygon(v)
            return sc.add_mesh_simple(
                node,
                v.astype(np.float32),
                f,
                color=color,
                opacity=opacity,
                side="double",
                cast_shadow=False,
                **pose,
            )
        if g.kind == "polyline":
            v = self._vertices(g, 2)
            segments = np.stack([v[:-1], v[1:]], axis=1).astype(np.float32)
            thickness = size[0] if size and size[0] > 0 else self.line_thickness
            return sc.add_line_segments(node, segments, colors=color, thickness=thickness, **pose)
        raise SceneBuildError(f"unknown geom kind {g.kind!r}")

    @staticmethod
    def _vertices(g: Geom, at_least: int) -> np.ndarray:
        if g.vertices is None:
            raise SceneBuildError(f"{g.kind} needs vertices")
        v = np.asarray(g.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < at_least:
            raise SceneBuildError(
                f"{g.kind} vertices must be (K >= {at_least}, 3), got shape {v.shape}"
            )
        if not np.all(np.isfinite(v)):
            raise SceneBuildError(f"{g.kind} vertices must be finite")
        return v

    # --- goal marker
    def marker_geoms(self) -> dict[str, GeomHandle]:
        """Goal-marker geoms by goal name (geoms whose name starts with ``goal_prefix``)."""
        out: dict[str, GeomHandle] = {}
        for body in self.bodies.values():
            for label, h in body.geoms.items():
                if self.goal_prefix and label.startswith(self.goal_prefix):
                    out[label[len(self.goal_prefix) :]] = h
        return out

    def set_goal(
        self, goal: str | None, rgb: tuple[int, int, int] = GOAL_RGB, opacity: float = 0.8
    ) -> None:
        """Show the marker of ``goal`` in ``rgb`` at ``opacity`` and hide the other markers;
        ``None`` shows all markers as the scene drew them. Unknown goal → ``ValueError``."""
        markers = self.marker_geoms()
        if goal is not None and goal not in markers:
            raise ValueError(f"no marker for goal {goal!r}; markers: {sorted(markers)}")
        with self._lock, self.server.atomic():
            for name, h in markers.items():
                key = (self.goal_prefix, name)
                if key not in self._marker_colors and hasattr(h, "color"):
                    self._marker_colors[key] = (tuple(h.color), getattr(h, "opacity", None))
                look = self._marker_colors.get(key)
                if goal is None:
                    h.visible = True
                    if look is not None:
                        h.color, h.opacity = look  # type: ignore[union-attr]
                elif name == goal:
                    h.visible = True
                    if look is not None:
                        h.color, h.opacity = rgb, opacity  # type: ignore[union-attr]
                else:
                    h.visible = False
            self.goal = goal

    # --- streaming
    def update(self, poses: Poses) -> int:
        """Move every body whose pose changed (one atomic batch); returns how many moved.

        Never raises on bad poses: an unknown body, a wrong shape or a non-finite value skips
        that body and is counted in :attr:`rejected`.
        """
        moved = 0
        try:
            items = list(poses.items())
        except AttributeError:
            self.rejected["<not a dict>"] = self.rejected.get("<not a dict>", 0) + 1
            return 0
        with self._lock, self.server.atomic():
            for name, pose in items:
                h = self.bodies.get(name)
                pq = self._check_pose(pose)
                if h is None or pq is None:
                    key = str(name)
                    if key not in self.rejected:
                        log.warning(
                            "skipping pose of %r (%s)",
                            key,
                            "unknown body" if h is None else "bad pose",
                        )
                    self.rejected[key] = self.rejected.get(key, 0) + 1
                    continue
                pos, quat = pq
                if (
                    h.last_pos is not None
                    and h.last_quat is not None
                    and np.allclose(pos, h.last_pos, atol=_POSE_ATOL, rtol=0)
                    and np.allclose(quat, h.last_quat, atol=_POSE_ATOL, rtol=0)
                ):
                    continue
                h.frame.position = pos
                h.frame.wxyz = quat
                h.last_pos, h.last_quat = pos, quat
                moved += 1
            if self._camera["mode"] == "chase":
                self._update_chase()
        self.updates += 1
        return moved

    @staticmethod
    def _check_pose(pose: Any) -> tuple[np.ndarray, np.ndarray] | None:
        try:
            p, q = pose
            pos = np.array(p, dtype=np.float64).reshape(-1)  # a copy: callers may reuse theirs
        except (TypeError, ValueError):
            return None
        quat = _unit_quat(q)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)) or quat is None:
            return None
        return pos, quat

    # --- camera
    @property
    def camera(self) -> dict[str, Any]:
        """The camera clients are given (the table camera where it replaced the scene's)."""
        return dict(self._camera)

    def heading_deg(self) -> float:
        """The fixed camera's view heading (:func:`view_heading_deg`; 0 for a chase camera)."""
        return view_heading_deg(self._camera)

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The camera (position, look-at) that clients are being given now."""
        if self._camera["mode"] == "fixed":
            return self._camera["position"], self._camera["look_at"]
        if self._cam is None:  # no pose yet: look at the origin, do not start smoothing here
            h = self.bodies[self._camera["body"]]
            pos = h.last_pos if h.last_pos is not None else np.zeros(3)
            quat = h.last_quat if h.last_quat is not None else np.array([1.0, 0, 0, 0])
            return self.chase.target(pos, quat)
        return self._cam

    def _update_chase(self) -> None:
        h = self.bodies[self._camera["body"]]
        if h.last_pos is None or h.last_quat is None:
            return
        cam, look = self.chase.target(h.last_pos, h.last_quat)
        jump = 2.0 * (self.chase.distance + self.chase.look_ahead + self.chase.height)
        if self._cam is None or float(np.linalg.norm(look - self._cam[1])) > jump:
            self._cam = (cam, look)  # first pose, or a reset teleported the body: snap
        else:
            s = self.chase.smoothing
            self._cam = (s * self._cam[0] + (1 - s) * cam, s * self._cam[1] + (1 - s) * look)
        for client in self.server.get_clients().values():
            try:
                self._set_client_camera(client)
            except Exception:  # a client leaving mid-update must not break the loop
                log.debug("camera update failed for client %s", client.client_id, exc_info=True)

    def _apply_initial_camera(self) -> None:
        ic = self.server.initial_camera
        pos, look = self.camera_pose()
        ic.position = tuple(float(x) for x in pos)
        ic.look_at = tuple(float(x) for x in look)
        if self._camera["mode"] == "fixed":
            ic.up = tuple(float(x) for x in self._camera["up"])
            if "fov_deg" in self._camera:
                ic.fov = math.radians(float(self._camera["fov_deg"]))

    def _on_connect(self, client: viser.ClientHandle) -> None:
        try:
            with self._lock:
                self._set_client_camera(client, first=True)
        except Exception:  # a client that left already, etc.: never kill the server thread
            log.exception("could not set the camera of client %s", client.client_id)

    def _set_client_camera(self, client: viser.ClientHandle, first: bool = False) -> None:
        pos, look = self.camera_pose()
        try:
            with client.atomic():
                if first:
                    up = self._camera.get("up", (0.0, 0.0, 1.0))
                    client.camera.up_direction = tuple(float(x) for x in up)
                    if "fov_deg" in self._camera:
                        client.camera.fov = math.radians(float(self._camera["fov_deg"]))
                client.camera.position = tuple(float(x) for x in pos)
                client.camera.look_at = tuple(float(x) for x in look)
        except (AssertionError, ValueError) as exc:  # camera state not known yet / degenerate
            log.debug("camera not set for client %s: %s", client.client_id, exc)


# ----------------------------------------------------------------------------- one server
def _rss_bytes() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


class LiveViewer:
    """One viser server for one session, on 127.0.0.1 and a free port; use :meth:`start`."""

    def __init__(self, server: viser.ViserServer, view: SceneView, start_s: float) -> None:
        self.server = server
        self.view = view
        self.start_s = start_s
        self._stopped = False

    @classmethod
    def start(
        cls,
        scene: SceneDescription,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        dark_mode: bool = False,
        goal: str | None = None,
        shadows: bool = True,
        show_panel: bool = False,
        **view_kwargs: Any,
    ) -> LiveViewer:
        """Start a server (no share button, no logo) and build ``scene`` in it.

        ``shadows=False`` turns off the default lights' shadows (much cheaper for software
        WebGL); ``show_panel=False`` minimises viser's control panel (participants need none).
        """
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {port}")
        t0 = time.perf_counter()
        server = viser.ViserServer(host=host, port=port, verbose=False)
        try:
            server.gui.configure_theme(
                dark_mode=dark_mode,
                show_logo=False,
                show_share_button=False,
                control_layout="floating",
            )
            server.scene.configure_default_lights(enabled=True, cast_shadow=shadows)
            if not show_panel:
                server.gui.main_panel.minimize()
            view = SceneView(server, scene, goal=goal, **view_kwargs)
        except BaseException:
            server.stop()
            raise
        return cls(server, view, time.perf_counter() - t0)

    @property
    def port(self) -> int:
        """The bound port (what the proxy's ``resolve`` returns)."""
        return int(self.server.get_port())

    @property
    def running(self) -> bool:
        return not self._stopped

    def update(self, poses: Poses) -> int:
        """See :meth:`SceneView.update`."""
        return self.view.update(poses)

    def set_goal(self, goal: str | None) -> None:
        """See :meth:`SceneView.set_goal`."""
        self.view.set_goal(goal)

    def stop(self) -> None:
        """Stop the server (idempotent); connected clients are disconnected."""
        if not self._stopped:
            self._stopped = True
            self.server.stop()

    def __enter__(self) -> LiveViewer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


def bench_viewer(task: str = "intersection", *, viewers: int = 3, seconds: float = 1.0) -> dict:
    """Start ``viewers`` servers for ``task`` (kept running together), then push pose updates
    in which every body moves for ``seconds``, without a client and with one raw websocket
    client (it registers a camera, as a browser does, and drains every frame)."""
    import msgspec
    from viser import _messages
    from websockets.sync.client import connect

    from sim.tasks import make_env

    env = make_env(task)
    env.reset(seed=0)
    scene, poses = env.scene(), env.poses()
    threads0, rss0 = threading.active_count(), _rss_bytes()
    started = [LiveViewer.start(scene) for _ in range(viewers)]
    out: dict[str, Any] = {
        "task": task,
        "viewers": viewers,
        "start_s": [round(v.start_s, 4) for v in started],
        "rss_per_viewer_mib": round((_rss_bytes() - rss0) / 2**20 / viewers, 2),
        "threads_per_viewer": (threading.active_count() - threads0) / viewers,
    }
    for v in started[1:]:
        v.stop()
    viewer = started[0]

    def pump(label: str) -> None:
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            shift = 1e-3 * (n + 1)
            viewer.update({k: (p + shift, q) for k, (p, q) in poses.items()})
            n += 1
        out[label] = round(n / (time.perf_counter() - t0), 1)

    pump("updates_per_s_no_client")
    camera = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(0.0, -5.0, 3.0),
        fov=1.0,
        near=0.01,
        far=1000.0,
        image_height=480,
        image_width=640,
        look_at=(0.0, 0.0, 0.0),
        up_direction=(0.0, 0.0, 1.0),
    )
    received = [0, 0]
    ws = connect(
        f"ws://127.0.0.1:{viewer.port}/",
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        max_size=None,
    )

    def drain() -> None:
        try:
            while True:
                frame = ws.recv()
                received[0] += 1
                received[1] += len(frame)
        except Exception:
            return

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
    deadline = time.monotonic() + 10.0
    while not viewer.server.get_clients() and time.monotonic() < deadline:
        time.sleep(0.01)
    frames0, bytes0, t0 = received[0], received[1], time.perf_counter()
    pump("updates_per_s_one_client")
    dt = time.perf_counter() - t0
    out["client_frames_per_s"] = round((received[0] - frames0) / dt, 1)
    out["client_kib_per_s"] = round((received[1] - bytes0) / dt / 1024, 1)
    ws.close()
    viewer.stop()
    reader.join(5)
    return out
