"""MJCF composition: the Franka robot from gymnasium-robotics plus our own table and props.

The robot is loaded from the wheel's ``assets.xml`` / ``chain.xml`` / ``actuator.xml`` through
``<include>`` with absolute paths, and ``meshdir`` is overridden after ``assets.xml`` (which sets a
relative one). Everything else — table, lights, blocks, cabinet — is added in code with
:class:`mujoco.MjSpec`.

Changes we make to the shipped robot (all through MjSpec, files untouched):

- **Collision filtering.** Collision is restricted with contype/conaffinity bits so that the robot
  never collides with itself (the shipped model lets non-adjacent links collide) and static
  scenery never collides with itself or with drawers (those are kept apart by joint limits):

  ========  =======  ===========  ==========================================
  category  contype  conaffinity  collides with
  ========  =======  ===========  ==========================================
  robot     2        0            objects, static scenery, drawers
  object    1        7            everything
  static    4        3            robot, objects
  drawer    8        3            robot, objects
  ========  =======  ===========  ==========================================

  The arm keeps the wheel's convex collision meshes (100–150 vertices each, cheap) and the
  fingers keep their capsule pads (``condim=6``, friction 1, so grasps are real friction grasps).
  The base link's collision mesh is disabled (it never moves and rests on the table).
- **Gravity compensation** (``gravcomp=1``) on every robot body, so the joint position servos track
  the IK targets without a gravity sag — a real Panda's controller does the same.
- The visual meshes (about 70 000 vertices) are dropped from the physics model and compiled once,
  separately, only to describe the scene to a viewer (:func:`robot_visual_geoms`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import lru_cache
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from sim.panda.assets import franka_asset_dir
from sim.scene import Geom

ARM_JOINTS: tuple[str, ...] = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS: tuple[str, str] = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
FINGER_BODIES: tuple[str, str] = ("panda0_leftfinger", "panda0_rightfinger")
EE_SITE = "end_effector"
ROBOT_PREFIX = "panda0_"
FINGER_OPEN = 0.04  # finger joint range is [0, 0.04] m each; 0 = closed

# (contype, conaffinity) per collision category; see the module docstring.
ROBOT = (2, 0)
OBJECT = (1, 7)
STATIC = (4, 3)
DRAWER = (8, 3)
VISUAL = (0, 0)

BOX = mujoco.mjtGeom.mjGEOM_BOX
CYLINDER = mujoco.mjtGeom.mjGEOM_CYLINDER
CAPSULE = mujoco.mjtGeom.mjGEOM_CAPSULE
PLANE = mujoco.mjtGeom.mjGEOM_PLANE
SPHERE = mujoco.mjtGeom.mjGEOM_SPHERE
MESH = mujoco.mjtGeom.mjGEOM_MESH
FLOOR_RGBA = (0.3, 0.32, 0.35, 1.0)
WALL_RGBA = (0.45, 0.47, 0.5, 1.0)


@dataclass(frozen=True)
class TableConfig:
    """The table the robot stands on; its top surface is the plane z = 0."""

    center_xy: tuple[float, float] = (0.35, 0.0)
    half_extents: tuple[float, float] = (0.65, 0.8)
    thickness: float = 0.04
    rgba: tuple[float, float, float, float] = (0.62, 0.5, 0.38, 1.0)
    floor_z: float = -0.75
    room_half: float = 1.5  # the floor is walled in at ± this around the table centre (m)


def _robot_xml(timestep: float) -> str:
    folder = franka_asset_dir()
    meshdir = quoteattr(str(folder / "meshes"))
    inc = {name: quoteattr(str(folder / name)) for name in ("assets.xml", "chain.xml")}
    actuators = quoteattr(str(folder / "actuator.xml"))
    return f"""<mujoco model="disco_panda">
  <include file={inc["assets.xml"]}/>
  <compiler angle="radian" meshdir={meshdir}/>
  <option timestep="{timestep!r}" integrator="implicitfast"/>
  <worldbody>
    <body name="robot_base" pos="0 0 0">
      <include file={inc["chain.xml"]}/>
    </body>
  </worldbody>
  <include file={actuators}/>
