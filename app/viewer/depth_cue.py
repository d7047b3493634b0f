"""A depth cue for the arm: where the gripper is above the table.

From one fixed camera a participant cannot tell how high the gripper is, nor how far from a
block or a drawer. :class:`DepthCue` draws, in the viewer only (the simulation and its
observations never see it), a dark disc on the table straight under the scene's steered point
(:class:`~sim.scene.ToolPoint`: the end effector between the fingers) and a thin line dropping
from that point to the disc: the disc says where in x and y the gripper is over the table, the
line's length how high. It follows the tool body's pose on every batch the view applies.
"""

from __future__ import annotations

import numpy as np
import viser

from app.viewer.cameras import table_top
from app.viewer.geometry import quat_rotate
from sim.scene import SceneDescription

CUE_ROOT = "/disco_cue"
CUE_RGB = (25, 25, 30)
DISC_RADIUS = 0.022  # metres: about the fingers' span
DISC_HEIGHT = 0.002
DISC_OPACITY = 0.6
LIFT = 0.0015  # above the table top, so the disc is never inside it
LINE_WIDTH = 2.0  # pixels


class DepthCue:
    """The disc and the drop line of one scene; build with :meth:`build` (None: the scene has
    no steered point or no table)."""

    def __init__(
        self,
        server: viser.ViserServer,
        body: str,
        offset: np.ndarray,
        table_z: float,
    ) -> None:
        self.body = body
        self.offset = offset
        self.z = float(table_z) + LIFT
        self.point: np.ndarray | None = None  # the tool point last followed (world)
        sc = server.scene
        self.disc = sc.add_cylinder(
            f"{CUE_ROOT}/disc",
            radius=DISC_RADIUS,
            height=DISC_HEIGHT,
            color=CUE_RGB,
            opacity=DISC_OPACITY,
            position=(0.0, 0.0, self.z),
            cast_shadow=False,
            visible=False,  # until the first pose
        )
        self.line = sc.add_line_segments(
            f"{CUE_ROOT}/drop",
            np.zeros((1, 2, 3), dtype=np.float32),
            colors=CUE_RGB,
            thickness=LINE_WIDTH,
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
        offset = np.asarray(tool.offset, dtype=np.float64)
        return cls(server, tool.body, offset, float(bounds[1][2]))

    def follow(self, pos: np.ndarray, quat: np.ndarray) -> None:
        """Move the cue under the tool point of a tool body at ``pos`` / ``quat`` (world)."""
        point = pos + quat_rotate(quat, self.offset)
        x, y, z = (float(v) for v in point)
        self.disc.position = (x, y, self.z)
        foot = (x, y, self.z)
        top = (x, y, max(z, self.z))
        self.line.points = np.array([[top, foot]], dtype=np.float32)
        if self.point is None:
            self.disc.visible = True
            self.line.visible = True
        self.point = point
