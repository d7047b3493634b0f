"""The scene bridge: every task's scene builds in a real viser server with typed handles, poses
update only what moved, bad poses are skipped and counted, the goal marker, the cameras."""

from __future__ import annotations

import socket
import urllib.request
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import viser

from app.viewer.cameras import ChaseCamera, TableCamera, table_top, view_heading_deg
from app.viewer.geometry import SceneBuildError, capsule_mesh, triangulate_polygon
from app.viewer.scene import GOAL_RGB, SceneView
from app.viewer.server import LiveViewer
from sim.intersection import GOALS
from sim.scene import Body, Geom, SceneDescription
from sim.tasks import make_env


def _area2d(v: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = v[faces[:, 0], :2], v[faces[:, 1], :2], v[faces[:, 2], :2]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    return float(np.abs(cross).sum() / 2)


def _shoelace(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


@pytest.mark.parametrize("reverse", [False, True])
def test_triangulate_concave_polygon(reverse: bool) -> None:
    # an L shape (concave), either winding
    v = np.array([[0, 0, 0], [4, 0, 0], [4, 1, 0], [1, 1, 0], [1, 3, 0], [0, 3, 0]], float)
    if reverse:
        v = v[::-1].copy()
    f = triangulate_polygon(v)
    assert f.shape == (len(v) - 2, 3)
    assert _area2d(v, f) == pytest.approx(_shoelace(v))  # no overlap, no hole


def test_triangulate_rejects_bad_polygons() -> None:
    with pytest.raises(SceneBuildError, match="degenerate"):
        triangulate_polygon(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float))
    with pytest.raises(SceneBuildError, match="K >= 3"):
        triangulate_polygon(np.zeros((2, 3)))
    with pytest.raises(SceneBuildError, match="finite"):
        triangulate_polygon(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]))


def test_capsule_mesh_is_consistent() -> None:
    v, f = capsule_mesh(0.1, 0.3)
    assert f.max() < len(v) and v[:, 2].max() == pytest.approx(0.4)
    assert np.linalg.norm(v[:, :2], axis=1).max() <= 0.1 + 1e-6


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def intersection() -> Any:
    e = make_env("intersection")
    e.reset(seed=0)
    return e


def test_intersection_builds_with_typed_handles(
    server: viser.ViserServer, intersection: Any
) -> None:
    scene = intersection.scene()
    view = SceneView(server, scene)
    assert set(view.bodies) == {"road", "car"}
    road = view.bodies["road"]
    assert len(road.geoms) == len(scene.bodies[0].geoms)
    kinds = {g.name: g.kind for g in scene.bodies[0].geoms}
    for name, handle in road.geoms.items():
        expected = viser.MeshHandle if kinds[name] == "polygon" else viser.LineSegmentsHandle
        assert isinstance(handle, expected), name
    assert all(isinstance(h, viser.BoxHandle) for h in view.bodies["car"].geoms.values())
    # poses: everything the first time, then only what moved
    assert view.update(intersection.poses()) == 2
    assert view.update(intersection.poses()) == 0
    intersection.step(np.array([0.2, 1.0]))
    assert view.update(intersection.poses()) == 1
    pos, quat = intersection.poses()["car"]
    np.testing.assert_allclose(view.bodies["car"].frame.position, pos)
    np.testing.assert_allclose(view.bodies["car"].frame.wxyz, quat / np.linalg.norm(quat))
    # the chase camera follows the car, behind it and above
    cam, look = view.camera_pose()
    assert cam[2] > pos[2] + 1.0 and np.linalg.norm(look[:2] - pos[:2]) < 20


def test_bad_poses_are_skipped_not_raised(server: viser.ViserServer, intersection: Any) -> None:
    view = SceneView(server, intersection.scene())
    good = intersection.poses()
    bad = dict(good)
    bad["ghost"] = (np.zeros(3), np.array([1.0, 0, 0, 0]))
    bad["car"] = (np.array([np.nan, 0, 0]), np.array([1.0, 0, 0, 0]))
    bad["road"] = (np.zeros(3), np.zeros(4))  # zero quaternion
    assert view.update(bad) == 0
    assert view.rejected == {"ghost": 1, "car": 1, "road": 1}
    assert view.update("not a dict") == 0  # type: ignore[arg-type]
    assert view.update(good) == 2


