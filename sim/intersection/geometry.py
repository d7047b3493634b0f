"""Road geometry of the 4-way intersection, as plain data a renderer or a detector can use.

Frame: metres, x east, y north, the intersection centred at the origin, right-hand traffic. Four
straight roads (south, east, north, west) meet in a square *box* of half-size ``B``; each road
has 2 lanes per direction (``lane_width`` 3.5 m, so a road is 14 m wide, half-width ``W`` = 7 m).
The box corners are rounded by kerb arcs of radius ``r_c`` centred on the box corners
``(±B, ±B)``; the right turn's lane centre runs concentric with its kerb at ``right_turn_radius``
(default 12 m), hence ``r_c = right_turn_radius - lane_width / 2`` and ``B = W + r_c``.

The car always starts on the south road heading north, in the *right* (outer) lane. One start
lane for every goal keeps the goal out of the observation; every turn is drivable from it:

- ``straight``: stay in the right lane through the box onto the north road's right lane;
- ``right``: a quarter circle of ``right_turn_radius`` (12 m) onto the east road's right lane;
- ``left``: a quarter circle two lanes wider (19 m) onto the west road's left (inner) lane;
- ``u-turn``: ``u_turn_depth`` (8 m) into the box, a half circle of 1.5 lane widths (5.25 m; the
  bicycle's minimum is ~2.9 m at the rear axle, ~3.3 m at the centre of mass) onto the south road's
  outbound right lane.

Every exit ends ``exit_length`` (35 m) past the box, the U-turn's too (on the outbound half of the
50 m approach road). An *exit region* is the whole outbound half of that road within
``exit_tolerance`` (±5 m) of the end, as in MetaDrive.

The drivable surface is the union of the roads and the box minus the four kerb discs. Its
complement is stored exactly as axis-aligned boxes (``forbidden_boxes``: beyond the road edges
and road ends) plus discs (``forbidden_discs``: the kerbs); the solid centre lines outside the box
are added as zero-width boxes. A car crashes when its footprint rectangle touches any of them
(:meth:`IntersectionGeometry.rectangle_hits`, exact separating-axis tests).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from . import raycast
from .kernels import load_library
from .raycast import SectorTable, build_sector_table

GOALS: tuple[str, ...] = ("u-turn", "left", "right", "straight")
ROADS: tuple[str, ...] = ("south", "east", "north", "west")
#: The range sensor's rays, degrees from the heading (right to left), and its reach in metres.
RANGE_ANGLES_DEG: tuple[float, ...] = (-90.0, -60.0, -30.0, -15.0, 0.0, 15.0, 30.0, 60.0, 90.0)
RANGE_MAX_M = 20.0
# Unit vector pointing from the box out along each road.
_ROAD_DIR: dict[str, tuple[float, float]] = {
    "south": (0.0, -1.0),
    "east": (1.0, 0.0),
    "north": (0.0, 1.0),
    "west": (-1.0, 0.0),
}
EXIT_ROAD: dict[str, str] = {
    "u-turn": "south",
    "left": "west",
    "right": "east",
    "straight": "north",
}
LANES_PER_DIRECTION = 2


class IntersectionError(ValueError):
    """Bad input to the intersection task (base class of its errors)."""


class UnknownGoalError(IntersectionError):
    """A goal name that the intersection does not have."""


class IntersectionConfigError(IntersectionError):
    """A configuration value out of range."""


def goal_index(goal: str) -> int:
    """Index of ``goal`` in :data:`GOALS`; raises :class:`UnknownGoalError` listing the goals."""
    try:
        return GOALS.index(goal)
    except ValueError:
        raise UnknownGoalError(
            f"unknown intersection goal {goal!r}; expected one of {list(GOALS)}"
        ) from None


def goal_indices(goals: str | Sequence[str] | np.ndarray, n: int) -> np.ndarray:
    """Goal names (one per car, or one for all) as an ``(n,)`` int array of indices."""
    if isinstance(goals, str):
        return np.full(n, goal_index(goals), dtype=np.int64)
    arr = np.asarray(goals)
    if arr.ndim != 1 or len(arr) != n:
        raise IntersectionError(f"expected {n} goals, got {len(arr) if arr.ndim else arr!r}")
    if arr.dtype.kind in "iu":
        bad = (arr < 0) | (arr >= len(GOALS))
        if bad.any():
            raise UnknownGoalError(
                f"goal index {int(arr[bad][0])} out of range; goals are {list(GOALS)}"
            )
        return arr.astype(np.int64)
    return np.array([goal_index(str(g)) for g in arr], dtype=np.int64)


@dataclass(frozen=True)
class RoadConfig:
    """Dimensions of the intersection (defaults after MetaDrive; docs/tasks.md)."""

    lane_width: float = 3.5
    approach_length: float = 50.0  # south road, where the car starts
    exit_length: float = 35.0  # east / north / west roads; also where the U-turn's exit ends
    right_turn_radius: float = 12.0  # lane centre of the right turn (MetaDrive: 10-17 m)
    u_turn_depth: float = 8.0  # how far into the box the U-turn's half circle is centred
    exit_tolerance: float = 5.0  # success region: within this of the exit's end (MetaDrive: 5)
    route_spacing: float = 0.5  # metres between route polyline points

    def __post_init__(self) -> None:
        for name in ("lane_width", "approach_length", "exit_length", "route_spacing"):
            if not getattr(self, name) > 0:
                raise IntersectionConfigError(f"road.{name} must be > 0, got {getattr(self, name)}")
        if not self.right_turn_radius > self.lane_width:
            raise IntersectionConfigError(
                f"road.right_turn_radius must exceed lane_width ({self.lane_width}), "
                f"got {self.right_turn_radius}"
            )
        box_half = 1.5 * self.lane_width + self.right_turn_radius
        if not 0 <= self.u_turn_depth <= box_half - 1.5 * self.lane_width:
            raise IntersectionConfigError(
                f"road.u_turn_depth must be in [0, {box_half - 1.5 * self.lane_width}] so the "
                f"U-turn stays in the box, got {self.u_turn_depth}"
            )
        if not 0 < self.exit_tolerance < min(self.exit_length, self.approach_length):
            raise IntersectionConfigError(
                f"road.exit_tolerance must be in (0, exit_length), got {self.exit_tolerance}"
            )
        if self.exit_length > self.approach_length:
            raise IntersectionConfigError("road.exit_length must not exceed approach_length")


@dataclass(frozen=True)
class Route:
    """Dense centre-line polyline of one goal, from the start of the start lane to its exit end.

    ``heading`` (rad) and ``curvature`` (1/m, left turn positive) are exact per point;
    ``s`` is the arc length from the first point.
    """

    goal: str
    points: np.ndarray  # (K, 2)
    heading: np.ndarray  # (K,)
    curvature: np.ndarray  # (K,)
    s: np.ndarray  # (K,)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def min_turn_radius(self) -> float:
        """Smallest radius along the route (inf for a straight route)."""
        k = float(np.abs(self.curvature).max())
        return math.inf if k == 0 else 1.0 / k


@dataclass(frozen=True)
class ExitRegion:
    """Where a goal is reached: the outbound half of its exit road, ±tolerance around the end."""

    goal: str
    road: str
    end: np.ndarray  # (2,) point on the road's centre line where the exit lanes end
    direction: np.ndarray  # (2,) unit vector of travel on the exit
    bounds: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax (axis-aligned)

    @property
    def polygon(self) -> np.ndarray:
        """The region as a (4, 2) counter-clockwise rectangle."""
        x0, x1, y0, y1 = self.bounds
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Which of the ``(..., 2)`` points lie in the region (closed)."""
        p = np.asarray(points, dtype=np.float64)
        x0, x1, y0, y1 = self.bounds
        return (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)


