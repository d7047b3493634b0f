"""Admission control: at most ``max_live`` participants hold a *live slot*; the others wait in
one first-come, first-served queue.

What holds a slot: a participant's run of trials, from the Start that admitted them until their
session is over — practice, the instructions between practice and the main trials, the Start
page of each trial and the questionnaires between trials included, so a participant in the
middle of a study is never sent to the back of the queue between two trials. A slot holder who
has had no trial in flight for ``idle_release_s`` *while someone waits* gives the slot to the
first waiter (one sitting on a questionnaire or away from the page does not hold a slot
forever); pressing Start later queues them again, at the back. A trial in flight never loses
its slot, and a trial starts only with one (:meth:`Admission.start`), so the number of trials
in flight never exceeds ``max_live``.

A waiter stays in the queue while their page shows signs of life (:meth:`Admission.seen`: the
live page's status polls, an open input socket); one not seen for ``drop_after_s`` (the tab was
closed) is dropped and the ones behind move up. ``max_live = 0`` means no limit (nobody waits).

The queue and the slots are this server process's memory: a restarted server starts with free
slots and an empty queue, and participants get back in by pressing Start again (their step, and
every trial, is in the database; nothing else is lost).

Keys are session ids. The class is thread-safe and takes its clocks as arguments, so it is
tested on its own; :class:`app.live.LiveManager` feeds it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

IDLE_RELEASE_S = 120.0
"""Default: a slot holder with no trial in flight this long gives way to a waiter (about the
time a participant takes for a questionnaire or a short break)."""

DROP_AFTER_S = 10.0
"""Default: a waiter whose page sent no sign of life for this long has left (its page polls a few
times a second; a background tab at least once a second, and its input socket stays open)."""


@dataclass
class _Holder:
    since: float  # monotonic time the slot was taken
    running: bool  # a trial is in flight
    idle_since: float  # monotonic time its last trial ended (meaningful while not running)


@dataclass
class _Waiter:
    since: float  # monotonic time of joining the queue
    since_wall: float  # the same as Unix time, for the experimenter
    seen: float  # monotonic time of the last sign of life


@dataclass(frozen=True)
class QueueEntry:
    """One waiter as the admin list and the benchmark see it."""

    key: int
    position: int  # 1 = next to be admitted
    since: float  # Unix time of joining the queue
    waiting_s: float


@dataclass(frozen=True)
class AdmissionSnapshot:
    """The slots and the queue at one moment."""

    max_live: int  # 0: no limit
    live: int  # slots held
    running: int  # of them, with a trial in flight
    queue: tuple[QueueEntry, ...]
    admitted: int  # since the server started: slots given
    dropped: int  # waiters dropped for no sign of life
    reclaimed: int  # slots taken back from idle holders for a waiter

    def as_dict(self) -> dict[str, Any]:
        return {
            "max_live": self.max_live,
            "live": self.live,
            "running": self.running,
            "waiting": len(self.queue),
            "admitted": self.admitted,
            "dropped": self.dropped,
            "reclaimed": self.reclaimed,
        }


class Admission:
    """The slots and the queue (see the module docstring).

    Args:
        max_live: slots; 0 for no limit.
        idle_release_s: a holder without a trial in flight for this long gives way to a waiter.
        drop_after_s: a waiter not :meth:`seen` for this long leaves the queue.
        clock: monotonic seconds; ``wall``: Unix seconds (tests pass their own).
    """

    def __init__(
        self,
        max_live: int,
        *,
        idle_release_s: float = IDLE_RELEASE_S,
        drop_after_s: float = DROP_AFTER_S,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        if max_live < 0:
            raise ValueError(f"max_live must be >= 0 (0: no limit), got {max_live}")
        if idle_release_s <= 0 or drop_after_s <= 0:
            raise ValueError("idle_release_s and drop_after_s must be > 0")
        self.max_live = int(max_live)
        self.idle_release_s = float(idle_release_s)
        self.drop_after_s = float(drop_after_s)
        self._clock, self._wall = clock, wall
        self._holders: dict[int, _Holder] = {}
        self._queue: dict[int, _Waiter] = {}  # insertion order is the queue's order
        self._lock = threading.Lock()
        self.admitted = self.dropped = self.reclaimed = 0

    @property
    def limited(self) -> bool:
        return self.max_live > 0

    # --- the participant's side
    def start(self, key: int) -> int:
        """A trial of ``key`` wants to start: 0 when it may start now (the slot is held and
        marked running), else its 1-based place in the queue (joined at the back, or kept)."""
        with self._lock:
            now = self._clock()
            self._expire(now)
            holder = self._holders.get(key)
            if holder is not None:
                holder.running = True
                return 0
            waiter = self._queue.get(key)
            if waiter is not None:
                waiter.seen = now
                return self._position(key)
            if not self._queue and self._free():
                self._hold(key, now)
                return 0
            self._queue[key] = _Waiter(since=now, since_wall=self._wall(), seen=now)
            return len(self._queue)

    def finished(self, key: int) -> None:
        """``key``'s trial ended: it keeps the slot, idle from now."""
        with self._lock:
            holder = self._holders.get(key)
            if holder is not None:
                holder.running = False
                holder.idle_since = self._clock()

    def release(self, key: int) -> bool:
        """``key`` gives up its place in the queue, and its slot unless a trial of it is in
        flight (that trial keeps the slot until :meth:`finished`); True when it gave either."""
        with self._lock:
            gave = self._queue.pop(key, None) is not None
            holder = self._holders.get(key)
            if holder is not None and not holder.running:
                del self._holders[key]
                gave = True
            return gave

    def seen(self, key: int) -> None:
        """A sign of life from a waiter (no-op for anyone else)."""
        with self._lock:
            waiter = self._queue.get(key)
            if waiter is not None:
                waiter.seen = self._clock()

    def position(self, key: int) -> int | None:
        """``key``'s 1-based place in the queue, ``None`` when not waiting."""
        with self._lock:
            self._expire(self._clock())
            return self._position(key) if key in self._queue else None

    def entry(self, key: int) -> QueueEntry | None:
        """``key``'s queue entry, ``None`` when not waiting."""
        with self._lock:
            now = self._clock()
            self._expire(now)
            w = self._queue.get(key)
            if w is None:
                return None
            return QueueEntry(key, self._position(key), w.since_wall, now - w.since)

    def holds(self, key: int) -> bool:
        with self._lock:
            return key in self._holders

    def waiting(self) -> list[int]:
        """The waiters, first first."""
        with self._lock:
            self._expire(self._clock())
            return list(self._queue)

    # --- the server's side
    def tick(self, eligible: Callable[[int], bool] = lambda key: True) -> list[int]:
        """Drop waiters not seen lately, take slots back from idle holders for the waiters that
        are ``eligible`` now (a paused session keeps its place but is passed over), and give
        free slots to those waiters in queue order. Returns the keys admitted, each holding a
        slot marked running: the caller starts their trials (or :meth:`finished` / releases)."""
        with self._lock:
            now = self._clock()
            self._expire(now)
            if not self._queue:
                return []
            room = len(self._queue)
            if self.limited:
                room = self.max_live - len(self._holders) + len(self._idle(now))
            candidates = list(self._queue)
        ready: list[int] = []
        for k in candidates:  # outside the lock (``eligible`` may read the database), and only
            if len(ready) >= room:  # while a slot could be had: a full house reads nothing
                break
            if eligible(k):
                ready.append(k)
        if not ready:
            return []
        admitted: list[int] = []
        with self._lock:
            now = self._clock()
            ready = [k for k in ready if k in self._queue]
            if self.limited:
                need = len(ready) - (self.max_live - len(self._holders))
                for k in self._idle(now)[: max(0, need)]:
                    del self._holders[k]
                    self.reclaimed += 1
            for k in ready:
                if not self._free():
                    break
                del self._queue[k]
                self._hold(k, now)
                admitted.append(k)
        return admitted

    def snapshot(self) -> AdmissionSnapshot:
        with self._lock:
            now = self._clock()
            self._expire(now)
            queue = tuple(
                QueueEntry(key=k, position=i + 1, since=w.since_wall, waiting_s=now - w.since)
                for i, (k, w) in enumerate(self._queue.items())
            )
            return AdmissionSnapshot(
                max_live=self.max_live,
                live=len(self._holders),
                running=sum(h.running for h in self._holders.values()),
                queue=queue,
                admitted=self.admitted,
                dropped=self.dropped,
                reclaimed=self.reclaimed,
            )

    # --- under the lock
    def _free(self) -> bool:
        return not self.limited or len(self._holders) < self.max_live

    def _hold(self, key: int, now: float) -> None:
        self._holders[key] = _Holder(since=now, running=True, idle_since=now)
        self.admitted += 1

    def _idle(self, now: float) -> list[int]:
        """Holders without a trial for ``idle_release_s`` or longer, longest idle first."""
        idle = [
            (h.idle_since, k)
            for k, h in self._holders.items()
            if not h.running and now - h.idle_since >= self.idle_release_s
        ]
        return [k for _, k in sorted(idle)]

    def _position(self, key: int) -> int:
        for i, k in enumerate(self._queue):
            if k == key:
                return i + 1
        raise KeyError(key)

    def _expire(self, now: float) -> None:
        gone = [k for k, w in self._queue.items() if now - w.seen > self.drop_after_s]
        for k in gone:
            del self._queue[k]
        self.dropped += len(gone)
