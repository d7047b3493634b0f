"""The scene in a viser server: build a :class:`~sim.scene.SceneDescription` once, stream poses.

:class:`SceneView` turns every body of a renderer-neutral scene into a viser frame (one node per
body, named ``/disco/<body>``) with its geoms as children, keeps the handles
(:class:`BodyHandles`), and on :meth:`SceneView.update` moves only the bodies whose pose changed,
inside ``server.atomic()`` so a client applies one frame's poses together. Geoms: ``box`` /
``sphere`` / ``cylinder`` map to viser primitives; ``capsule`` and ``plane`` become generated
meshes; ``mesh`` goes to ``add_mesh_simple``; ``polygon`` is triangulated (ear clipping) into a
flat two-sided mesh, so road surfaces render; ``polyline`` becomes line segments. An alpha below
1 becomes opacity.

Camera per client (:mod:`app.viewer.cameras`): a fixed camera is applied when a client
connects; a chase camera follows its body (:class:`~app.viewer.cameras.ChaseCamera`), smoothed
per update, and is pushed to every connected client (:func:`~app.viewer.camera_moves.move_camera`:
the setters' messages without their orientation solve). A scene with a fixed camera and a table (the
Panda tasks) is shown from :class:`~app.viewer.cameras.TableCamera` instead
(:meth:`SceneView.heading_deg` tells the input map which way "forward" is).

Depth cue (optional, ``depth_cues=True``; the study's ``[view] depth_cues``): a disc on the surface
under the scene's steered point and a line dropping to it (:mod:`app.viewer.depth_cue`), moved
in every batch that moved a body.

Goal marker (optional): geoms named ``<prefix><goal>`` (the intersection's ``exit:<goal>``) are
shown in a highlight colour and the other ``<prefix>*`` geoms are hidden; see
:meth:`SceneView.set_goal`.
"""

from __future__ import annotations

import logging
import math
import re
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser

from app.viewer.camera_moves import move_camera
from app.viewer.cameras import ChaseCamera, TableCamera, view_heading_deg
from app.viewer.depth_cue import DepthCue
from app.viewer.geometry import (
    SceneBuildError,
    all_close,
    capsule_mesh,
    plane_mesh,
    triangulate_polygon,
    unit_quat,
)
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


@dataclass
class BodyHandles:
    """The viser nodes of one body: its frame (moved per update) and its geoms."""

    name: str
    static: bool
    frame: viser.FrameHandle
    geoms: dict[str, GeomHandle] = field(default_factory=dict)
    last_pos: np.ndarray | None = None
    last_quat: np.ndarray | None = None


class SceneView:
    """Build ``scene`` in ``server`` once; :meth:`update` streams poses (thread-safe).

    Args:
        server: a running viser server.
        scene: the task's scene.
        goal: optional goal to mark (see :meth:`set_goal`).
        goal_prefix: name prefix of the goal-marker geoms (``exit:`` for the intersection).
        line_thickness: polyline thickness in metres when a polyline geom gives no ``size``.
        chase: chase-camera parameters (used when the scene camera's mode is ``chase``).
        table_camera: a scene with a fixed camera and a table
            (:func:`~app.viewer.cameras.table_top`; the Panda tasks) is shown from
            :meth:`TableCamera.camera <app.viewer.cameras.TableCamera.camera>` instead — the
            whole table in view; ``None`` keeps the scene's own camera.
        ground: add a ground quad under the scene; ``None`` = only if the scene has no plane.
        depth_cues: draw the depth cue (:mod:`app.viewer.depth_cue`) where the scene has a
            steered point over a table; off unless asked (the study's ``[view] depth_cues``
            holds the default).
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
        depth_cues: bool = False,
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
            self.depth_cue = DepthCue.build(server, scene) if depth_cues else None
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
        quat = unit_quat(g.quat)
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
    def update(self, poses: Poses, share: float = 1.0) -> int:
        """Move every body whose pose changed (one atomic batch); returns how many moved.
        ``share``: the part of a control period this batch moves the view on by (a frame's
        intermediate batches: 1/k each), so the chase camera's lag is the same in seconds at
        any update rate.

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
                    and all_close(pos, h.last_pos, atol=_POSE_ATOL, rtol=0)
                    and all_close(quat, h.last_quat, atol=_POSE_ATOL, rtol=0)
                ):
                    continue
                h.frame.position = pos
                h.frame.wxyz = quat
                h.last_pos, h.last_quat = pos, quat
                moved += 1
            if moved and self.depth_cue is not None:
                self._follow_cue(self.depth_cue)
            if self._camera["mode"] == "chase":
                self._update_chase(share)
        self.updates += 1
        return moved

    def _follow_cue(self, cue: DepthCue) -> None:
        tool = self.bodies.get(cue.body)
        if tool is None or tool.last_pos is None or tool.last_quat is None:
            return
        poses = {
            h.name: (h.last_pos, h.last_quat)
            for h in self.bodies.values()
            if h.last_pos is not None and h.last_quat is not None
        }
        cue.follow(tool.last_pos, tool.last_quat, poses)

    @staticmethod
    def _check_pose(pose: Any) -> tuple[np.ndarray, np.ndarray] | None:
        try:
            p, q = pose
            pos = np.array(p, dtype=np.float64).reshape(-1)  # a copy: callers may reuse theirs
        except (TypeError, ValueError):
            return None
        quat = unit_quat(q)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)) or quat is None:
            return None
        return pos, quat

    # --- camera
    @property
    def camera(self) -> dict[str, Any]:
        """The camera clients are given (the table camera where it replaced the scene's)."""
        return dict(self._camera)

    def heading_deg(self) -> float:
        """The fixed camera's view heading (:func:`~app.viewer.cameras.view_heading_deg`; 0 for a
        chase camera)."""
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

    def _update_chase(self, share: float = 1.0) -> None:
        h = self.bodies[self._camera["body"]]
        if h.last_pos is None or h.last_quat is None:
            return
        cam, look = self.chase.target(h.last_pos, h.last_quat)
        jump = 2.0 * (self.chase.distance + self.chase.look_ahead + self.chase.height)
        if self._cam is None or float(np.linalg.norm(look - self._cam[1])) > jump:
            self._cam = (cam, look)  # first pose, or a reset teleported the body: snap
        else:
            s = self.chase.smoothing ** min(max(share, 0.0), 1.0)  # per control period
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
                if first or not move_camera(client, pos, look):  # the setters' messages
                    client.camera.position = tuple(float(x) for x in pos)
                    client.camera.look_at = tuple(float(x) for x in look)
        except (AssertionError, ValueError) as exc:  # camera state not known yet / degenerate
            log.debug("camera not set for client %s: %s", client.client_id, exc)
