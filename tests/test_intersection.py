"""The batched intersection: geometry, vehicle, outcome detectors, gym env, expert."""

from __future__ import annotations

import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sim.intersection import (
    GOALS,
    OBS_FIELDS,
    IntersectionConfig,
    IntersectionConfigError,
    IntersectionEnv,
    IntersectionExpert,
    IntersectionGeometry,
    IntersectionWorld,
    RoadConfig,
    StartConfig,
    UnknownGoalError,
    VehicleConfig,
    bench_intersection,
)
from sim.intersection.geometry import RANGE_MAX_M, polygon_area
from sim.outcome import Outcome
from sim.scene import SceneDescription

CFG = IntersectionConfig()
GEO = IntersectionGeometry.build()
VEH = CFG.vehicle


def _drive(world: IntersectionWorld, policy, max_steps: int | None = None) -> None:
    """Step ``world`` with ``policy(obs)`` until every car is done (or the time limit)."""
    obs = world.observation()
    for _ in range(max_steps or world.config.max_steps + 1):
        if world.done.all():
            return
        obs = world.step(policy(obs)).obs


def _corners(w: IntersectionWorld) -> np.ndarray:
    """Footprint corners of every car, ``(4, 2, N)``."""
    c, s = np.cos(w.yaw), np.sin(w.yaw)
    cx, cy = w.x + VEH.box_offset * c, w.y + VEH.box_offset * s
    a, b = VEH.length / 2, VEH.width / 2
    return np.array(
        [(cx + i * a * c - j * b * s, cy + i * a * s + j * b * c) for i in (-1, 1) for j in (-1, 1)]
    )


def _inside_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd ray casting, independent of the geometry's own ``contains``."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return ((crosses & (x < xi)).sum(axis=1) % 2) == 1


# ---------------------------------------------------------------------- geometry


def test_geometry_dimensions_follow_the_design() -> None:
    w = GEO.config.lane_width
    assert w == 3.5 and GEO.half_width == 2 * w
    assert GEO.road_lengths == {"south": 50.0, "east": 35.0, "north": 35.0, "west": 35.0}
    right, left = GEO.routes["right"].min_turn_radius, GEO.routes["left"].min_turn_radius
    assert 10.0 <= right <= 17.0
    assert left == pytest.approx(right + 2 * w)
    u = GEO.routes["u-turn"].min_turn_radius
    assert u >= 3.5 and u > VEH.min_turn_radius
    assert math.isinf(GEO.routes["straight"].min_turn_radius)
    # rear-axle minimum radius of the bicycle model (docs/tasks.md: about 2.9 m)
    assert VEH.wheelbase / math.tan(VEH.max_steer) == pytest.approx(2.94, abs=0.01)


def test_outline_pieces_and_region_agree() -> None:
    area = polygon_area(GEO.outline)
    assert area > 0  # counter-clockwise
    assert sum(polygon_area(p) for p in GEO.surface_pieces) == pytest.approx(area, rel=1e-9)
    h, b, r = GEO.half_width, GEO.box_half, GEO.kerb_radius
    roads = 2 * h * sum(GEO.road_lengths.values())
    box = (2 * b) ** 2 - 4 * (math.pi / 4) * r**2
    assert area == pytest.approx(roads + box, rel=2e-3)  # arcs are polylines
    pts = np.random.default_rng(0).uniform(-80, 80, (20000, 2))
    analytic = GEO.contains(pts)
    polygon = _inside_polygon(pts, GEO.outline)
    assert analytic.mean() > 0.05
    assert (analytic != polygon).mean() < 2e-3  # only slivers at the polyline arcs