def test_goal_marker(server: viser.ViserServer, intersection: Any) -> None:
    view = SceneView(server, intersection.scene(), goal="left")
    markers = view.marker_geoms()
    assert set(markers) == set(GOALS)
    assert markers["left"].visible and tuple(markers["left"].color) == GOAL_RGB
    assert all(not h.visible for g, h in markers.items() if g != "left")
    assert markers["left"].opacity == 0.8
    color, opacity = view._marker_colors[("exit:", "right")]
    view.set_goal(None)
    assert all(h.visible for h in markers.values())
    assert tuple(markers["right"].color) == color and markers["left"].opacity == opacity
    with pytest.raises(ValueError, match="no marker"):
        view.set_goal("north pole")


@pytest.mark.parametrize("task", ["block-choice", "drawers"])
def test_panda_scenes_build(server: viser.ViserServer, task: str) -> None:
    env = make_env(task)
    env.reset(seed=0)
    scene = env.scene()
    view = SceneView(server, scene)
    meshes = [h for b in view.bodies.values() for h in b.geoms.values()]
    assert len(meshes) == sum(len(b.geoms) for b in scene.bodies)
    assert view.update(env.poses()) == len(scene.bodies)
    env.step(np.array([1.0, 0, 0, 0, 0, 0, 1.0]))
    moved = view.update(env.poses())
    assert 1 <= moved < len(scene.bodies)  # the arm moved, the table did not
    assert view.camera_pose()[0].shape == (3,)


