"""The smoother, clearer view: a control frame's intermediate pose batches (the arm's physics
states, the car's interpolated pose) leave the recorded trajectory bit for bit the same; the
live path produces the study's batches per frame; the pacer hands them out at their times,
the newest first when behind; the arm's depth cue is in the viser scene only when asked and
follows the gripper; the ``[view]`` section round-trips with the study."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import fields
from typing import Any

import numpy as np
import pytest
import viser

from app.viewer.depth_cue import CUE_ROOT, LIFT
from app.viewer.geometry import quat_rotate
from app.viewer.pacing import PosePacer, frame_view
from app.viewer.scene import SceneView
from sim.scene import ViewFrames, frame_poses
from sim.tasks import make_env, task_spec
from study.config import ConditionConfig, StudyConfig, ViewConfig
from study.corruption import CorruptionConfig
from study.errors import StudyConfigError
from study.runner import (
    LiveInput,
    ScriptedInput,
    TrialControl,
    TrialPlan,
    make_trial_env,
    run_trial,
)

SMOOTH = ViewConfig()  # the study's default
STEPS = SMOOTH.display_steps(0.1)


def _plan(task: str, time_limit_s: float = 3.0, view: ViewConfig = SMOOTH) -> TrialPlan:
    spec = task_spec(task)
    return TrialPlan(
        trial_id=None,
        task=task,
        goal=spec.goals[0],
        seed=11,
        condition=ConditionConfig(label="No Copilot"),
        corruption=CorruptionConfig.preset("paper"),  # seeded noise and delays: a real trial
        time_limit_s=time_limit_s,
        control_dt=spec.control_dt,
        view=view,
    )


def _run(task: str, steps: int) -> tuple[Any, list[int]]:
    plan = _plan(task)
    actions = np.random.default_rng(4).uniform(-1.0, 1.0, (40, task_spec(task).action_dim))
    envs: list[Any] = []
    batches: list[int] = []

    def factory(name: str) -> Any:
        env = make_trial_env(name, plan.time_limit_s)
        env.display_steps = steps
        envs.append(env)
        return env

    def hook(frame: int, obs: Any, executed: Any, info: dict[str, Any], cframe: Any) -> None:
        batches.append(len(frame_poses(envs[0])))

    result = run_trial(plan, ScriptedInput(actions), env_factory=factory, on_frame=hook)
    return result, batches


def test_the_default_view_moves_at_least_three_times_per_control_period() -> None:
    assert STEPS >= 3 and ViewConfig(update_hz=10).display_steps(0.1) == 1


@pytest.mark.parametrize("task", ["block-choice", "drawers", "intersection"])
def test_the_trajectory_is_the_same_bit_for_bit_with_the_smoother_view(task: str) -> None:
    plain, plain_batches = _run(task, 1)
    smooth, smooth_batches = _run(task, STEPS)
    assert set(plain_batches) == {1} and set(smooth_batches) == {STEPS}
    assert smooth.frames.n == plain.frames.n > 10
    for f in fields(plain.frames):
        if f.name == "t":  # the virtual clock's: equal too, but not what is at stake
            continue
        a, b = getattr(plain.frames, f.name), getattr(smooth.frames, f.name)
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), f.name
    assert (smooth.status, smooth.outcome, smooth.metrics) == (
        plain.status,
        plain.outcome,
        plain.metrics,
    )


def test_the_arms_batches_are_its_physics_states_between_two_frames() -> None:
    env = make_env("block-choice")
    env.display_steps = STEPS
    env.reset(seed=2)
    env.step(np.array([1.0, 0.5, -0.5, 0, 0, 0, 0]))
    env.step(np.array([1.0, 0.5, -0.5, 0, 0, 0, 0]))
    batches = env.frame_poses()
    assert len(batches) == STEPS
    hand = [b["panda0_link7"][0] for b in batches]
    assert all(np.array_equal(batches[-1][k][0], env.poses()[k][0]) for k in batches[-1])
    steps = [float(np.linalg.norm(b - a)) for a, b in zip(hand, hand[1:], strict=False)]
    assert all(s > 1e-5 for s in steps)  # the hand moved between the batches


def test_the_cars_batches_are_interpolated_between_two_frames() -> None:
    env = make_env("intersection")
    env.display_steps = STEPS
    env.reset(seed=2, options={"goal": "left"})
    assert len(env.frame_poses()) == 1  # nothing stepped yet: the pose alone
    for _ in range(5):
        env.step(np.array([0.3, 1.0]))
    before = env.world.x[0], env.world.y[0]
    env.step(np.array([0.3, 1.0]))
    batches = env.frame_poses()
    assert len(batches) == STEPS
    xs = [float(b["car"][0][0]) for b in batches]
    assert xs[-1] == float(env.world.x[0]) and np.array_equal(
        batches[-1]["car"][1], env.poses()["car"][1]
    )
    lo, hi = sorted((float(before[0]), xs[-1]))
    assert all(lo <= x <= hi for x in xs) and len(set(xs)) == STEPS


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs a fork server")
@pytest.mark.parametrize(
    ("update_hz", "expected"), [(SMOOTH.update_hz, STEPS), (30.0, 3), (10.0, 1)]
)
def test_the_live_path_sends_the_studys_batches_with_every_control_frame(
    update_hz: float, expected: int
) -> None:
    from study.trial_process import TrialProcess

    plan = _plan("block-choice", time_limit_s=0.5, view=ViewConfig(update_hz=update_hz))
    source = LiveInput(7, stale_after_s=None)
    source.push([0.5, 0.0, -0.3, 0, 0, 0, 0], seq=1, t=0.0)
    proc = TrialProcess(plan, source, 7)
    proc.wait_ready()
    views: list[ViewFrames] = []
    result = proc.run(
        plan, TrialControl(), lambda f, o, e, info, c: views.append(info["view_poses"])
    )
    assert result.status == "completed" and len(views) == result.frames.n == 5
    assert [len(v.poses) for v in views] == [expected] * 5
    assert all(v.spacing_s == pytest.approx(0.1 / expected) for v in views)
    assert [v.t0 for v in views] == sorted(v.t0 for v in views)


def _frames(t0: float, n: int = 3, spacing: float = 0.03) -> ViewFrames:
    return ViewFrames(
        t0,
        spacing,
        [{"car": (np.array([float(i), 0, 0]), np.array([1.0, 0, 0, 0]))} for i in range(n)],
    )


def _x(batch: Any) -> float:
    poses, _ = batch
    return float(poses["car"][0][0])


def test_the_pacer_hands_each_batch_out_at_its_time() -> None:
    pacer = PosePacer()
    pacer.push(_frames(100.0))
    assert pacer.next_due() == 100.0 and pacer.take(99.99) is None
    first = pacer.take(100.0)
    assert first is not None and _x(first) == 0.0 and first[1] == pytest.approx(1 / 3)
    assert pacer.take(100.01) is None and pacer.next_due() == pytest.approx(100.03)
    assert _x(pacer.take(100.03)) == 1.0 and _x(pacer.take(100.07)) == 2.0
    assert pacer.next_due() is None and pacer.skipped == 0


def test_a_pacer_behind_hands_out_the_newest_due_batch_and_a_new_frame_replaces_the_rest() -> None:
    pacer = PosePacer()
    pacer.push(_frames(100.0))
    late = pacer.take(100.05)  # two were due: the newer one, covering both shares
    assert late is not None and _x(late) == 1.0 and late[1] == pytest.approx(2 / 3)
    assert pacer.skipped == 1
    pacer.push(_frames(100.1))  # the third of the last frame was never shown
    assert pacer.skipped == 2 and _x(pacer.take(100.1)) == 0.0
    pacer.clear()  # a pose shown at once: the rest of the frame never follows it
    assert pacer.next_due() is None and pacer.take(200.0) is None and pacer.skipped == 4


def test_frame_view_takes_the_trial_processs_batches_or_makes_them() -> None:
    env = make_env("intersection")
    env.display_steps = STEPS
    env.reset(seed=1)
    env.step(np.array([0.0, 1.0]))
    made = frame_view({}, env, 0.1)
    assert len(made.poses) == STEPS and made.spacing_s == pytest.approx(0.1 / STEPS)
    given = _frames(5.0)
    assert frame_view({"view_poses": given}, env, 0.1) is given


# --- the depth cue ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def _cue_nodes(server: viser.ViserServer) -> set[str]:
    return {n for n in server.scene._handle_from_node_name if n.startswith(CUE_ROOT + "/")}


@pytest.mark.parametrize("task", ["block-choice", "drawers"])
def test_the_depth_cue_follows_the_gripper_over_the_table(
    server: viser.ViserServer, task: str
) -> None:
    env = make_env(task)
    env.reset(seed=3)
    view = SceneView(server, env.scene(), depth_cues=True)
    cue = view.depth_cue
    assert cue is not None and _cue_nodes(server) == {
        f"{CUE_ROOT}/disc",
        f"{CUE_ROOT}/disc/rim",
        f"{CUE_ROOT}/drop",
    }
    for action in ([1.0, 0.6, -1.0], [-0.5, -1.0, 0.5]):
        for _ in range(4):
            env.step(np.array([*action, 0, 0, 0, 0]))
        view.update(env.poses())
        ee = env.tracked_position()
        x, y, z = cue.disc.position
        assert (x, y) == pytest.approx((ee[0], ee[1]), abs=1e-5)
        assert z == pytest.approx(cue.surface_z + LIFT) and cue.surface_z < ee[2]
        top, foot = np.asarray(cue.line.points)[0]
        assert top == pytest.approx(ee, abs=1e-5) and foot == pytest.approx((x, y, z), abs=1e-6)
    assert cue.disc.visible and cue.line.visible
    obs_before = env._obs().copy()
    view.update(env.poses())
    assert np.array_equal(env._obs(), obs_before)  # the cue is the viewer's alone
    cue.disc.remove()
    cue.line.remove()


def test_the_depth_cue_lands_on_the_block_under_the_gripper(server: viser.ViserServer) -> None:
    env = make_env("block-choice")
    env.reset(seed=5)
    scene = env.scene()
    view = SceneView(server, scene, depth_cues=True)
    cue = view.depth_cue
    assert cue is not None
    poses = env.poses()
    block = next(g for b in scene.bodies if b.name == "red_block" for g in b.geoms)
    centre = poses["red_block"][0]
    top = float(centre[2] + block.size[2])
    tool_pos, tool_quat = poses[cue.body]
    for height, expected in ((0.05, top), (-0.5 * block.size[2], cue.table_z)):
        # the tool body posed (in the view only) so the tool point is over the block's centre
        point = np.array([centre[0], centre[1], top + height])
        moved = {**poses, cue.body: (point - quat_rotate(tool_quat, cue.offset), tool_quat)}
        view.update(moved)
        assert cue.surface_z == pytest.approx(expected)  # inside the block: the table below
        assert np.asarray(cue.disc.position) == pytest.approx((*point[:2], expected + LIFT))
    view.update({**poses, cue.body: (tool_pos, tool_quat)})
    assert cue.surface_z == pytest.approx(cue.table_z)  # beside the blocks: the table
    cue.disc.remove()
    cue.line.remove()


def test_no_depth_cue_when_off_or_without_a_table(server: viser.ViserServer) -> None:
    arm = make_env("block-choice")
    arm.reset(seed=0)
    assert SceneView(server, arm.scene(), depth_cues=False).depth_cue is None
    assert not _cue_nodes(server)
    car = make_env("intersection")
    car.reset(seed=0)
    assert SceneView(server, car.scene(), depth_cues=True).depth_cue is None
    assert not _cue_nodes(server)


# --- the config --------------------------------------------------------------------------------


def test_the_view_section_round_trips_with_the_study() -> None:
    cfg = StudyConfig.parse(
        {"task": "drawers", "view": {"depth_cues": False, "update_hz": 20}}
    ).resolved()
    again = StudyConfig.model_validate(cfg.snapshot())
    assert again.view == cfg.view == ViewConfig(depth_cues=False, update_hz=20.0)
    assert again.view.display_steps(0.1) == 2
    default = StudyConfig.parse({"task": "drawers"})
    assert default.view.depth_cues is True and default.view == ViewConfig()


@pytest.mark.parametrize(
    "view", [{"update_hz": 5}, {"update_hz": 120}, {"depth_cues": "maybe"}, {"shadow": True}]
)
def test_a_bad_view_section_names_the_field(view: dict[str, Any]) -> None:
    with pytest.raises(StudyConfigError, match=r"view\."):
        StudyConfig.parse({"task": "block-choice", "view": view})


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs a fork server")
def test_the_viewer_process_paces_a_frames_batches_and_skips_the_overdue() -> None:
    """Through the real hand-over (the seqlock block and the doorbell): a frame's batches are
    all applied or counted as skipped; a frame whose time is long past shows its newest batch
    only."""
    import time

    from app.viewer.process import ViewerProcess

    env = make_env("intersection")
    env.display_steps = STEPS
    env.reset(seed=1, options={"goal": "left"})
    with ViewerProcess.start(env.scene(), shadows=False) as viewer:

        def settled(total: int) -> tuple[int, int]:
            deadline = time.monotonic() + 30.0
            while viewer.updates + viewer.skipped < total and time.monotonic() < deadline:
                time.sleep(0.05)
            return viewer.updates, viewer.skipped

        env.step(np.array([0.0, 1.0]))
        batches = env.frame_poses()
        viewer.update(ViewFrames(time.monotonic(), 0.2, batches))  # spread over 0.6 s
        applied, skipped = settled(STEPS)
        assert applied + skipped == STEPS and applied >= 1
        env.step(np.array([0.0, 1.0]))
        viewer.update(ViewFrames(time.monotonic() - 10.0, 0.025, env.frame_poses()))
        assert settled(2 * STEPS) == (applied + 1, skipped + STEPS - 1)
        assert viewer.failures == 0


def test_a_viewer_on_this_processs_threads_paces_a_frame_too() -> None:
    """Without a fork server the viewer runs here; its pacer thread applies the newest due
    batch of a frame and skips the overdue ones."""
    import time

    from app.viewer.server import LiveViewer

    env = make_env("intersection")
    env.display_steps = STEPS
    env.reset(seed=1, options={"goal": "left"})
    env.step(np.array([0.0, 1.0]))
    with LiveViewer.start(env.scene(), shadows=False) as viewer:
        before = viewer.updates
        viewer.update_frames(ViewFrames(time.monotonic() - 10.0, 0.025, env.frame_poses()))
        deadline = time.monotonic() + 30.0
        while viewer.updates == before and time.monotonic() < deadline:
            time.sleep(0.02)
        assert viewer.updates == before + 1 and viewer.pacer.skipped == STEPS - 1
        assert viewer.view.bodies["car"].last_pos[0] == pytest.approx(float(env.world.x[0]))
