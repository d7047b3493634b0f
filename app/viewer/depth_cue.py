"""A depth cue for the arm: what is straight under the gripper, and how far down.

From one fixed camera a participant cannot tell how high the gripper is, nor how far above a
block or a drawer. :class:`DepthCue` draws, in the viewer only (the simulation and its
observations never see it), a dark disc on the first surface straight under the scene's
steered point (:class:`~sim.scene.ToolPoint`: the end effector between the fingers) and a thin
line dropping from that point to the disc (a light rim keeps the disc visible on a dark
object): the disc says where in x and y the gripper is (on
the table, or on the top of the block or the cabinet it is over), the line's length how high
above it.

The surfaces are the tops of the scene's upright boxes (the table, the blocks, the cabinet's
and the drawers' panels, the objects; the robot is drawn with meshes and is never one), posed
from the batch just applied, so a block that moved carries its top along; the table is the
floor of the search. It follows the tool body's pose on every batch the view applies.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import viser

from app.viewer.cameras import table_top
from app.viewer.geometry import quat_rotate, unit_quat
from sim.scene import SceneDescription

CUE_ROOT = "/disco_cue"
CUE_RGB = (20, 20, 26)
DISC_RADIUS = 0.03  # metres: a little wider than the fingers' span
DISC_HEIGHT = 0.002
DISC_OPACITY = 0.7
LIFT = 0.0015  # above the surface, so the disc is never inside it
LINE_PX = 3.0  # the drop line's width on screen
RING_RGB = (240, 240, 235)  # the disc's rim: the disc shows on a dark object too
RING_PX = 2.0
RING_SEGMENTS = 32
UPRIGHT = 0.99  # a box axis this close to vertical makes the box a surface


def _matrix(q: np.ndarray) -> np.ndarray:
    return np.column_stack([quat_rotate(q, e) for e in np.eye(3)])


class DepthCue:
    """The disc and the drop line of one scene; build with :meth:`build` (None: the scene has
    no steered point or no table)."""

    def __init__(
        self,
        server: viser.ViserServer,
        body: str,
        offset: np.ndarray,
        table_z: float,
        supports: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]],
    ) -> None:
        self.body = body
        self.offset = offset
        self.table_z = float(table_z)
        self.supports = supports  # (body, geom position, geom rotation, half sizes) per box
        self.point: np.ndarray | None = None  # the tool point last followed (world)
        self.surface_z = self.table_z  # the height the disc lies at now
        sc = server.scene
        self.disc = sc.add_cylinder(
            f"{CUE_ROOT}/disc",
            radius=DISC_RADIUS,
            height=DISC_HEIGHT,
            color=CUE_RGB,
            opacity=DISC_OPACITY,
            position=(0.0, 0.0, self.table_z + LIFT),
            cast_shadow=False,
            visible=False,  # until the first pose
        )
        angle = np.linspace(0.0, 2.0 * np.pi, RING_SEGMENTS + 1)
        rim = np.column_stack(
            [DISC_RADIUS * np.cos(angle), DISC_RADIUS * np.sin(angle), np.full_like(angle, LIFT)]
        )
        self.ring = sc.add_line_segments(  # a child of the disc: it moves with it
            f"{CUE_ROOT}/disc/rim",
            np.stack([rim[:-1], rim[1:]], axis=1).astype(np.float32),
            colors=RING_RGB,
            thickness=RING_PX,
            thickness_units="screen",
        )
        self.line = sc.add_line_segments(
            f"{CUE_ROOT}/drop",
            np.zeros((1, 2, 3), dtype=np.float32),
            colors=CUE_RGB,
            thickness=LINE_PX,
            thickness_units="screen",
            visible=False,
        )

    @classmethod
    def build(cls, server: viser.ViserServer, scene: SceneDescription) -> DepthCue | None:
        """The cue for ``scene``'s tool point over its table, if it has both."""
        tool = scene.tool
        bounds = table_top(scene)
        if tool is None or bounds is None or tool.body not in {b.name for b in scene.bodies}:
            return None
        supports = []
        for body in scene.bodies:
            if body.name == tool.body:
                continue
            for g in body.geoms:
                quat = unit_quat(g.quat)
                if g.kind != "box" or len(g.size) != 3 or quat is None:
                    continue
                half = np.abs(np.asarray(g.size, dtype=np.float64))
                supports.append((body.name, np.asarray(g.pos, dtype=np.float64), quat, half))
        offset = np.asarray(tool.offset, dtype=np.float64)
        return cls(server, tool.body, offset, float(bounds[1][2]), supports)

    def surface(self, point: np.ndarray, poses: Mapping[str, Any]) -> float:
        """The height of the highest upright box top under ``point`` and below it (the table at
        least); ``poses``: body name → (position, quaternion), bodies without one are left
        out."""
        best = self.table_z
        for name, gpos, gquat, half in self.supports:
            pose = poses.get(name)
            if pose is None:
                continue
            bpos, bquat = pose
            centre = bpos + quat_rotate(bquat, gpos)
            r = _matrix(bquat) @ _matrix(gquat)
            up = int(np.argmax(np.abs(r[2])))
            if abs(r[2, up]) < UPRIGHT:
                continue  # a tilted box (a block tipped over): no flat top to show
            top = float(centre[2] + half[up])
            if top <= best or top > float(point[2]):
                continue
            local = r.T @ (point - centre)
            if all(abs(local[i]) <= half[i] for i in range(3) if i != up):
                best = top
        return best

    def follow(self, pos: np.ndarray, quat: np.ndarray, poses: Mapping[str, Any]) -> None:
        """Move the cue under the tool point of a tool body at ``pos`` / ``quat`` (world),
        onto the surface under it among ``poses`` (see :meth:`surface`)."""
        point = pos + quat_rotate(quat, self.offset)
        z = self.surface(point, poses)
        x, y, top = (float(v) for v in point)
        foot = (x, y, z + LIFT)
        self.disc.position = foot
        self.line.points = np.array([[(x, y, max(top, foot[2])), foot]], dtype=np.float32)
        if self.point is None:
            self.disc.visible = True
            self.line.visible = True
        self.point, self.surface_z = point, z