class _PathBuilder:
    """Samples a chain of straight segments and circular arcs into a dense polyline."""

    def __init__(self, start: tuple[float, float], heading: float, spacing: float):
        self.spacing = spacing
        self.pts: list[np.ndarray] = [np.array([start])]
        self.hdg: list[np.ndarray] = [np.array([heading])]
        self.kap: list[np.ndarray] = [np.array([0.0])]
        self.pos = np.array(start, dtype=np.float64)
        self.heading = heading

    def straight(self, length: float) -> _PathBuilder:
        if length <= 0:
            return self
        n = max(1, math.ceil(length / self.spacing))
        t = np.linspace(0.0, length, n + 1)[1:]
        d = np.array([math.cos(self.heading), math.sin(self.heading)])
        self.pts.append(self.pos + t[:, None] * d)
        self.hdg.append(np.full(n, self.heading))
        self.kap.append(np.zeros(n))
        self.pos = self.pts[-1][-1].copy()
        return self

    def arc(self, radius: float, angle: float) -> _PathBuilder:
        """Turn by ``angle`` rad (positive: left) on a circle of ``radius``."""
        side = 1.0 if angle > 0 else -1.0
        normal = np.array([-math.sin(self.heading), math.cos(self.heading)]) * side
        centre = self.pos + radius * normal
        n = max(2, math.ceil(radius * abs(angle) / self.spacing))
        phi = np.linspace(0.0, angle, n + 1)[1:]
        start_angle = math.atan2(*(self.pos - centre)[::-1])
        a = start_angle + phi
        self.pts.append(centre + radius * np.stack([np.cos(a), np.sin(a)], axis=1))
        self.hdg.append(self.heading + phi)
        self.kap.append(np.full(n, side / radius))
        self.pos = self.pts[-1][-1].copy()
        self.heading = self.heading + angle
        return self

    def straight_to(self, target: tuple[float, float]) -> _PathBuilder:
        d = np.array([math.cos(self.heading), math.sin(self.heading)])
        return self.straight(float(np.dot(np.asarray(target) - self.pos, d)))

    def build(self, goal: str) -> Route:
        pts = np.concatenate(self.pts)
        hdg = np.concatenate(self.hdg)
        hdg = np.arctan2(np.sin(hdg), np.cos(hdg))
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        return Route(goal, pts, hdg, np.concatenate(self.kap), s)


