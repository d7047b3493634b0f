"""Renderer-neutral scene description: what a viewer needs to draw any task without MuJoCo.

A scene is a list of bodies, each with geometries in the body frame; every frame the task reports
the world pose of each body by name. Quaternions are (w, x, y, z). Units are metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

GeomKind = Literal["box", "sphere", "cylinder", "capsule", "plane", "mesh", "polygon", "polyline"]


@dataclass
class Geom:
    """One drawable shape, posed in its body's frame.

    ``size`` follows MuJoCo's convention: box half-extents (3), sphere radius (1), cylinder and
    capsule (radius, half-length), plane half-extents (2). ``vertices``/``faces`` hold a mesh;
    ``vertices`` alone (K×3) hold a polygon (filled, planar) or a polyline.
    """

    kind: GeomKind
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    size: tuple[float, ...] = ()
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    name: str = ""


@dataclass
class Body:
    """A rigid body: a name (the key of its per-frame pose) and its geometries."""

    name: str
    geoms: list[Geom] = field(default_factory=list)
    static: bool = False  # static bodies never move; their pose is reported once


@dataclass(frozen=True)
class ToolPoint:
    """The point a task's user steers (the arm's end effector): a point fixed in ``body``'s
    frame, ``offset`` metres from its origin. A viewer marks it (its depth cue); the
    simulation never reads it."""

    body: str
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class SceneDescription:
    """Everything needed to build the view once; poses then stream with :class:`Poses`."""

    task: str
    bodies: list[Body]
    # e.g. {"mode": "fixed", "position": ..., "look_at": ...} or {"mode": "chase", "body": "car"}
    camera: dict = field(default_factory=dict)
    tool: ToolPoint | None = None  # the steered point, where there is one (the arm's tasks)


# Per-frame poses: body name -> (position (3,), quaternion wxyz (4,)).
Poses = dict[str, tuple[np.ndarray, np.ndarray]]


@dataclass
class ViewFrames:
    """One control frame's pose batches for a viewer, oldest first, the frame's end last.

    Batch ``i`` shows the world ``i + 1`` shares of the period into the frame; a viewer
    displays it at ``t0 + i * spacing_s`` (``t0``: ``time.monotonic()`` when the frame was
    stepped, a clock every process on the machine shares), so the motion between two control
    frames is spread over the period instead of arriving in one burst."""

    t0: float
    spacing_s: float
    poses: list[Poses]


def frame_poses(env: object) -> list[Poses]:
    """``env``'s pose batches of its last frame (:meth:`frame_poses` where it has one, else
    its current :meth:`poses` alone)."""
    batches = getattr(env, "frame_poses", None)
    if batches is not None:
        return list(batches())
    return [env.poses()]  # type: ignore[attr-defined]