</mujoco>"""


def _is_visual_mesh_geom(geom: mujoco.MjsGeom) -> bool:
    return geom.type == MESH and geom.contype == 0 and geom.conaffinity == 0 and geom.group == 0


def robot_spec(timestep: float = 0.002, visual: bool = False) -> mujoco.MjSpec:
    """A spec holding the Panda (collision filtered, gravity compensated) and nothing else.

    With ``visual=False`` (physics) the visual meshes are removed; with ``visual=True`` they are
    kept and the spec is meant for :func:`robot_visual_geoms` only.
    """
    spec = mujoco.MjSpec.from_string(_robot_xml(timestep))
    # Island sleeping: props at rest (blocks, objects, closed drawers) stop being simulated
    # until something awake touches them or their state is set; about halves the physics cost.
    spec.option.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    for body in spec.bodies:
        if body.name.startswith(ROBOT_PREFIX):
            body.gravcomp = 1.0
    for geom in list(spec.geoms):
        if _is_visual_mesh_geom(geom):
            if not visual:
                spec.delete(geom)
            continue
        # Collision geoms of the robot: never self-colliding; the static base link disabled.
        if geom.parent.name == f"{ROBOT_PREFIX}link0":
            geom.contype, geom.conaffinity = VISUAL
        else:
            geom.contype, geom.conaffinity = ROBOT
    if not visual:
        for mesh in list(spec.meshes):
            if mesh.name.endswith("_viz"):
                spec.delete(mesh)
    return spec


@lru_cache(maxsize=1)
def ik_model() -> mujoco.MjModel:
    """A kinematics-only copy of the arm (7 joints, no geoms, no fingers) for mink.

    Keeping the IK problem to the 7 arm joints keeps the QP small and independent of whatever
    free objects the task adds.
    """
    spec = mujoco.MjSpec.from_string(_robot_xml(0.002))
    for geom in list(spec.geoms):
        spec.delete(geom)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    for actuator in list(spec.actuators):
        spec.delete(actuator)
    for body in list(spec.bodies):
        if body.name in FINGER_BODIES:
            spec.delete(body)
    for body in spec.bodies:
        if body.name.startswith(ROBOT_PREFIX):
            body.explicitinertial = True
            body.mass = 1.0
            body.inertia = [0.01, 0.01, 0.01]
    return spec.compile()


def add_table_and_lights(spec: mujoco.MjSpec, table: TableConfig) -> None:
    """Table (static, top at z = 0), a walled-in floor, and three lights."""
    world = spec.worldbody
    cx, cy = table.center_xy
    hx, hy = table.half_extents
    add_geom(
        world,
        "table",
        BOX,
        (hx, hy, table.thickness / 2),
        (cx, cy, -table.thickness / 2),
        table.rgba,
        STATIC,
    )
    # The floor and four low walls catch anything knocked off the table, so a fallen object
    # stays within a few metres and the observation stays bounded.
    r, wall = table.room_half, 0.05
    add_geom(world, "floor", PLANE, (r, r, 0.1), (cx, cy, table.floor_z), FLOOR_RGBA, STATIC)
    z = table.floor_z + 0.1
    for name, size, pos in (
        ("wall_front", (wall, r, 0.1), (cx + r + wall, cy, z)),
        ("wall_back", (wall, r, 0.1), (cx - r - wall, cy, z)),
        ("wall_left", (r, wall, 0.1), (cx, cy + r + wall, z)),
        ("wall_right", (r, wall, 0.1), (cx, cy - r - wall, z)),
    ):
        add_geom(world, name, BOX, size, pos, WALL_RGBA, STATIC)
    for pos, direction in (
        ((1.2, 1.0, 2.5), (-0.5, -0.4, -1.0)),
        ((1.2, -1.0, 2.5), (-0.5, 0.4, -1.0)),
        ((-0.6, 0.0, 2.0), (0.4, 0.0, -1.0)),
    ):
        world.add_light(pos=list(pos), dir=list(direction), diffuse=[0.6, 0.6, 0.6])


def add_geom(
    body: mujoco.MjsBody,
    name: str,
    kind: mujoco.mjtGeom,
    size: tuple[float, ...],
    pos: tuple[float, float, float],
    rgba: tuple[float, float, float, float],
    category: tuple[int, int],
    *,
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    mass: float | None = None,
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001),
    condim: int = 3,
) -> mujoco.MjsGeom:
    """Add one primitive geom with its collision category; returns the spec geom."""
    size3 = list(size) + [0.0] * (3 - len(size))
    geom = body.add_geom(
        name=name,
        type=kind,
        size=size3,
        pos=list(pos),
        quat=list(quat),
        rgba=list(rgba),
        friction=list(friction),
        condim=condim,
    )
    geom.contype, geom.conaffinity = category
    if mass is not None:
        geom.mass = mass
    if category == VISUAL:
        geom.group = 1
        geom.mass = 0.0 if mass is None else mass
    return geom


@lru_cache(maxsize=1)
def robot_visual_geoms() -> dict[str, tuple[Geom, ...]]:
    """The robot's visual meshes as renderer-neutral geoms, keyed by body name (body frame).

    Compiled once per process from the wheel's visual STL files; vertices are float32 in the
    geom's frame (MuJoCo re-centres meshes, so the geom's pos/quat carry the offset).
    """
    model = robot_spec(visual=True).compile()
    out: dict[str, list[Geom]] = {}
    for g in range(model.ngeom):
        if model.geom_type[g] != MESH or model.geom_group[g] != 0 or model.geom_contype[g]:
            continue
        mesh = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
        f0, nf = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
        verts = np.array(model.mesh_vert[v0 : v0 + nv], dtype=np.float32)
        faces = np.array(model.mesh_face[f0 : f0 + nf], dtype=np.int32)
        verts.setflags(write=False)
        faces.setflags(write=False)
        body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g]))
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MESH, mesh) or ""
        rgba = model.geom_rgba[g]
        if "finger" in name or "hand" in name:
            rgba = np.array([0.25, 0.25, 0.27, 1.0])
        out.setdefault(body, []).append(
            Geom(
                kind="mesh",
                rgba=tuple(float(c) for c in rgba),
                pos=tuple(float(c) for c in model.geom_pos[g]),
                quat=tuple(float(c) for c in model.geom_quat[g]),
                vertices=verts,
                faces=faces,
                name=name,
            )
        )
    return {k: tuple(v) for k, v in out.items()}


_KIND_NAMES = {
    int(BOX): "box",
    int(SPHERE): "sphere",
    int(CYLINDER): "cylinder",
    int(CAPSULE): "capsule",
    int(PLANE): "plane",
}


def primitive_geoms(model: mujoco.MjModel, body_id: int) -> list[Geom]:
    """The primitive (non-mesh) geoms of one body of a compiled model, in the body frame."""
    out: list[Geom] = []
    for g in range(model.ngeom):
        kind = _KIND_NAMES.get(int(model.geom_type[g]))
        if int(model.geom_bodyid[g]) != body_id or kind is None:
            continue
        size = model.geom_size[g]
        n = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2, "plane": 2}[kind]
        out.append(
            Geom(
                kind=kind,  # type: ignore[arg-type]  # one of GeomKind
                rgba=tuple(float(c) for c in model.geom_rgba[g]),
                size=tuple(float(c) for c in size[:n]),
                pos=tuple(float(c) for c in model.geom_pos[g]),
                quat=tuple(float(c) for c in model.geom_quat[g]),
                name=mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "",
            )
        )
    return out


def private_copy(model: mujoco.MjModel) -> mujoco.MjModel:
    """A private copy of a cached compiled model (a layout may edit body positions in it)."""
    return copy.copy(model)