def test_routes_stay_on_the_road_and_end_in_their_own_exit() -> None:
    for goal, route in GEO.routes.items():
        assert np.all(np.diff(route.s) > 0)
        assert np.max(np.diff(route.s)) <= GEO.config.route_spacing + 1e-9
        # (first and last points lie on the road ends, the boundary itself)
        assert _inside_polygon(route.points[1:-1], GEO.outline).all(), goal
        # a car sitting on the route with the route's heading touches nothing, from where its
        # rear is past the start of the road to where it enters the exit region
        on = (route.s >= VEH.length) & (route.s <= route.length - GEO.config.exit_tolerance)
        pts, c, s = route.points[on], np.cos(route.heading[on]), np.sin(route.heading[on])
        off = VEH.box_offset
        hits = GEO.rectangle_hits(
            pts[:, 0] + off * c,
            pts[:, 1] + off * s,
            c,
            s,
            VEH.length / 2,
            VEH.width / 2,
        )
        assert not hits.any(), goal
        reached = GEO.exit_reached(route.points[:, 0], route.points[:, 1])
        assert reached[-1] == GOALS.index(goal)
        assert set(reached.tolist()) <= {-1, GOALS.index(goal)}, goal
        assert np.allclose(route.points[0], GEO.lanes[GEO.start_lane][0])
        region = GEO.exits[goal]
        assert np.dot(route.points[-1] - region.end, region.direction) == pytest.approx(0.0)
        # ... on the centre line of one of the exit road's outbound lanes
        end = route.points[-1]
        gaps = []
        for k in (0, 1):
            p0, p1 = GEO.lanes[f"{region.road}-out-{k}"]
            t = np.clip(np.dot(end - p0, p1 - p0) / np.dot(p1 - p0, p1 - p0), 0.0, 1.0)
            gaps.append(np.linalg.norm(end - (p0 + t * (p1 - p0))))
        assert min(gaps) == pytest.approx(0.0, abs=1e-9), goal


def test_exit_regions_are_disjoint_and_span_the_outbound_half() -> None:
    for g, region in GEO.exits.items():
        x0, x1, y0, y1 = region.bounds
        length = max(x1 - x0, y1 - y0)
        width = min(x1 - x0, y1 - y0)
        assert length == pytest.approx(2 * GEO.config.exit_tolerance)
        assert width == pytest.approx(GEO.half_width)
        for h, other in GEO.exits.items():
            if h != g:
                assert not region.contains(other.polygon).any()


def test_rectangle_hits_lines_exactly() -> None:
    """Edge, centre line and kerb: touching counts; the box has no solid centre line."""
    a, b = VEH.length / 2, VEH.width / 2
    h, box = GEO.half_width, GEO.box_half
    eps = 1e-3

    def hit(cx: float, cy: float, yaw: float) -> bool:
        return bool(
            GEO.rectangle_hits(
                np.array([cx]), np.array([cy]), np.array([math.cos(yaw)]),
                np.array([math.sin(yaw)]), a, b,
            )[0]
        )  # fmt: skip

    north = math.pi / 2
    y = -box - 20
    assert not hit(h - b - eps, y, north) and hit(h - b + eps, y, north)  # right road edge
    assert not hit(b + eps, y, north) and hit(b - eps, y, north)  # centre line
    assert not hit(-b - eps, y, north) and hit(-b + eps, y, north)
    assert not hit(0.0, -box + a + 0.5, north)  # on the centre axis inside the box: allowed
    assert not hit(0.0, 0.0, 0.3)
    # kerb disc of the south-east corner (centre (B, -B), radius r_c): approach it along
    # the diagonal with the car's long side facing it
    r = GEO.kerb_radius
    d = np.array([-1.0, 1.0]) / math.sqrt(2)
    yaw = math.atan2(d[0], -d[1])  # long axis tangent to the kerb
    for dist, expected in ((r + b + eps, False), (r + b - eps, True)):
        cx, cy = np.array([box, -box]) + dist * d
        assert hit(cx, cy, yaw) is expected
    # the road's start: footprint centre a + eps inside is fine, a - eps is off the road
    assert not hit(3.0, -box - 50 + a + eps, north) and hit(3.0, -box - 50 + a - eps, north)


# ---------------------------------------------------------------------- vehicle


