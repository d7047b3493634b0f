"""Admission control on its own (app/admission.py, app/capacity.py): live slots given first come,
first served, never more trials in flight than slots, waiters dropped when their page goes
quiet, idle slot holders giving way to a waiter (and only then), and the machine-derived
default of ``--max-live``. The whole flow in a real browser is in tests/test_app_browser.py."""

from __future__ import annotations

import os
import random
import threading
from pathlib import Path

import pytest

from app.admission import Admission
from app.capacity import (
    CORES_PER_SLOT,
    GIB,
    MEMORY_PER_SLOT,
    SERVER_CORES,
    SERVER_MAX_LIVE,
    SERVER_MEMORY,
    Resources,
    cgroup_cpu_quota,
    machine_max_live,
    machine_resources,
)
from study.trial_process import REALTIME_PRIORITY


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _admission(max_live: int, idle: float = 60.0, drop: float = 5.0) -> tuple[Admission, Clock]:
    clock = Clock()
    return Admission(max_live, idle_release_s=idle, drop_after_s=drop, clock=clock), clock


def test_slots_go_first_come_first_served() -> None:
    adm, clock = _admission(2)
    assert adm.start(1) == 0 and adm.start(2) == 0  # two free slots
    assert [adm.start(k) for k in (3, 4, 5)] == [1, 2, 3]  # the queue, in order of arrival
    assert adm.start(4) == 2  # pressing Start again keeps the place
    assert adm.tick() == []  # no slot is free
    adm.finished(1)
    assert adm.tick() == []  # between trials the slot is still 1's
    assert adm.release(1)  # 1's session is over
    assert adm.tick() == [3]
    assert adm.position(4) == 1 and adm.position(5) == 2 and adm.position(3) is None
    adm.finished(2)
    adm.release(2)
    assert adm.tick() == [4] and adm.tick() == []
    snap = adm.snapshot()
    assert (snap.live, snap.running, [q.key for q in snap.queue]) == (2, 2, [5])
    assert snap.admitted == 4 and snap.as_dict()["waiting"] == 1


def test_a_newcomer_does_not_jump_the_queue_when_a_slot_frees() -> None:
    adm, _ = _admission(1)
    assert adm.start(1) == 0 and adm.start(2) == 1
    adm.finished(1)
    adm.release(1)
    assert adm.start(3) == 2  # the free slot is 2's, who waited
    assert adm.tick() == [2]


def test_a_slot_holder_keeps_its_slot_between_trials() -> None:
    adm, clock = _admission(1, idle=60.0)
    assert adm.start(1) == 0
    adm.finished(1)  # first trial over: questionnaire
    clock.t += 30.0
    assert adm.start(2) == 1
    adm.seen(2)
    assert adm.tick() == []
    assert adm.start(1) == 0  # the next trial starts at once, ahead of the queue


def test_waiters_whose_page_goes_quiet_are_dropped() -> None:
    adm, clock = _admission(1, drop=5.0)
    adm.start(1)
    for k in (2, 3, 4):
        assert adm.start(k) > 0
    clock.t += 4.0
    adm.seen(3)  # 3's page polls; 2's and 4's tabs were closed
    clock.t += 2.0
    assert adm.waiting() == [3]
    assert adm.position(3) == 1 and adm.snapshot().dropped == 2
    assert adm.start(2) == 2  # coming back: at the back


def test_an_idle_holder_gives_way_only_to_a_waiter_and_never_mid_trial() -> None:
    adm, clock = _admission(2, idle=60.0, drop=1000.0)
    adm.start(1)
    adm.start(2)  # 2 stays in its trial throughout
    adm.finished(1)
    clock.t += 600.0
    assert adm.tick() == [] and adm.holds(1)  # nobody waits: 1 keeps its slot however long
    assert adm.start(3) == 1
    assert adm.tick() == [3]  # 1 was idle for over a minute: its slot goes to 3
    assert not adm.holds(1) and adm.holds(2) and adm.snapshot().reclaimed == 1
    assert adm.start(4) == 1 and adm.start(1) == 2  # 1 queues again, at the back
    clock.t += 600.0
    assert adm.tick() == []  # 2 and 3 are mid-trial: neither loses its slot
    adm.finished(3)
    clock.t += 59.0
    assert adm.tick() == []  # 3 idle under a minute: keeps it
    clock.t += 2.0
    assert adm.tick() == [4]


def test_only_as_many_idle_holders_give_way_as_there_are_waiters() -> None:
    adm, clock = _admission(3, idle=10.0, drop=1000.0)
    for k in (1, 2, 3):
        adm.start(k)
    adm.finished(2)
    clock.t += 1.0
    adm.finished(1)
    adm.finished(3)
    clock.t += 20.0
    assert adm.start(4) == 1
    assert adm.tick() == [4]
    assert not adm.holds(2) and adm.holds(1) and adm.holds(3)  # the longest idle gave way


def test_a_passed_over_waiter_keeps_its_place() -> None:
    adm, _ = _admission(1)
    adm.start(1)
    adm.start(2)
    adm.start(3)
    adm.finished(1)
    adm.release(1)
    assert adm.tick(eligible=lambda k: k != 2) == [3]  # 2 is paused by the experimenter
    assert adm.position(2) == 1
    adm.finished(3)
    adm.release(3)
    assert adm.tick() == [2]


def test_a_running_trial_keeps_its_slot_when_released() -> None:
    adm, _ = _admission(1)
    adm.start(1)
    adm.start(2)
    assert not adm.release(1)  # the session ended mid-trial: the trial still runs
    assert adm.tick() == []
    adm.finished(1)
    assert adm.release(1) and adm.tick() == [2]


