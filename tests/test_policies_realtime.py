"""The plan scheduler: the control loop never waits; late plans keep the old one playing."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
import torch

from policies.checkpoint import Checkpoint
from policies.copilots import CopilotConfig, make_batch_copilot
from policies.diffusion.configuration import DiffusionConfig
from policies.diffusion.modeling import DiffusionModel
from policies.normalize import Normalizer
from policies.realtime import PlanRequest, SchedulerError, VirtualClockScheduler, WallClockScheduler
from policies.synthetic import synthetic_demos

N_OBS, P, K_SW = 6, 16, 3
WAIT_S = 20.0  # generous upper bound for a worker event; never reached when the code is right


pytestmark = pytest.mark.usefixtures("one_thread")


def _request(frame: int) -> PlanRequest:
    return PlanRequest(frame, torch.zeros(1, 1), torch.zeros(1, 1, 1))


def _wait(cond: Callable[[], object], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.002)


def test_virtual_clock_releases_plans_at_request_plus_delay() -> None:
    sched = VirtualClockScheduler(lambda r: r.frame * 10, delay=4)
    sched.submit(_request(0))
    assert [sched.poll(f) for f in range(4)] == [None] * 4
    res = sched.poll(4)
    assert (res.frame, res.plan, res.ready_frame) == (0, 0, 4)
    sched.submit(_request(6))
    sched.submit(_request(7))
    assert sched.poll(10) is not None and sched.poll(10) is None  # newest released; rest dropped
    res = sched.poll(11)
    assert res.frame == 7


def test_wall_clock_surfaces_planner_errors() -> None:
    def broken(_: PlanRequest) -> None:
        raise RuntimeError("boom")

    sched = WallClockScheduler(broken)
    sched.submit(_request(0))
    with pytest.raises(SchedulerError, match="boom"):
        _wait(lambda: sched.poll(0) is not None, "the error")
    sched.close()


def test_wall_clock_keeps_only_the_freshest_pending_request() -> None:
    gate = threading.Semaphore(0)
    started = threading.Event()
    seen: list[int] = []

    def planner(req: PlanRequest) -> int:
        started.set()
        assert gate.acquire(timeout=WAIT_S)
        seen.append(req.frame)
        return req.frame

    sched = WallClockScheduler(planner)
    sched.submit(_request(0))
    assert started.wait(WAIT_S)
    for f in (6, 12, 18):  # 6 and 12 are replaced while plan@0 runs
        sched.submit(_request(f))
    gate.release()
    gate.release()
    _wait(lambda: sched.completed == 2, "two plans")
    assert seen == [0, 18] and sched.dropped == 2
    assert sched.poll(30).frame == 18  # the newest finished plan, usable from this frame
    sched.close()


class _GatedBody(torch.nn.Module):
    """A real denoiser made artificially slow: each plan waits for a permit, each call sleeps."""

    def __init__(self, body: torch.nn.Module) -> None:
        super().__init__()
        self.body = body
        self.permits = threading.Semaphore(0)
        self.calls = 0
        self.plans_started = 0

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        if self.calls % K_SW == 0:
            self.plans_started += 1
            assert self.permits.acquire(timeout=WAIT_S), "test never released the plan"
        self.calls += 1
        time.sleep(0.002)
        return self.body(x, film)


def _checkpoint() -> Checkpoint:
    demos = synthetic_demos(episodes=2, length=12)
    cfg = DiffusionConfig(obs_dim=4, action_dim=2, down_dims=(8, 16), n_groups=4)
    torch.manual_seed(0)
    return Checkpoint(
        cfg, Normalizer.fit(demos.obs, demos.actions), DiffusionModel(cfg).state_dict()
    )


def test_slow_planner_never_blocks_the_loop_and_stutters_are_counted() -> None:
    cfg = CopilotConfig(kind="disco", gamma=K_SW / 100, rho=1.0, beta=0.0, clock="wall", fast=False)
    cop = make_batch_copilot(cfg, _checkpoint())
    gated = _GatedBody(cop.policy.sampler._body)
    cop.policy.sampler._body = gated
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.5, 0.5, (1, 4))
    user = rng.uniform(-0.5, 0.5, (40, 1, 2))
    cop.reset(obs)
    wall = cop.scheduler
    assert isinstance(wall, WallClockScheduler)
    infos = []
    # 12 frames while plan@0 is blocked: the loop ticks on, executing the user's action
    for f in range(12):
        a, info = cop.step(obs, user[f])
        np.testing.assert_allclose(a, user[f], atol=1e-6)
        infos.append(info)
        if f == 0:  # let the worker pick up request@0 before request@6 could replace it
            _wait(lambda: gated.plans_started == 1, "the worker to start plan@0")
    assert all(i.warmup and i.plan is None for i in infos)
    assert infos[-1].counters["warmup_frames"] == 12 and infos[-1].counters["stutters"] == 0
    gated.permits.release()  # plan@0 finishes; the worker then blocks in plan@6
    _wait(lambda: wall.completed == 1, "plan@0")
    a, info = cop.step(obs, user[12])  # frame 12: plan@0 arrives, but its rows end at frame 10
    assert info.stutter and info.plan is None and info.plan_frame == 0
    np.testing.assert_allclose(a, user[12], atol=1e-6)
    gated.permits.release()  # plan@6 finishes
    _wait(lambda: wall.completed == 2, "plan@6")
    rows = []
    for f in range(13, 18):  # plan@6 covers frames up to 6 + 10 = 16
        a, info = cop.step(obs, user[f])
        rows.append(info.row)
        assert info.stutter == (info.row is None)
    assert rows == [12, 13, 14, 15, None]
    counters = info.counters
    assert counters["stutters"] == 2 and counters["warmup_frames"] == 12
    assert counters["plans_used"] == 2
    gated.permits.release(10)
    cop.close()


def _scheduling() -> int:
    return os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="POSIX scheduling only")
def test_the_planner_raises_itself_to_the_priority_asked_before_its_next_plan() -> None:
    seen: list[int] = []
    wall = WallClockScheduler(lambda req: seen.append(_scheduling()) or req.frame)
    try:
        wall.submit(_request(0))
        _wait(lambda: wall.completed == 1, "plan@0")
        assert seen == [os.SCHED_OTHER] and wall.obtained == "normal"
        wall.priority = 3
        wall.submit(_request(1))
        _wait(lambda: wall.completed == 2, "plan@1")
        if wall.obtained == "SCHED_FIFO 3":
            assert seen[-1] == os.SCHED_FIFO
        else:  # no permission (not root, no CAP_SYS_NICE, no rtprio limit): it says so
            assert wall.obtained.startswith("normal (no permission") and seen[-1] == os.SCHED_OTHER
    finally:
        wall.close()
    assert _scheduling() == os.SCHED_OTHER  # the calling thread was never touched


def test_the_copilot_passes_its_planner_priority_to_the_planner_thread() -> None:
    cfg = CopilotConfig(kind="disco", gamma=K_SW / 100, rho=1.0, beta=0.0, clock="wall")
    cop = make_batch_copilot(cfg, _checkpoint())
    assert cop.planner_obtained is None  # no planner thread before the first reset
    cop.planner_priority = 2
    cop.reset(np.zeros((1, 4)))
    wall = cop.scheduler
    assert isinstance(wall, WallClockScheduler) and wall.priority == 2
    cop.planner_priority = 4  # also after the thread exists
    assert wall.priority == 4 and cop.planner_priority == 4
    cop.step(np.zeros((1, 4)), np.zeros((1, 2)))
    _wait(lambda: wall.completed == 1, "the first plan")
    assert cop.planner_obtained == wall.obtained != "normal"
    cop.close()


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="POSIX scheduling only")
def test_a_loop_without_real_time_priority_asks_for_the_shortest_slice() -> None:
    from policies.realtime import raise_loop_priority
    from policies.short_slice import LOOP_SLICE_NS, current_slice_ns

    out: dict[str, object] = {}

    def loop() -> None:
        out["before"] = current_slice_ns()
        out["got"] = raise_loop_priority(0)  # 0: no SCHED_FIFO asked, as without root
        out["after"] = current_slice_ns()
        out["policy"] = _scheduling()
        later = threading.Thread(target=lambda: out.update(later=current_slice_ns()))
        later.start()  # started by the loop: the default slice again (reset on fork)
        later.join()

    t = threading.Thread(target=loop)
    t.start()
    t.join()
    assert out["policy"] == os.SCHED_OTHER
    if out["got"] == "normal, 0.1 ms slice":  # Linux >= 6.12 keeps the slice it was asked
        assert out["after"] == LOOP_SLICE_NS != out["before"] == out["later"]
    else:  # an older kernel (or not Linux): it says it has none, and reads none back
        assert out["got"] == "normal" and out["after"] != LOOP_SLICE_NS
    assert current_slice_ns() != LOOP_SLICE_NS  # per thread: the caller was never touched


def test_switch_interval_is_shortened_below_pythons_default() -> None:
    import sys

    from policies.realtime import SWITCH_INTERVAL_S, shorten_switch_interval

    before = sys.getswitchinterval()
    try:
        shorten_switch_interval()
        got = sys.getswitchinterval()
        assert got == pytest.approx(SWITCH_INTERVAL_S) and got < before
    finally:
        sys.setswitchinterval(before)