def test_bicycle_turns_at_its_minimum_radius_and_respects_limits() -> None:
    w = IntersectionWorld(1)
    w.reset("straight", seed=0)
    w.place(0, 0.0, 0.0, 0.0, speed=3.0)
    hold = VEH.drag / VEH.max_accel  # throttle that just cancels the drag
    pts = []
    for _ in range(30):  # 3 s at 3 m/s on a circle of ~3.3 m in the middle of the box
        obs = w.step(np.array([[1.0, hold]])).obs
        pts.append(obs[0, :2])
    assert w.outcome[0] == Outcome.RUNNING
    assert obs[0, OBS_FIELDS.index("speed")] == pytest.approx(3.0)
    assert obs[0, OBS_FIELDS.index("steer")] == pytest.approx(1.0)
    pts = np.array(pts)
    # least-squares circle through the positions: x² + y² = 2 cx x + 2 cy y + k
    design = np.column_stack([2 * pts, np.ones(len(pts))])
    (cx, cy, k), *_ = np.linalg.lstsq(design, (pts**2).sum(axis=1), rcond=None)
    assert math.sqrt(k + cx**2 + cy**2) == pytest.approx(VEH.min_turn_radius, rel=0.01)
    assert cy > 0  # positive steer turns left
    # flat out: capped at 80 km/h; full brake: stops, never reverses
    w.place(0, 1.5 * 3.5, -62.0, math.pi / 2, speed=21.0)
    speeds = [w.step(np.array([[0.0, 1.0]])).obs[0, 4] for _ in range(8)]
    assert max(speeds) == pytest.approx(80 / 3.6)
    speeds = [w.step(np.array([[0.0, -1.0]])).obs[0, 4] for _ in range(40)]
    assert speeds[0] == pytest.approx(80 / 3.6 - (VEH.max_brake + VEH.drag) * CFG.dt)
    assert min(speeds) == 0.0 and speeds[-1] == 0.0
    assert w.outcome[0] == Outcome.RUNNING


def test_steering_rate_limit_when_configured() -> None:
    cfg = IntersectionConfig(vehicle=VehicleConfig(steer_rate_deg_s=100.0))
    w = IntersectionWorld(1, cfg)
    w.reset("straight", seed=1)
    w.place(0, 0.0, 0.0, 0.0, speed=2.0)
    steer = [w.step(np.array([[1.0, 0.0]])).obs[0, 5] for _ in range(5)]
    step = 10.0 / 40.0  # 100°/s for 0.1 s, as a fraction of the 40° limit
    assert steer == pytest.approx([step, 2 * step, 3 * step, 4 * step, 1.0])


# ---------------------------------------------------------------------- outcomes


def test_steering_off_the_right_edge_crashes_on_the_approach() -> None:
    w = IntersectionWorld(3)
    w.reset("straight", seed=2)
    _drive(w, lambda o: np.tile([-0.3, 0.3], (3, 1)))
    assert (w.outcome == Outcome.CRASH).all()
    assert (w.y < -GEO.box_half).all()
    corners_x = _corners(w)[:, 0]
    assert (corners_x.max(axis=0) >= GEO.half_width).all()  # touching the right edge
    assert (corners_x.min(axis=0) > 0).all()
    assert (w.time_s < 5.0).all()


def test_crossing_the_centre_line_outside_the_box_crashes() -> None:
    w = IntersectionWorld(3)
    w.reset("straight", seed=3)
    _drive(w, lambda o: np.tile([0.15, 0.3], (3, 1)))
    assert (w.outcome == Outcome.CRASH).all()
    assert (w.y < -GEO.box_half).all()
    corners_x = _corners(w)[:, 0]
    assert (corners_x.min(axis=0) <= 0).all()  # touching the centre line ...
    assert (corners_x.min(axis=0) > -0.5).all()  # ... on the step it is reached
    assert (w.x > 0).all()


def test_centre_line_is_not_solid_inside_the_box() -> None:
    w = IntersectionWorld(1)
    w.reset("straight", seed=0)
    w.place(0, 0.0, -5.0, math.pi / 2, speed=0.0)
    w.step(np.array([[0.0, -1.0]]))
    assert w.outcome[0] == Outcome.RUNNING
    w.place(0, 0.0, -GEO.box_half - 5.0, math.pi / 2, speed=0.0)
    w.step(np.array([[0.0, -1.0]]))
    assert w.outcome[0] == Outcome.CRASH


def test_reaching_another_exit_is_wrong_and_the_right_one_success() -> None:
    expert = IntersectionExpert()
    w = IntersectionWorld(4)
    told = ["straight", "right", "u-turn", "left"]  # what the world judges against
    driven = ["left", "left", "u-turn", "left"]  # where the expert actually goes
    w.reset(told, seed=[10, 11, 12, 13])
    _drive(w, lambda o: expert.act_batch(o, driven))
    assert w.outcome.tolist() == [Outcome.WRONG, Outcome.WRONG, Outcome.SUCCESS, Outcome.SUCCESS]
    assert [w.metrics(i).reached_goal for i in range(4)] == driven
    assert w.metrics(0).outcome == "wrong" and w.metrics(3).outcome == "success"