def test_zero_means_no_limit() -> None:
    adm, _ = _admission(0)
    assert all(adm.start(k) == 0 for k in range(50))
    assert adm.snapshot().live == 50 and adm.snapshot().queue == ()
    with pytest.raises(ValueError, match="max_live"):
        Admission(-1)


@pytest.mark.parametrize("max_live", [1, 2, 3])
def test_never_more_trials_in_flight_than_slots(max_live: int) -> None:
    """Random participants pressing Start, finishing trials, leaving, idling and closing tabs:
    the trials in flight (started by ``start`` or given by ``tick``) never exceed the slots."""
    rng = random.Random(max_live)
    adm, clock = _admission(max_live, idle=30.0, drop=5.0)
    running: set[int] = set()
    started = 0
    for _ in range(4000):
        key = rng.randrange(12)
        op = rng.random()
        if op < 0.35 and key not in running:
            if adm.start(key) == 0:
                running.add(key)
                started += 1
        elif op < 0.6 and key in running:
            adm.finished(key)
            running.discard(key)
        elif op < 0.7:
            if adm.release(key):
                assert key not in running or adm.holds(key)
        elif op < 0.85:
            adm.seen(key)
        else:
            clock.t += rng.random() * 10.0
        given = adm.tick()
        assert not set(given) & running
        running.update(given)
        started += len(given)
        snap = adm.snapshot()
        assert len(running) <= max_live and snap.live <= max_live
        assert snap.running == len(running)
        assert all(adm.holds(k) for k in running)
        assert [q.position for q in snap.queue] == list(range(1, len(snap.queue) + 1))
    assert started > 100 and adm.snapshot().reclaimed > 0 and adm.snapshot().dropped > 0


# ----------------------------------------------------------------------------- the default
def test_the_default_is_the_scarcer_of_cores_and_memory() -> None:
    plenty = 1000 * GIB
    # the 2-core machine of docs/performance.md: the largest N that met its targets every time
    assert machine_max_live(Resources(cores=2.0, memory_bytes=plenty)) == 4
    assert machine_max_live(Resources(cores=2.0, memory_bytes=plenty, realtime=True)) == 8
    cores = SERVER_CORES + 3 * CORES_PER_SLOT
    assert machine_max_live(Resources(cores=cores, memory_bytes=plenty)) == 3
    mem = SERVER_MEMORY + 2 * MEMORY_PER_SLOT + MEMORY_PER_SLOT // 2
    assert machine_max_live(Resources(cores=64.0, memory_bytes=mem)) == 2
    assert machine_max_live(Resources(cores=64.0, memory_bytes=None)) == SERVER_MAX_LIVE
    few = SERVER_CORES + (SERVER_MAX_LIVE - 1) * CORES_PER_SLOT
    assert machine_max_live(Resources(cores=few, memory_bytes=None)) == SERVER_MAX_LIVE - 1
    assert machine_max_live(Resources(cores=1.0, memory_bytes=GIB // 8)) == 1  # at least one


def test_the_default_knows_whether_the_loops_get_real_time_priority() -> None:
    from policies.realtime import raise_priority, realtime_allowed

    assert not realtime_allowed(0)  # --loop-priority 0 asks for none
    got: list[str] = []
    t = threading.Thread(target=lambda: got.append(raise_priority(REALTIME_PRIORITY)))
    t.start()
    t.join()
    allowed = got[0].startswith("SCHED_FIFO")  # as root or with CAP_SYS_NICE
    assert realtime_allowed(REALTIME_PRIORITY) == allowed
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the probe left this thread alone
    seen = machine_resources(loop_priority=REALTIME_PRIORITY)
    assert seen.realtime == allowed
    assert ("real-time loops" if allowed else "loops at normal priority") in seen.describe()
    assert not machine_resources(loop_priority=0).realtime


def test_one_server_takes_no_more_than_it_serves() -> None:
    """Cores and memory to spare do not raise the default past one server process's limit
    (its one interpreter lock serves every session: disco bench web --participants N)."""
    for cores in (2.0, 16.0, 256.0):
        n = machine_max_live(Resources(cores=cores, memory_bytes=1000 * GIB))
        assert 1 <= n <= SERVER_MAX_LIVE


def test_cgroup_quota_caps_the_cores(tmp_path: Path) -> None:
    assert cgroup_cpu_quota("200000 100000") == 2.0
    assert cgroup_cpu_quota("max 100000") is None and cgroup_cpu_quota("garbage") is None
    assert cgroup_cpu_quota(None) is None and cgroup_cpu_quota("0 100000") is None
    (tmp_path / "cpu.max").write_text("50000 100000\n")
    (tmp_path / "memory.max").write_text(str(3 * GIB))
    (tmp_path / "memory.current").write_text(str(GIB))
    r = machine_resources(tmp_path)
    assert r.cores == 0.5
    assert r.memory_bytes is not None and r.memory_bytes <= 2 * GIB
    assert "0.5 cores" in r.describe()


def test_serve_refuses_a_negative_max_live(run_cli) -> None:  # type: ignore[no-untyped-def]
    code, out, err = run_cli("serve", "--max-live", "-1", "--no-demo")
    assert code != 0 and "Traceback" not in out + err
    assert "max-live" in out + err


def test_a_full_house_asks_about_no_waiter() -> None:
    """``eligible`` may read the database: with every slot mid-trial the tick calls it never,
    and with one slot free it stops at the first waiter who may have it."""
    adm, _ = _admission(1)
    adm.start(1)
    for k in range(2, 30):
        adm.start(k)
    asked: list[int] = []
    assert adm.tick(eligible=lambda k: asked.append(k) or True) == [] and asked == []
    adm.finished(1)
    adm.release(1)
    assert adm.tick(eligible=lambda k: asked.append(k) or k != 2) == [3] and asked == [2, 3]