@pytest.mark.parametrize("task", ["block-choice", "drawers"])
def test_panda_camera_sees_the_whole_table_from_beside_the_arm(
    server: viser.ViserServer, task: str
) -> None:
    env = make_env(task)
    env.reset(seed=0)
    scene = env.scene()
    view = SceneView(server, scene)
    lo, hi = table_top(scene)
    np.testing.assert_allclose([*lo[:2], *hi[:2], hi[2]], [-0.3, -0.8, 1.0, 0.8, 0.0], atol=1e-9)
    cam, look = view.camera_pose()
    assert view.camera["mode"] == "fixed" and not np.allclose(cam, scene.camera["position"])
    # it looks at the workspace: above the table top, inside its bounds
    assert np.all(lo[:2] < look[:2]) and np.all(look[:2] < hi[:2])
    assert hi[2] <= look[2] <= hi[2] + 0.5
    # from the robot's right side, about 40-45° down, well outside the robot's base footprint
    base = env.poses()["panda0_link0"][0]
    assert np.linalg.norm(cam[:2] - base[:2]) > 1.0 and cam[1] < lo[1]
    elevation = np.degrees(np.arctan2(cam[2] - look[2], np.linalg.norm(cam[:2] - look[:2])))
    assert 35.0 <= elevation <= 50.0
    assert view.heading_deg() == pytest.approx(90.0)  # the arm's input map turns with it
    # the whole table top is in a 1.2:1 view, and so is every prop and the gripper, every episode
    camera = TableCamera()
    corners = np.array([[x, y, hi[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    assert camera.fits(cam, look, corners)
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        poses = env.poses()
        props = np.array([p for n, (p, _) in poses.items() if not n.startswith("panda")])
        assert camera.fits(cam, look, np.vstack([props, obs[None, :3]]))
        # no link of the arm's start pose lies on the line of sight to a prop
        arm = np.array([p for n, (p, _) in poses.items() if n.startswith("panda0_link")][1:])
        arm = np.vstack([arm, obs[None, :3]])  # links 1-7 and the gripper's centre
        for p in props:
            d = p - cam
            t = np.clip((arm - cam) @ d / (d @ d), 0.0, 1.0)
            miss = np.linalg.norm(cam + t[:, None] * d - arm, axis=1)
            assert miss.min() > 0.03, (seed, p, miss.min())
    # the scene's own camera when asked for
    own = SceneView(server, scene, table_camera=None)
    np.testing.assert_allclose(own.camera_pose()[0], scene.camera["position"])


def test_table_camera_is_only_for_fixed_cameras_over_a_table(
    server: viser.ViserServer, intersection: Any
) -> None:
    assert table_top(intersection.scene()) is None
    assert TableCamera().camera(intersection.scene()) is None
    view = SceneView(server, intersection.scene())
    assert view.camera["mode"] == "chase" and view.heading_deg() == 0.0
    top = Geom("box", size=(1.0, 0.5, 0.02), pos=(2.0, 0.0, -0.02), name="table")
    scene = SceneDescription("t", [Body("world", [top], static=True)])
    cam = TableCamera(azimuth_deg=0.0, elevation_deg=45.0).camera(scene)
    assert cam is not None and cam["look_at"][:2] == (2.0, 0.0)
    assert view_heading_deg(cam) == pytest.approx(0.0)
    assert cam["position"][0] < 1.0 and cam["position"][2] > 0.5  # behind the table, above it
    with pytest.raises(ValueError, match="elevation"):
        TableCamera(elevation_deg=90.0)


def _geom_scene(geom: Geom, camera: dict | None = None) -> SceneDescription:
    return SceneDescription("t", [Body("b", [geom])], camera=camera or {})


def test_bad_geoms_are_clear_errors(server: viser.ViserServer) -> None:
    bad_faces = Geom("mesh", vertices=np.zeros((3, 3)), faces=np.array([[0, 1, 5]]), name="m")
    with pytest.raises(SceneBuildError, match=r"body 'b', geom 0 \('m'\).*out of range"):
        SceneView(server, _geom_scene(bad_faces))
    with pytest.raises(SceneBuildError, match="box needs 3"):
        SceneView(server, _geom_scene(Geom("box", size=(1.0,))))
    with pytest.raises(SceneBuildError, match="unknown geom kind"):
        SceneView(server, _geom_scene(Geom("torus")))  # type: ignore[arg-type]
    with pytest.raises(SceneBuildError, match="camera mode"):
        SceneView(server, _geom_scene(Geom("sphere", size=(1.0,)), {"mode": "orbit"}))
    with pytest.raises(SceneBuildError, match="unknown body"):
        SceneView(server, _geom_scene(Geom("sphere", size=(1.0,)), {"mode": "chase", "body": "x"}))
    dupes = SceneDescription("t", [Body("a"), Body("a")])
    with pytest.raises(SceneBuildError, match="duplicate"):
        SceneView(server, dupes)


def test_chase_camera_target() -> None:
    cam = ChaseCamera(distance=10, height=5, look_ahead=8, look_height=0.5)
    yaw = np.pi / 2  # heading +y
    q = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    c, look = cam.target(np.array([1.0, 2.0, 0.0]), q)
    np.testing.assert_allclose(c, [1.0, -8.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(look, [1.0, 10.0, 0.5], atol=1e-9)
    with pytest.raises(ValueError, match="smoothing"):
        ChaseCamera(smoothing=1.0)


def test_live_viewer_start_and_stop(intersection: Any) -> None:
    v = LiveViewer.start(intersection.scene(), goal="right", dark_mode=True)
    try:
        assert v.port > 0 and v.running
        with urllib.request.urlopen(f"http://127.0.0.1:{v.port}/", timeout=20) as r:
            assert r.status == 200  # viser's own client: the server is up on that port
        assert v.update(intersection.poses()) == 2
        assert v.view.goal == "right"
    finally:
        v.stop()
    v.stop()  # idempotent
    assert not v.running
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", v.port)) != 0
    with pytest.raises(ValueError, match="port"):
        LiveViewer.start(intersection.scene(), port=70000)


def _connected_client(viewer: LiveViewer) -> Any:
    """A protocol-level viser client (a thread) connected to ``viewer`` that has reported its
    camera, as a browser's viewer does; returns the server's handle of it."""
    import asyncio
    import threading
    import time

    from websockets.asyncio.client import connect

    from app.bench_clients import camera_message, viser_messages
    from app.proxy import VISER_SUBPROTOCOL
    from app.viewer.server import VIEWER_SECRET_HEADER, viewer_secret

    async def client() -> None:
        url = f"ws://127.0.0.1:{viewer.port}/"
        async with connect(
            url,
            subprotocols=[VISER_SUBPROTOCOL],  # type: ignore[list-item]
            max_size=None,
            additional_headers={VIEWER_SECRET_HEADER: viewer_secret()},  # as the proxy does
        ) as ws:
            async for msg in ws:
                if any(m["type"] == "ReplayDoneMessage" for m in viser_messages(msg)):
                    await ws.send(camera_message([0.0, -60.0, 5.0], [0.0, -50.0, 0.0]))

    threading.Thread(target=lambda: asyncio.run(client()), daemon=True).start()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        for c in viewer.server.get_clients().values():
            if c.camera._state.update_timestamp != 0.0:
                return c
        time.sleep(0.05)
    raise AssertionError("the client never reported its camera")


def test_the_chase_camera_moves_a_client_as_the_setters_do(intersection: Any) -> None:
    """move_camera sends the messages viser's position and look_at setters send (none when
    nothing moved beyond their tolerance) and keeps the same camera for the client."""
    from app.viewer.camera_moves import move_camera

    viewer = LiveViewer.start(intersection.scene(), shadows=False)
    try:
        client = _connected_client(viewer)
        state, conn = client.camera._state, client._websock_connection
        sent: list[Any] = []
        queue = conn.queue_message
        conn.queue_message = lambda m: (sent.append(m), queue(m))[1]
        moves = [
            ([0.0, -58.0, 5.0], [0.0, -48.0, 0.0]),  # both move
            ([0.0, -58.0, 5.0], [0.0, -48.0, 0.0]),  # nothing moved: nothing sent
            ([0.0, -58.0, 5.0], [0.5, -48.0, 0.0]),  # the look-at point only
            ([0.0, -57.999999, 5.0], [0.5, -48.0, 0.0]),  # below the tolerance
            ([1.0, -57.0, 5.0], [2.0, -47.0, 0.0]),  # moved together: no second look-at
            ([1.0, -56.0, 4.0], [2.0, -47.0, 0.5]),
        ]
        for pos, look in moves:
            before = (state.position.copy(), state.look_at.copy())
            sent.clear()
            with client.atomic():
                client.camera.position = tuple(pos)
                client.camera.look_at = tuple(look)
            by_setters, kept = list(sent), (state.position.copy(), state.look_at.copy())
            state.position, state.look_at = before
            sent.clear()
            with client.atomic():
                assert move_camera(client, pos, look)
            assert sent == by_setters, (pos, look)
            np.testing.assert_array_equal(state.position, kept[0])
            np.testing.assert_array_equal(state.look_at, kept[1])
        with pytest.raises(ValueError, match="finite"):
            move_camera(client, [np.nan, 0.0, 0.0], [0.0, 0.0, 0.0])
    finally:
        viewer.stop()


def test_all_close_agrees_with_numpy_on_finite_vectors() -> None:
    from app.viewer.geometry import all_close

    rng = np.random.default_rng(0)
    for _ in range(2000):
        b = rng.normal(scale=10.0 ** rng.integers(-3, 3), size=3)
        a = b + rng.normal(scale=10.0 ** rng.integers(-9, -3), size=3)
        for rtol, atol in ((1e-5, 1e-8), (0.0, 1e-6)):
            assert all_close(a, b, rtol, atol) == np.allclose(a, b, rtol=rtol, atol=atol)
    assert not all_close([np.nan, 0.0, 0.0], [np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="shapes"):
        all_close([0.0, 0.0], [0.0, 0.0, 0.0])