def test_standing_still_times_out_and_finished_cars_freeze() -> None:
    w = IntersectionWorld(2)
    w.reset("left", seed=4)
    acts = np.array([[0.0, -1.0], [-1.0, 1.0]])  # brake; steer off the road
    for _ in range(CFG.max_steps):
        w.step(acts)
    assert w.outcome.tolist() == [Outcome.TIMEOUT, Outcome.CRASH]
    assert w.time_s[0] == pytest.approx(CFG.time_limit_s)
    frozen = (w.observation().copy(), w.outcome.copy(), w.time_s.copy())
    step = w.step(np.ones((2, 2)))
    assert not step.finished.any()
    np.testing.assert_array_equal(step.obs, frozen[0])
    np.testing.assert_array_equal(step.outcomes, frozen[1])
    np.testing.assert_array_equal(w.time_s, frozen[2])
    assert w.metrics(0).as_dict() == {
        "outcome": "timeout",
        "time_s": 30.0,
        "collisions": None,
        "correct_drawer": None,
        "correct_object": None,
        "reached_goal": None,
    }


# ---------------------------------------------------------------------- expert


def test_expert_succeeds_on_every_goal() -> None:
    per_goal = 100
    goals = [g for g in GOALS for _ in range(per_goal)]
    w = IntersectionWorld(len(goals))
    w.reset(goals, seed=list(range(len(goals))))
    expert = IntersectionExpert()
    _drive(w, lambda o: expert.act_batch(o, goals))
    for gi, g in enumerate(GOALS):
        mine = w.goal_idx == gi
        rate = float((w.outcome[mine] == Outcome.SUCCESS).mean())
        assert rate >= 0.98, f"{g}: {rate}"
        assert w.time_s[mine].max() <= 0.7 * CFG.time_limit_s, g  # well within the limit


def test_expert_single_episode_protocol_matches_batch() -> None:
    env = IntersectionEnv()
    obs, _ = env.reset(seed=5, options={"goal": "u-turn"})
    expert = IntersectionExpert()
    expert.reset("u-turn", obs)
    batch = IntersectionExpert()
    done = False
    while not done:
        a = expert.act(obs)
        np.testing.assert_allclose(a, batch.act_batch(obs[None], "u-turn")[0])
        assert a.shape == (2,) and np.all(np.abs(a) <= 1)
        obs, reward, terminated, truncated, info = env.step(a.astype(np.float32))
        done = terminated or truncated
    assert info["outcome"] == "success" and reward == 1.0


# ---------------------------------------------------------------------- determinism


def test_identical_seeds_identical_rollouts() -> None:
    def rollout(seed: int) -> np.ndarray:
        w = IntersectionWorld(8)
        goals = [GOALS[i % 4] for i in range(8)]
        obs = w.reset(goals, seed=seed)
        noise = np.random.default_rng(seed + 1)
        expert = IntersectionExpert()
        frames = [obs]
        for _ in range(60):
            a = expert.act_batch(obs, goals) + noise.normal(0, 0.3, (8, 2))
            obs = w.step(a).obs
            frames.append(obs)
        return np.stack(frames)

    np.testing.assert_array_equal(rollout(7), rollout(7))
    assert not np.allclose(rollout(7)[0], rollout(8)[0])


def test_per_car_seeds_match_the_single_car_env() -> None:
    seeds = [3, 99, 12345]
    w = IntersectionWorld(3)
    batch = w.reset(["left", "right", "straight"], seed=seeds)
    for i, s in enumerate(seeds):
        env = IntersectionEnv()
        obs, _ = env.reset(seed=s, options={"goal": "straight"})
        np.testing.assert_allclose(obs, batch[i].astype(np.float32))
    # start jitter stays within its configured ranges (and so within the lane)
    w = IntersectionWorld(2000)
    obs = w.reset("straight", seed=0)
    st = CFG.start
    assert np.abs(obs[:, 0] - 1.5 * 3.5).max() <= st.lateral_jitter
    y_box = -GEO.box_half
    assert np.abs((y_box - obs[:, 1]) - st.distance_to_box).max() <= st.longitudinal_jitter
    assert obs[:, 4].min() >= st.speed_min and obs[:, 4].max() <= st.speed_max
    assert not w.crashed_now().any()