def _arc_points(centre: tuple[float, float], radius: float, a0: float, a1: float) -> np.ndarray:
    n = max(8, math.ceil(radius * abs(a1 - a0) / 0.5))
    a = np.linspace(a0, a1, n + 1)
    return np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)


@dataclass(frozen=True)
class IntersectionGeometry:
    """All static geometry of the intersection; build it with :meth:`build`."""

    config: RoadConfig
    half_width: float  # W: half the width of a road (2 lanes)
    box_half: float  # B: half-size of the intersection box
    kerb_radius: float  # r_c: radius of the rounded box corners
    road_lengths: dict[str, float]  # length of each road outside the box
    lanes: dict[str, np.ndarray]  # "south-in-1" etc.: lane centre line (2, 2) in travel direction
    start_lane: str
    outline: np.ndarray  # (K, 2) counter-clockwise boundary of the drivable surface
    surface_pieces: list[np.ndarray]  # non-overlapping pieces, each star-shaped from vertex 0
    solid_lines: dict[str, np.ndarray]  # road edges ("edge-se" ...) and centre lines ("centre-s")
    lane_dividers: dict[str, np.ndarray]  # broken lines between same-direction lanes
    routes: dict[str, Route]
    exits: dict[str, ExitRegion]
    forbidden_boxes: np.ndarray = field(repr=False)  # (M, 4) xmin, xmax, ymin, ymax
    forbidden_discs: np.ndarray = field(repr=False)  # (4, 3) cx, cy, r
    exit_bounds: np.ndarray = field(repr=False)  # (G, 4) exit regions in GOALS order
    line_segments: np.ndarray = field(repr=False)  # (S, 2, 2) the solid lines as segments

    @classmethod
    def build(cls, config: RoadConfig | None = None) -> IntersectionGeometry:
        """Compute every polyline, polygon and region from ``config``."""
        cfg = config or RoadConfig()
        w = cfg.lane_width
        half = LANES_PER_DIRECTION * w
        kerb = cfg.right_turn_radius - w / 2
        box = half + kerb
        lengths = {r: cfg.exit_length for r in ROADS}
        lengths["south"] = cfg.approach_length

        lanes: dict[str, np.ndarray] = {}
        for road in ROADS:
            d = np.array(_ROAD_DIR[road])
            out_right = np.array([d[1], -d[0]])  # right-hand side when driving outwards
            near, far = box * d, (box + lengths[road]) * d
            for k in range(LANES_PER_DIRECTION):
                off = (k + 0.5) * w
                lanes[f"{road}-out-{k}"] = np.stack([near + off * out_right, far + off * out_right])
                lanes[f"{road}-in-{k}"] = np.stack([far - off * out_right, near - off * out_right])

        outline = cls._outline(half, box, kerb, lengths)
        pieces = cls._pieces(half, box, kerb, lengths)
        solid = cls._solid_lines(half, box, kerb, lengths)
        dividers = {}
        for road in ROADS:
            d = np.array(_ROAD_DIR[road])
            side = np.array([d[1], -d[0]])
            near, far = box * d, (box + lengths[road]) * d
            for name, sgn in (("out", 1.0), ("in", -1.0)):
                dividers[f"{road}-{name}"] = np.stack([near + sgn * w * side, far + sgn * w * side])

        routes = cls._routes(cfg, half, box)
        exits = {}
        for g in GOALS:
            road = EXIT_ROAD[g]
            d = np.array(_ROAD_DIR[road])
            side = np.array([d[1], -d[0]])
            end = (box + cfg.exit_length) * d
            corners = np.stack(
                [
                    end - cfg.exit_tolerance * d,
                    end + cfg.exit_tolerance * d,
                    end - cfg.exit_tolerance * d + half * side,
                    end + cfg.exit_tolerance * d + half * side,
                ]
            )
            bounds = (
                float(corners[:, 0].min()),
                float(corners[:, 0].max()),
                float(corners[:, 1].min()),
                float(corners[:, 1].max()),
            )
            exits[g] = ExitRegion(g, road, end, d, bounds)

        far = box + max(lengths.values()) + 1000.0  # "infinity" for the forbidden boxes
        ls, le, ln, lw = (box + lengths[r] for r in ROADS)
        fb = [
            # beyond the road edges, outside the box
            (half, far, -far, -box),
            (-far, -half, -far, -box),
            (half, far, box, far),
            (-far, -half, box, far),
            (box, far, half, far),
            (box, far, -far, -half),
            (-far, -box, half, far),
            (-far, -box, -far, -half),
            # beyond the road ends
            (-far, far, -far, -ls),
            (le, far, -far, far),
            (-far, far, ln, far),
            (-far, -lw, -far, far),
            # solid centre lines outside the box (zero width: touching counts)
            (0.0, 0.0, -ls, -box),
            (box, le, 0.0, 0.0),
            (0.0, 0.0, box, ln),
            (-lw, -box, 0.0, 0.0),
        ]
        discs = [(sx * box, sy * box, kerb) for sx in (1.0, -1.0) for sy in (1.0, -1.0)]
        return cls(
            config=cfg,
            half_width=half,
            box_half=box,
            kerb_radius=kerb,
            road_lengths=lengths,
            lanes=lanes,
            start_lane="south-in-1",
            outline=outline,
            surface_pieces=pieces,
            solid_lines=solid,
            lane_dividers=dividers,
            routes=routes,
            exits=exits,
            forbidden_boxes=np.array(fb, dtype=np.float64),
            forbidden_discs=np.array(discs, dtype=np.float64),
            exit_bounds=np.array([exits[g].bounds for g in GOALS], dtype=np.float64),
            line_segments=np.concatenate(
                [np.stack([v[:-1], v[1:]], axis=1) for v in solid.values()]
            ),
        )

    @staticmethod
    def _routes(cfg: RoadConfig, half: float, box: float) -> dict[str, Route]:
        w, sp = cfg.lane_width, cfg.route_spacing
        x0 = 1.5 * w  # right lane of the south approach
        start = (x0, -box - cfg.approach_length)
        north = math.pi / 2
        end = box + cfg.exit_length
        r_right = cfg.right_turn_radius
        r_left = r_right + 2 * w
        r_u = 1.5 * w
        routes = {
            "straight": _PathBuilder(start, north, sp).straight_to((x0, end)),
            "right": _PathBuilder(start, north, sp)
            .straight_to((x0, -box))
            .arc(r_right, -math.pi / 2)
            .straight_to((end, 0.0)),
            "left": _PathBuilder(start, north, sp)
            .straight_to((x0, -box))
            .arc(r_left, math.pi / 2)
            .straight_to((-end, 0.0)),
            "u-turn": _PathBuilder(start, north, sp)
            .straight_to((x0, -box + cfg.u_turn_depth))
            .arc(r_u, math.pi)
            .straight_to((0.0, -end)),
        }
        return {g: routes[g].build(g) for g in GOALS}

    @staticmethod
    def _outline(half: float, box: float, kerb: float, lengths: dict[str, float]) -> np.ndarray:
        ls, le, ln, lw = (box + lengths[r] for r in ROADS)
        h, b, pi = half, box, math.pi
        parts = [
            np.array([[h, -ls], [h, -b]]),
            _arc_points((b, -b), kerb, pi, pi / 2),
            np.array([[b, -h], [le, -h], [le, h], [b, h]]),
            _arc_points((b, b), kerb, 3 * pi / 2, pi),
            np.array([[h, b], [h, ln], [-h, ln], [-h, b]]),
            _arc_points((-b, b), kerb, 0.0, -pi / 2),
            np.array([[-b, h], [-lw, h], [-lw, -h], [-b, -h]]),
            _arc_points((-b, -b), kerb, pi / 2, 0.0),
            np.array([[-h, -b], [-h, -ls]]),
        ]
        pts = np.concatenate(parts)
        keep = np.ones(len(pts), dtype=bool)  # drop consecutive duplicates at the joins
        keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9
        return pts[keep]

    @staticmethod
    def _pieces(
        half: float, box: float, kerb: float, lengths: dict[str, float]
    ) -> list[np.ndarray]:
        ls, le, ln, lw = (box + lengths[r] for r in ROADS)
        h, b = half, box

        def rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
            return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])

        pieces = [rect(-h, h, -ls, ln), rect(h, le, -h, h), rect(-lw, -h, -h, h)]
        for sx in (1.0, -1.0):
            for sy in (1.0, -1.0):
                # fillet between the two roads: inner corner first, then the kerb arc
                centre = (sx * b, sy * b)
                # the quarter of the kerb circle facing the origin, (sx*b, sy*h) to (sx*h, sy*b)
                a0 = math.atan2(sy * h - centre[1], sx * b - centre[0])
                a1 = math.atan2(sy * b - centre[1], sx * h - centre[0])
                turn = math.remainder(a1 - a0, 2 * math.pi)
                arc = _arc_points(centre, kerb, a0, a0 + turn)
                piece = np.concatenate([[[sx * h, sy * h]], arc])
                if _signed_area(piece) < 0:
                    piece = np.concatenate([piece[:1], piece[1:][::-1]])
                pieces.append(piece)
        return pieces

    @staticmethod
    def _solid_lines(
        half: float, box: float, kerb: float, lengths: dict[str, float]
    ) -> dict[str, np.ndarray]:
        ls, le, ln, lw = (box + lengths[r] for r in ROADS)
        h, b, pi = half, box, math.pi

        def edge(a: Iterable, arc: np.ndarray, c: Iterable) -> np.ndarray:
            return np.concatenate([np.array([a]), arc, np.array([c])])

        return {
            "edge-se": edge((h, -ls), _arc_points((b, -b), kerb, pi, pi / 2), (le, -h)),
            "edge-ne": edge((le, h), _arc_points((b, b), kerb, 3 * pi / 2, pi), (h, ln)),
            "edge-nw": edge((-h, ln), _arc_points((-b, b), kerb, 0.0, -pi / 2), (-lw, h)),
            "edge-sw": edge((-lw, -h), _arc_points((-b, -b), kerb, pi / 2, 0.0), (-h, -ls)),
            "centre-south": np.array([[0.0, -ls], [0.0, -b]]),
            "centre-east": np.array([[b, 0.0], [le, 0.0]]),
            "centre-north": np.array([[0.0, b], [0.0, ln]]),
            "centre-west": np.array([[-b, 0.0], [-lw, 0.0]]),
        }

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Which of the ``(..., 2)`` points lie on the drivable surface (lines not counted)."""
        p = np.asarray(points, dtype=np.float64)
        x, y = p[..., 0, None], p[..., 1, None]
        boxes = self.forbidden_boxes
        solid = (boxes[:, 0] < boxes[:, 1]) & (boxes[:, 2] < boxes[:, 3])
        bx = boxes[solid]
        in_box = (x > bx[:, 0]) & (x < bx[:, 1]) & (y > bx[:, 2]) & (y < bx[:, 3])
        d = self.forbidden_discs
        in_disc = (x - d[:, 0]) ** 2 + (y - d[:, 1]) ** 2 < d[:, 2] ** 2
        return ~(in_box.any(axis=-1) | in_disc.any(axis=-1))

    def rectangle_hits(
        self,
        cx: np.ndarray,
        cy: np.ndarray,
        cos_yaw: np.ndarray,
        sin_yaw: np.ndarray,
        half_length: float,
        half_width: float,
    ) -> np.ndarray:
        """Which rectangles (centre, heading, half extents) touch off-road space or a solid line.

        Exact: separating-axis tests against every forbidden box (the solid centre lines are
        zero-width boxes, so touching one counts) and rectangle-to-point distance for the kerb
        discs. Vectorized over the ``(N,)`` inputs; runs in C when the kernels are available
        (:mod:`sim.intersection.kernels`, the same expressions, bit-identical results), else in
        numpy (:func:`rectangle_hits_numpy`).
        """
        lib = load_library()
        if lib is None:
            return rectangle_hits_numpy(
                self.forbidden_boxes, self.forbidden_discs, cx, cy, cos_yaw, sin_yaw,
                half_length, half_width,
            )  # fmt: skip
        cx, cy, c, s = (np.ascontiguousarray(v, np.float64) for v in (cx, cy, cos_yaw, sin_yaw))
        (boxes, boxes_at), (discs, discs_at) = self._c_arrays["boxes"], self._c_arrays["discs"]
        out = np.empty(len(cx), dtype=np.bool_)
        lib.disco_rectangle_hits(
            len(out), cx.ctypes.data, cy.ctypes.data, c.ctypes.data, s.ctypes.data,
            float(half_length), float(half_width), boxes_at, len(boxes), discs_at, len(discs),
            out.ctypes.data,
        )  # fmt: skip
        return out

    def ranges(
        self,
        x: np.ndarray,
        y: np.ndarray,
        cos_yaw: np.ndarray,
        sin_yaw: np.ndarray,
        angles_deg: Sequence[float] = RANGE_ANGLES_DEG,
        max_range: float = RANGE_MAX_M,
    ) -> np.ndarray:
        """Distances (m) from each point along rays at ``angles_deg`` from its heading to the
        nearest solid line (road edge, kerb or centre line), capped at ``max_range``.

        A MetaDrive-style side detector: with positions normalized over the whole map, a 0.3 m
        drift in the lane is invisible to a policy; these readings resolve it. ``(N, R)``.
        The heading is ``atan2(sin_yaw, cos_yaw)``; the rays are cast against
        :attr:`line_segments` (the kerb arcs as their polyline chords) by
        :func:`~sim.intersection.raycast.ranges`, which looks up candidate segments in a
        table built once per geometry and ``max_range`` and returns exactly what testing every
        ray against every segment returns.
        """
        table = self.sector_table(max_range)
        return raycast.ranges(table, x, y, cos_yaw, sin_yaw, tuple(angles_deg))

    def sector_table(self, max_range: float = RANGE_MAX_M) -> SectorTable:
        """The solid-line segments' candidate lists for rays of up to ``max_range`` (built on
        first use, shared by every geometry with the same segments)."""
        tables: dict[float, SectorTable] = self.__dict__.setdefault("_sector_tables", {})
        key = float(max_range)
        if key not in tables:
            tables[key] = _sector_table(self.line_segments.tobytes(), key)
        return tables[key]

    def observe(
        self,
        x: np.ndarray,
        y: np.ndarray,
        cos_yaw: np.ndarray,
        sin_yaw: np.ndarray,
        box_offset: float,
        half_length: float,
        half_width: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What a world step detects for ``(N,)`` centre-of-mass poses: whether each footprint
        (centred ``box_offset`` ahead along the heading) touches off-road space or a solid
        line, the exit region each point is in, and the range readings: exactly
        :meth:`rectangle_hits` at ``(x + box_offset·cos, y + box_offset·sin)``,
        :meth:`exit_reached` and :meth:`ranges`, in one C pass when the kernels can do all
        three bit-identically (:func:`~sim.intersection.raycast.c_trig_is_numpys`)."""
        lib = load_library()
        if lib is None or not raycast.c_trig_is_numpys():
            crash = self.rectangle_hits(
                x + box_offset * cos_yaw, y + box_offset * sin_yaw, cos_yaw, sin_yaw,
                half_length, half_width,
            )  # fmt: skip
            return crash, self.exit_reached(x, y), self.ranges(x, y, cos_yaw, sin_yaw)
        x, y, c, s = (np.ascontiguousarray(v, np.float64) for v in (x, y, cos_yaw, sin_yaw))
        n = len(x)
        (boxes, boxes_at), (discs, discs_at) = self._c_arrays["boxes"], self._c_arrays["discs"]
        exits, exits_at = self._c_arrays["exits"]
        angles, angles_at = raycast.radians(RANGE_ANGLES_DEG)
        t = self.sector_table()
        crash = np.empty(n, dtype=np.bool_)
        reached = np.empty(n, dtype=np.int64)
        ranges = np.empty((n, len(angles)))
        lib.disco_observe(
            n, x.ctypes.data, y.ctypes.data, c.ctypes.data, s.ctypes.data, float(box_offset),
            float(half_length), float(half_width), boxes_at, len(boxes), discs_at, len(discs),
            exits_at, len(exits), angles_at, len(angles), *t.pointers, t.nx, t.ny, t.sectors,
            t.x0, t.y0, t.cell, t.max_range, raycast.MARGIN, crash.ctypes.data,
            reached.ctypes.data, ranges.ctypes.data,
        )  # fmt: skip
        return crash, reached, ranges

    def __getstate__(self) -> dict[str, object]:
        # the kernels' caches hold addresses, valid in this process only: copies rebuild them
        return {k: v for k, v in self.__dict__.items() if k not in _PROCESS_CACHES}

    @functools.cached_property
    def _c_arrays(self) -> dict[str, tuple[np.ndarray, int]]:
        """Contiguous float64 copies of the static arrays the C kernels read, with their
        addresses (looking an address up costs more than some of the kernels)."""
        out = {}
        for name, a in (
            ("boxes", self.forbidden_boxes),
            ("discs", self.forbidden_discs),
            ("exits", self.exit_bounds),
        ):
            c = np.ascontiguousarray(a, np.float64)
            out[name] = (c, c.ctypes.data)
        return out

    def exit_reached(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Index into :data:`GOALS` of the exit region each point is in (the first, in
        :data:`GOALS` order, if regions overlap), -1 for none; in C when the kernels are
        available, else :func:`exit_reached_numpy`."""
        lib = load_library()
        if lib is None:
            return exit_reached_numpy(self.exit_bounds, x, y)
        x, y = np.ascontiguousarray(x, np.float64), np.ascontiguousarray(y, np.float64)
        exits, exits_at = self._c_arrays["exits"]
        out = np.empty(len(x), dtype=np.int64)
        lib.disco_exit_reached(
            len(x), x.ctypes.data, y.ctypes.data, exits_at, len(exits), out.ctypes.data
        )
        return out


def exit_reached_numpy(eb: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:meth:`IntersectionGeometry.exit_reached` in numpy, for ``(G, 4)`` regions ``eb``."""
    xx, yy = x[:, None], y[:, None]
    inside = (xx >= eb[:, 0]) & (xx <= eb[:, 1]) & (yy >= eb[:, 2]) & (yy <= eb[:, 3])
    return np.where(inside.any(axis=1), inside.argmax(axis=1), -1)


_PROCESS_CACHES = ("_c_arrays", "_sector_tables")


@functools.lru_cache(maxsize=8)
def _sector_table(segments: bytes, max_range: float) -> SectorTable:
    """One table per set of segments and range, shared by every world of that geometry."""
    return build_sector_table(np.frombuffer(segments).reshape(-1, 2, 2), max_range)


def rectangle_hits_numpy(
    boxes: np.ndarray,
    discs: np.ndarray,
    cx: np.ndarray,
    cy: np.ndarray,
    cos_yaw: np.ndarray,
    sin_yaw: np.ndarray,
    half_length: float,
    half_width: float,
) -> np.ndarray:
    """:meth:`IntersectionGeometry.rectangle_hits` in numpy, against ``(M, 4)`` boxes (xmin,
    xmax, ymin, ymax) and ``(K, 3)`` discs (cx, cy, r)."""
    a, b = half_length, half_width
    c, s = np.abs(cos_yaw)[:, None], np.abs(sin_yaw)[:, None]
    ex = a * c + b * s  # rectangle half extent along world x
    ey = a * s + b * c
    bx = boxes
    hx = 0.5 * (bx[:, 1] - bx[:, 0])
    hy = 0.5 * (bx[:, 3] - bx[:, 2])
    dx = 0.5 * (bx[:, 0] + bx[:, 1]) - cx[:, None]
    dy = 0.5 * (bx[:, 2] + bx[:, 3]) - cy[:, None]
    cc, ss = cos_yaw[:, None], sin_yaw[:, None]
    sep = (np.abs(dx) > ex + hx) | (np.abs(dy) > ey + hy)
    sep |= np.abs(dx * cc + dy * ss) > a + hx * c + hy * s  # car's long axis
    sep |= np.abs(dy * cc - dx * ss) > b + hx * s + hy * c  # car's lateral axis
    hit_box = ~sep.all(axis=1)

    d = discs
    px = d[:, 0] - cx[:, None]
    py = d[:, 1] - cy[:, None]
    lon = px * cc + py * ss
    lat = py * cc - px * ss
    qx = np.abs(lon) - a
    qy = np.abs(lat) - b
    dist2 = np.maximum(qx, 0.0) ** 2 + np.maximum(qy, 0.0) ** 2
    hit_disc = (dist2 < d[:, 2] ** 2).any(axis=1)
    return hit_box | hit_disc


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def polygon_area(poly: np.ndarray) -> float:
    """Signed area of a closed ``(K, 2)`` polygon (positive when counter-clockwise)."""
    return _signed_area(np.asarray(poly, dtype=np.float64))