# ---------------------------------------------------------------------- gym env


def test_env_passes_gymnasium_checker() -> None:
    check_env(IntersectionEnv(), skip_render_check=True)


def test_env_goal_from_seed_and_info() -> None:
    env = IntersectionEnv()
    drawn = {env.reset(seed=s)[1]["goal"] for s in range(40)}
    assert drawn == set(GOALS)
    assert env.reset(seed=3)[1]["goal"] == env.reset(seed=3)[1]["goal"]
    obs, info = env.reset(seed=3, options={"goal": "right"})
    assert info["goal"] == "right" and info["outcome"] == "running"
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(np.array([0.1, 0.5], dtype=np.float32))
    assert reward == 0.0 and not terminated and not truncated
    assert set(info["metrics"]) >= {"outcome", "time_s", "collisions", "reached_goal"}
    assert info["metrics"]["collisions"] is None
    assert info["metrics"]["time_s"] == pytest.approx(0.1)


def test_env_timeout_is_truncation() -> None:
    env = IntersectionEnv(IntersectionConfig(time_limit_s=2.0))
    env.reset(seed=0, options={"goal": "left"})
    results = [env.step(np.array([0.0, -1.0], dtype=np.float32)) for _ in range(20)]
    assert [r[3] for r in results] == [False] * 19 + [True]
    assert not any(r[2] for r in results)
    assert results[-1][4]["outcome"] == "timeout"
    with pytest.raises(RuntimeError, match="ended"):
        env.step(np.zeros(2, dtype=np.float32))


def test_scene_and_poses() -> None:
    env = IntersectionEnv()
    env.reset(seed=0, options={"goal": "left"})
    scene = env.scene()
    assert isinstance(scene, SceneDescription)
    assert scene.camera == {"mode": "chase", "body": "car"}
    bodies = {b.name: b for b in scene.bodies}
    assert bodies["road"].static and not bodies["car"].static
    assert bodies["car"].geoms[0].kind == "box"
    names = {g.name for g in bodies["road"].geoms}
    assert {f"exit:{g}" for g in GOALS} <= names
    assert {"line:centre-south", "line:edge-se"} <= names
    for g in bodies["road"].geoms:
        assert g.kind in ("polygon", "polyline") and g.vertices.shape[1] == 3
    poses = env.poses()
    assert set(poses) == set(bodies)
    pos, quat = poses["car"]
    np.testing.assert_allclose(pos[:2], env.tracked_position())
    assert np.linalg.norm(quat) == pytest.approx(1.0)
    yaw = 2 * math.atan2(quat[3], quat[0])
    assert math.cos(yaw - env.world.yaw[0]) == pytest.approx(1.0)


# ---------------------------------------------------------------------- bad input


def test_unknown_goal_is_a_clear_value_error() -> None:
    for call in (
        lambda: IntersectionEnv().reset(seed=0, options={"goal": "backflip"}),
        lambda: IntersectionWorld(2).reset(["left", "backflip"], seed=0),
        lambda: IntersectionExpert().reset("backflip", np.zeros(len(OBS_FIELDS))),
    ):
        with pytest.raises(UnknownGoalError, match="expected one of") as err:
            call()
        assert isinstance(err.value, ValueError)
        assert all(g in str(err.value) for g in GOALS)


def test_wrong_action_shape_is_a_value_error() -> None:
    env = IntersectionEnv()
    env.reset(seed=0)
    for bad in (np.zeros(3), np.zeros((1, 2)), np.zeros(()), "fast"):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    w = IntersectionWorld(3)
    w.reset("left", seed=0)
    for bad in (np.zeros((2, 2)), np.zeros((3, 3)), np.zeros(6)):
        with pytest.raises(ValueError, match="action"):
            w.step(bad)
    with pytest.raises(ValueError, match="goals"):
        w.reset(["left", "right"], seed=0)
    with pytest.raises(ValueError, match="seeds"):
        w.reset("left", seed=[1, 2])


def test_nan_and_inf_actions_never_reach_the_state() -> None:
    w = IntersectionWorld(4)
    w.reset("straight", seed=0)
    bad = np.array([[np.nan, np.nan], [np.inf, -np.inf], [-np.inf, np.inf], [np.nan, 1e300]])
    for _ in range(30):
        obs = w.step(bad).obs
        assert np.isfinite(obs).all()
    assert np.isfinite(w.time_s).all()
    env = IntersectionEnv()
    env.reset(seed=0)
    obs, *_ = env.step(np.array([np.nan, np.inf], dtype=np.float32))
    assert np.isfinite(obs).all()


def test_config_validation() -> None:
    with pytest.raises(IntersectionConfigError, match="lane_width"):
        RoadConfig(lane_width=0)
    with pytest.raises(IntersectionConfigError, match="u_turn_depth"):
        RoadConfig(u_turn_depth=50.0)
    with pytest.raises(IntersectionConfigError, match="max_steer"):
        VehicleConfig(max_steer_deg=95)
    with pytest.raises(IntersectionConfigError, match="time_limit_s"):
        IntersectionConfig(time_limit_s=0.0)
    with pytest.raises(IntersectionConfigError, match="jitter"):
        IntersectionWorld(1, IntersectionConfig(start=StartConfig(lateral_jitter=1.5)))
    with pytest.raises(ValueError, match="at least one car"):
        IntersectionWorld(0)


def test_bench_reports_a_rate() -> None:
    result = bench_intersection(n=16, steps=5, repeats=2)
    assert result["n"] == 16 and result["steps"] == 5 and result["actions"] == "expert"
    assert result["vehicle_steps_per_s"] > 0 and result["running_at_end"] == 16


def test_range_sensor_reads_distances_to_the_solid_lines() -> None:
    """In the right lane heading north: 1.75 m to the road edge, 5.25 m to the centre line."""
    w = IntersectionWorld(1)
    w.reset("straight", seed=0)
    w.place(0, 1.5 * 3.5, -40.0, math.pi / 2, speed=0.0)
    obs = w.step(np.array([[0.0, -1.0]])).obs[0]
    reading = dict(zip(OBS_FIELDS, obs, strict=True))
    assert reading["range_r90"] == pytest.approx(1.75)
    assert reading["range_l90"] == pytest.approx(5.25)
    assert reading["range_r30"] == pytest.approx(1.75 / math.sin(math.radians(30)))
    assert reading["range_0"] == pytest.approx(RANGE_MAX_M)  # nothing ahead within reach
    # 0.3 m of drift to the right is 0.3 m less on the right ray
    w.place(0, 1.5 * 3.5 + 0.3, -40.0, math.pi / 2, speed=0.0)
    obs = w.step(np.array([[0.0, -1.0]])).obs[0]
    assert obs[OBS_FIELDS.index("range_r90")] == pytest.approx(1.45)
    # heading east along the centre of the east road's outbound right lane: edge at 1.75 m
    w.place(0, GEO.box_half + 10.0, -5.25, 0.0, speed=0.0)
    obs = w.step(np.array([[0.0, -1.0]])).obs[0]
    assert obs[OBS_FIELDS.index("range_r90")] == pytest.approx(1.75)
    assert obs[OBS_FIELDS.index("range_l90")] == pytest.approx(5.25)
    # a ray straight at a kerb arc: from the box centre towards the south-east kerb's centre
    b, r = GEO.box_half, GEO.kerb_radius
    d = GEO.ranges(
        np.zeros(1), np.zeros(1), np.array([math.sqrt(0.5)]), np.array([-math.sqrt(0.5)])
    )
    assert d[0, OBS_FIELDS.index("range_0") - 6] == pytest.approx(b * math.sqrt(2) - r, abs=0.01)


def test_observation_space_holds_the_range_readings() -> None:
    env = IntersectionEnv()
    obs, _ = env.reset(seed=0, options={"goal": "left"})
    assert obs.shape == (len(OBS_FIELDS),)
    assert env.observation_space.contains(obs)
    assert (obs[6:] > 0).all() and (obs[6:] <= RANGE_MAX_M).all()
