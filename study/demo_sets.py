"""Demonstration sets in the database: what a demonstrator records, what the expert writes and
what an import brings, in one shape, so training and export have one input path.

A set (:class:`~study.models.DemoSet`) belongs to one task and has a target number of kept
episodes per goal. An episode is committed once, when it ends, with its frames in a trial
trajectory's format (:class:`study.trajectory.Frames`: observation, raw device input, executed
action, timing), so a crash or a closed tab loses at most the episode in flight. A successful
episode is ``kept``, any other ``discarded``; the demonstrator may discard the last one and the
experimenter may keep, discard or delete any. The next goal a demonstrator gets is the one with
the fewest kept episodes (episodes in flight on this server counted as kept), in the task's goal
order on ties, so several demonstrators fill one set evenly.

Training reads a set as :class:`sim.demos.Demos` (:func:`set_to_demos`): per frame the
observation the action was computed from, the *label* (the demonstrator's own action, before
any executed-action noise) and, as extras, the executed action and the loop's timing.
"""

from __future__ import annotations

import secrets
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import delete, func, select
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError

from sim.demos import Demos
from sim.tasks import task_spec
from sim.version import code_version
from study.db import read_transaction, transaction
from study.errors import NotFoundError, StateError, StudyError
from study.models import (
    DEMO_SOURCES,
    DemoEpisode,
    DemoFrames,
    Demonstrator,
    DemoSet,
    Event,
    utcnow,
)
from study.store import hash_token
from study.trajectory import ENCODING, Frames

MAX_EPISODES_PER_GOAL = 10_000
MAX_NOISE = 1.0
EXTRA_EXECUTED = "action.executed"
EXTRA_T = "disco.t_s"
EXTRA_INPUT_SEQ = "disco.input_seq"
EXTRA_INPUT_T = "disco.input_t"


class DemoSetError(StudyError):
    """A demo set request that cannot be done (bad parameters, a name taken, another task)."""


@dataclass(frozen=True)
class DemoSetInfo:
    """A set's settings and its progress: kept / discarded episodes per goal."""

    id: int
    name: str
    task: str
    source: str
    episodes_per_goal: int
    time_limit_s: float
    noise: float
    seed: int
    created_at: datetime
    kept: dict[str, int] = field(default_factory=dict)
    discarded: dict[str, int] = field(default_factory=dict)
    frames: int = 0

    @property
    def goals(self) -> tuple[str, ...]:
        return task_spec(self.task).goals

    @property
    def target(self) -> int:
        return self.episodes_per_goal * len(self.goals)

    @property
    def n_kept(self) -> int:
        return sum(self.kept.values())

    @property
    def complete(self) -> bool:
        return all(self.kept.get(g, 0) >= self.episodes_per_goal for g in self.goals)

    def next_goal(self, in_flight: Counter[str] | None = None) -> str | None:
        """The goal with the fewest kept episodes (plus ``in_flight``), None when every goal has
        its target."""
        busy = in_flight or Counter()
        open_goals = [
            g for g in self.goals if self.kept.get(g, 0) + busy[g] < self.episodes_per_goal
        ]
        if not open_goals:
            return None
        return min(open_goals, key=lambda g: (self.kept.get(g, 0) + busy[g], self.goals.index(g)))

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "task": self.task,
            "source": self.source,
            "episodes_per_goal": self.episodes_per_goal,
            "time_limit_s": self.time_limit_s,
            "noise": self.noise,
            "seed": self.seed,
            "created_at": self.created_at.isoformat(timespec="seconds"),
            "goals": [
                {
                    "goal": g,
                    "kept": self.kept.get(g, 0),
                    "discarded": self.discarded.get(g, 0),
                    "target": self.episodes_per_goal,
                }
                for g in self.goals
            ],
            "kept": self.n_kept,
            "target": self.target,
            "frames": self.frames,
            "complete": self.complete,
        }


@dataclass(frozen=True)
class DemonstratorLink:
    """A new demonstrator: ids, code and the one-time plain token of their link."""

    demonstrator_id: int
    set_id: int
    code: str
    token: str


@dataclass(frozen=True)
class Demonstration:
    """Who records into which set (what a demonstrator token resolves to)."""

    demonstrator_id: int
    code: str
    set_id: int
    task: str


@dataclass(frozen=True)
class EpisodeRow:
    """One episode as the admin list shows it."""

    id: int
    index: int
    goal: str
    seed: int
    status: str
    outcome: str | None
    time_s: float | None
    n_frames: int
    demonstrator: str | None
    ended_at: datetime

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "index": self.index,
            "goal": self.goal,
            "seed": self.seed,
            "status": self.status,
            "outcome": self.outcome,
            "time_s": self.time_s,
            "n_frames": self.n_frames,
            "demonstrator": self.demonstrator,
            "ended_at": self.ended_at.isoformat(timespec="seconds"),
        }


# ------------------------------------------------------------------------------ sets
def create_demo_set(
    engine: Engine,
    *,
    name: str,
    task: str,
    episodes_per_goal: int,
    time_limit_s: float | None = None,
    noise: float = 0.0,
    seed: int = 0,
    source: str = "browser",
    meta: dict[str, Any] | None = None,
) -> int:
    """A new, empty set; returns its id. ``time_limit_s`` None: the task's."""
    try:
        with transaction(engine) as db:
            return _new_set(
                db,
                name=name,
                task=task,
                episodes_per_goal=episodes_per_goal,
                time_limit_s=time_limit_s,
                noise=noise,
                seed=seed,
                source=source,
                meta=meta,
            )
    except IntegrityError:  # the same name created at the same moment elsewhere
        raise DemoSetError(f"a demo set named {name.strip()!r} exists already") from None


def _new_set(
    db: Any,
    *,
    name: str,
    task: str,
    episodes_per_goal: int,
    time_limit_s: float | None,
    noise: float,
    seed: int,
    source: str,
    meta: dict[str, Any] | None,
) -> int:
    spec = task_spec(task)
    name = (name or "").strip()
    if not name or len(name) > 120:
        raise DemoSetError("a demo set needs a name of 1 to 120 characters")
    if not 1 <= int(episodes_per_goal) <= MAX_EPISODES_PER_GOAL:
        raise DemoSetError(f"episodes per goal must be 1 to {MAX_EPISODES_PER_GOAL}")
    limit = spec.time_limit_s if time_limit_s is None else float(time_limit_s)
    if not 1.0 <= limit <= 600.0:
        raise DemoSetError("the time limit must be 1 to 600 s")
    if not 0.0 <= float(noise) <= MAX_NOISE:
        raise DemoSetError(f"the executed-action noise must be 0 to {MAX_NOISE}")
    if source not in DEMO_SOURCES:
        raise DemoSetError(f"unknown source {source!r}; expected one of {list(DEMO_SOURCES)}")
    if not 0 <= int(seed) < 2**62:
        raise DemoSetError("the seed must be a non-negative integer below 2^62")
    if db.scalar(select(DemoSet.id).where(DemoSet.name == name)) is not None:
        raise DemoSetError(f"a demo set named {name!r} exists already")
    row = DemoSet(
        name=name,
        task=task,
        source=source,
        episodes_per_goal=int(episodes_per_goal),
        time_limit_s=limit,
        noise=float(noise),
        seed=int(seed),
        next_seed=0,
        meta=dict(meta or {}),
        code_version=code_version(),
    )
    db.add(row)
    db.flush()
    db.add(Event(actor="admin", kind="demo-set-created", detail={"set_id": row.id}))
    return int(row.id)


def resolve_set(engine: Engine, ref: str | int) -> int:
    """A set's id from its id or its name; :class:`NotFoundError` when there is none."""
    with read_transaction(engine) as db:
        text = str(ref).strip()
        row_id = None
        if text.isdigit() and len(text) < 10:
            row_id = db.scalar(select(DemoSet.id).where(DemoSet.id == int(text)))
        if row_id is None:
            row_id = db.scalar(select(DemoSet.id).where(DemoSet.name == text))
        if row_id is None:
            raise NotFoundError(f"no demo set {text!r} (give its id or its name)")
        return int(row_id)


def set_info(engine: Engine, set_id: int) -> DemoSetInfo:
    """A set with its progress per goal."""
    with read_transaction(engine) as db:
        s = db.get(DemoSet, set_id)
        if s is None:
            raise NotFoundError(f"no demo set {set_id}")
        return _info(db, s)


def list_sets(engine: Engine) -> list[DemoSetInfo]:
    """Every set, newest first, with its progress."""
    with read_transaction(engine) as db:
        rows = db.scalars(select(DemoSet).order_by(DemoSet.id.desc())).all()
        return [_info(db, s) for s in rows]


def _info(db: Any, s: DemoSet) -> DemoSetInfo:
    counts = db.execute(
        select(DemoEpisode.goal, DemoEpisode.status, func.count(), func.sum(DemoEpisode.n_frames))
        .where(DemoEpisode.set_id == s.id)
        .group_by(DemoEpisode.goal, DemoEpisode.status)
    ).all()
    kept: dict[str, int] = {}
    discarded: dict[str, int] = {}
    frames = 0
    for goal, status, n, n_frames in counts:
        (kept if status == "kept" else discarded)[goal] = int(n)
        if status == "kept":
            frames += int(n_frames or 0)
    return DemoSetInfo(
        id=s.id,
        name=s.name,
        task=s.task,
        source=s.source,
        episodes_per_goal=s.episodes_per_goal,
        time_limit_s=s.time_limit_s,
        noise=s.noise,
        seed=int(s.seed),
        created_at=s.created_at,
        kept=kept,
        discarded=discarded,
        frames=frames,
    )


def delete_set(engine: Engine, set_id: int) -> None:
    """Delete a set with its episodes and demonstrators (an event records it)."""
    with transaction(engine) as db:
        s = db.get(DemoSet, set_id)
        if s is None:
            raise NotFoundError(f"no demo set {set_id}")
        name = s.name
        db.delete(s)
        db.add(
            Event(actor="admin", kind="demo-set-deleted", detail={"set_id": set_id, "name": name})
        )


# ---------------------------------------------------------------------------- demonstrators
def add_demonstrator(engine: Engine, set_id: int, code: str | None = None) -> DemonstratorLink:
    """A new demonstrator of ``set_id`` (code ``D01``, ``D02``, … unless given)."""
    token = secrets.token_urlsafe(24)
    with transaction(engine) as db:
        s = db.get(DemoSet, set_id, with_for_update=True)
        if s is None:
            raise NotFoundError(f"no demo set {set_id}")
        if s.source != "browser":
            raise DemoSetError(f"set {s.name!r} was made by {s.source}; record into a new set")
        if code is None:
            n = db.scalar(select(func.count()).where(Demonstrator.set_id == set_id)) or 0
            code = f"D{int(n) + 1:02d}"
        code = code.strip()
        if not code or len(code) > 40:
            raise DemoSetError("a demonstrator code needs 1 to 40 characters")
        taken = db.scalar(
            select(Demonstrator.id).where(Demonstrator.set_id == set_id, Demonstrator.code == code)
        )
        if taken is not None:
            raise DemoSetError(f"demonstrator {code!r} exists already in this set")
        d = Demonstrator(set_id=set_id, code=code, token_hash=hash_token(token))
        db.add(d)
        db.flush()
        return DemonstratorLink(int(d.id), set_id, code, token)


def demonstrator_for_token(engine: Engine, token: str) -> Demonstration:
    """Who ``token`` belongs to; :class:`NotFoundError` for an unknown one."""
    if not token or len(token) > 128:
        raise NotFoundError("unknown demonstrator link")
    with read_transaction(engine) as db:
        row = db.execute(
            select(Demonstrator.id, Demonstrator.code, DemoSet.id, DemoSet.task)
            .join(DemoSet, DemoSet.id == Demonstrator.set_id)
            .where(Demonstrator.token_hash == hash_token(token))
        ).first()
        if row is None:
            raise NotFoundError("unknown demonstrator link")
        return Demonstration(int(row[0]), str(row[1]), int(row[2]), str(row[3]))


def list_demonstrators(engine: Engine, set_id: int) -> list[dict[str, Any]]:
    """The set's demonstrators with their kept / discarded episode counts."""
    with read_transaction(engine) as db:
        rows = db.execute(
            select(
                Demonstrator.id, Demonstrator.code, DemoEpisode.status, func.count(DemoEpisode.id)
            )
            .outerjoin(DemoEpisode, DemoEpisode.demonstrator_id == Demonstrator.id)
            .where(Demonstrator.set_id == set_id)
            .group_by(Demonstrator.id, Demonstrator.code, DemoEpisode.status)
            .order_by(Demonstrator.id)
        ).all()
    out: dict[int, dict[str, Any]] = {}
    for did, code, status, n in rows:
        entry = out.setdefault(did, {"id": did, "code": code, "kept": 0, "discarded": 0})
        if status in ("kept", "discarded"):
            entry[status] = int(n)
    return list(out.values())


# ------------------------------------------------------------------------------ episodes
def claim_seed(engine: Engine, set_id: int) -> int:
    """The start seed of the set's next episode (each claim a new one: ``seed + n``)."""
    with transaction(engine) as db:
        s = db.get(DemoSet, set_id, with_for_update=True)
        if s is None:
            raise NotFoundError(f"no demo set {set_id}")
        n = int(s.next_seed)
        s.next_seed = n + 1
        return int(s.seed) + n


def commit_episode(
    engine: Engine,
    set_id: int,
    *,
    goal: str,
    seed: int,
    frames: Frames,
    outcome: str | None,
    metrics: dict[str, Any] | None = None,
    demonstrator_id: int | None = None,
    started_at: datetime | None = None,
    keep: bool | None = None,
) -> int:
    """Store one ended episode with its frames in one transaction; returns its id. ``keep``
    None: kept when the outcome is ``success``."""
    with transaction(engine) as db:
        s = db.get(DemoSet, set_id, with_for_update=True)
        if s is None:
            raise NotFoundError(f"no demo set {set_id}")
        return _add_episode(
            db, s, goal, seed, frames, outcome, metrics, demonstrator_id, started_at, keep
        )


def _add_episode(
    db: Any,
    s: DemoSet,
    goal: str,
    seed: int,
    frames: Frames,
    outcome: str | None,
    metrics: dict[str, Any] | None,
    demonstrator_id: int | None,
    started_at: datetime | None,
    keep: bool | None,
) -> int:
    if goal not in task_spec(s.task).goals:
        raise DemoSetError(f"unknown goal {goal!r} for task {s.task}")
    m = {k: _plain(v) for k, v in (metrics or {}).items()}
    status = "kept" if (outcome == "success" if keep is None else keep) else "discarded"
    index = db.scalar(
        select(func.coalesce(func.max(DemoEpisode.index), -1)).where(DemoEpisode.set_id == s.id)
    )
    ep = DemoEpisode(
        set_id=s.id,
        demonstrator_id=demonstrator_id,
        index=int(index) + 1,
        goal=goal,
        seed=int(seed),
        status=status,
        outcome=outcome,
        time_s=None if m.get("time_s") is None else float(m["time_s"]),
        n_frames=frames.n,
        metrics=m,
        started_at=started_at,
        ended_at=utcnow(),
    )
    db.add(ep)
    db.flush()
    db.add(DemoFrames(episode_id=ep.id, encoding=ENCODING, n_frames=frames.n, data=frames.encode()))
    return int(ep.id)


def list_episodes(engine: Engine, set_id: int, limit: int = 2000) -> list[EpisodeRow]:
    """The set's episodes, newest first (at most ``limit``)."""
    with read_transaction(engine) as db:
        rows = db.execute(
            select(DemoEpisode, Demonstrator.code)
            .outerjoin(Demonstrator, Demonstrator.id == DemoEpisode.demonstrator_id)
            .where(DemoEpisode.set_id == set_id)
            .order_by(DemoEpisode.index.desc())
            .limit(limit)
        ).all()
        return [
            EpisodeRow(
                e.id,
                e.index,
                e.goal,
                int(e.seed),
                e.status,
                e.outcome,
                e.time_s,
                e.n_frames,
                code,
                e.ended_at,
            )
            for e, code in rows
        ]


def episode_frames(engine: Engine, episode_id: int) -> tuple[DemoEpisode, Frames]:
    """An episode's row (detached) and its frames."""
    with read_transaction(engine) as db:
        ep = db.get(DemoEpisode, episode_id)
        blob = db.get(DemoFrames, episode_id)
        if ep is None or blob is None:
            raise NotFoundError(f"no demo episode {episode_id}")
        db.expunge(ep)
        return ep, Frames.decode(blob.data, blob.encoding)


def set_episode_status(
    engine: Engine, episode_id: int, status: str, *, set_id: int | None = None, actor: str = "admin"
) -> None:
    """Keep or discard an episode (``set_id``: it must belong to that set)."""
    if status not in ("kept", "discarded"):
        raise DemoSetError(f"an episode is kept or discarded, not {status!r}")
    with transaction(engine) as db:
        ep = db.get(DemoEpisode, episode_id, with_for_update=True)
        if ep is None or (set_id is not None and ep.set_id != set_id):
            raise NotFoundError(f"no demo episode {episode_id}")
        ep.status = status
        db.add(Event(actor=actor, kind=f"demo-episode-{status}", detail={"episode_id": ep.id}))


def discard_last(engine: Engine, demonstrator_id: int) -> int | None:
    """Discard the demonstrator's newest episode if it is kept; returns its id (None: none)."""
    with transaction(engine) as db:
        ep = db.scalar(
            select(DemoEpisode)
            .where(DemoEpisode.demonstrator_id == demonstrator_id)
            .order_by(DemoEpisode.id.desc())
            .limit(1)
            .with_for_update()
        )
        if ep is None:
            return None
        if ep.status != "kept":
            raise StateError("your last episode was not kept; there is nothing to discard")
        ep.status = "discarded"
        db.add(
            Event(actor="demonstrator", kind="demo-episode-discarded", detail={"episode_id": ep.id})
        )
        return int(ep.id)


def delete_episode(engine: Engine, episode_id: int, *, set_id: int | None = None) -> None:
    """Delete an episode and its frames (an event records it)."""
    with transaction(engine) as db:
        ep = db.get(DemoEpisode, episode_id)
        if ep is None or (set_id is not None and ep.set_id != set_id):
            raise NotFoundError(f"no demo episode {episode_id}")
        detail = {"episode_id": ep.id, "set_id": ep.set_id, "goal": ep.goal}
        db.execute(delete(DemoFrames).where(DemoFrames.episode_id == episode_id))
        db.delete(ep)
        db.add(Event(actor="admin", kind="demo-episode-deleted", detail=detail))


# -------------------------------------------------------------------- to and from Demos
def set_to_demos(engine: Engine, set_id: int, *, only_kept: bool = True) -> Demos:
    """The set's (kept) episodes as :class:`Demos`, oldest first: per frame the observation,
    the label (the demonstrator's action), and as extras the executed action and timing."""
    info = set_info(engine, set_id)
    spec = task_spec(info.task)
    with read_transaction(engine) as db:
        q = (
            select(DemoEpisode, DemoFrames)
            .join(DemoFrames, DemoFrames.episode_id == DemoEpisode.id)
            .where(DemoEpisode.set_id == set_id)
        )
        if only_kept:
            q = q.where(DemoEpisode.status == "kept")
        rows = db.execute(q.order_by(DemoEpisode.index)).all()
        episodes = [
            (e.goal, int(e.seed), e.outcome or "", Frames.decode(f.data, f.encoding))
            for e, f in rows
        ]
    episodes = [ep for ep in episodes if ep[3].n > 0]
    if not episodes:
        raise DemoSetError(f"demo set {info.name!r} has no {'kept ' if only_kept else ''}episodes")
    frames = [f for _, _, _, f in episodes]
    meta = {
        "task": info.task,
        "obs_fields": list(spec.obs_fields),
        "action_fields": list(spec.action_fields),
        "seed": info.seed,
        "episodes": len(episodes),
        "noise": info.noise,
        "control_dt": spec.control_dt,
        "source": info.source,
        "set": info.name,
        "set_id": info.id,
        "code_version": code_version(),
        "created": info.created_at.isoformat(timespec="seconds"),
    }
    demos = Demos(
        obs=np.concatenate([f.obs for f in frames]).astype(np.float32),
        actions=np.concatenate([f.raw for f in frames]).astype(np.float32),
        episode_ends=np.cumsum([f.n for f in frames]).astype(np.int64),
        goals=np.asarray([g for g, _, _, _ in episodes], dtype=str),
        seeds=np.asarray([s for _, s, _, _ in episodes], dtype=np.int64),
        outcomes=np.asarray([o for _, _, o, _ in episodes], dtype=str),
        meta=meta,
    )
    extras = {
        EXTRA_EXECUTED: np.concatenate([f.executed for f in frames]).astype(np.float32),
        EXTRA_T: np.concatenate([f.t for f in frames]).astype(np.float32),
        EXTRA_INPUT_SEQ: np.concatenate([f.input_seq for f in frames]).astype(np.int64),
        EXTRA_INPUT_T: np.concatenate([f.input_t for f in frames]).astype(np.float64),
    }
    demos.extras = extras
    return demos


def import_demos(
    engine: Engine,
    demos: Demos,
    name: str,
    *,
    source: str = "import",
    episodes_per_goal: int | None = None,
) -> int:
    """A new set holding ``demos``' episodes (all kept, as they were chosen already), written in
    one transaction (a failure leaves no set behind); returns its id. The task comes from
    ``demos.meta["task"]``; each frame's raw action is the label, its executed action the
    ``action.executed`` extra (the label where there is none), and its loop time and input
    sequence / stamp the ``disco.*`` extras where the demos have them."""
    task = demos.meta.get("task")
    if not task:
        raise DemoSetError("the demonstrations do not say their task")
    spec = task_spec(str(task))
    if demos.obs.shape[1] != spec.obs_dim or demos.actions.shape[1] != spec.action_dim:
        raise DemoSetError(
            f"the demonstrations have obs {demos.obs.shape[1]} / action {demos.actions.shape[1]} "
            f"dimensions; task {task} has {spec.obs_dim} / {spec.action_dim}"
        )
    unknown = sorted(set(map(str, demos.goals)) - set(spec.goals))
    if unknown:
        raise DemoSetError(f"goals {unknown} are not goals of task {task} ({list(spec.goals)})")
    if demos.n_episodes == 0:
        raise DemoSetError("the demonstrations hold no episodes")
    per_goal = Counter(map(str, demos.goals))
    target = episodes_per_goal or min(MAX_EPISODES_PER_GOAL, max(per_goal.values()))
    extras = demos.extras or {}
    executed_all = extras.get(EXTRA_EXECUTED)
    t_all = extras.get(EXTRA_T)
    seq_all = extras.get(EXTRA_INPUT_SEQ)
    input_t_all = extras.get(EXTRA_INPUT_T)
    try:
        with transaction(engine) as db:
            set_id = _new_set(
                db,
                name=name,
                task=str(task),
                episodes_per_goal=target,
                time_limit_s=None,
                noise=float(demos.meta.get("noise") or 0.0),
                seed=int(demos.meta.get("seed") or 0),
                source=source,
                meta={k: v for k, v in demos.meta.items() if _jsonable(v)},
            )
            s = db.get(DemoSet, set_id)
            start = 0
            for i, end in enumerate(np.asarray(demos.episode_ends, dtype=np.int64)):
                end = int(end)
                n = end - start
                label = np.asarray(demos.actions[start:end], dtype=np.float64)
                executed = (
                    label
                    if executed_all is None
                    else np.asarray(executed_all[start:end], dtype=np.float64)
                )
                t = np.arange(n) * spec.control_dt if t_all is None else t_all[start:end]
                frames = Frames(
                    t=np.asarray(t, dtype=np.float64),
                    input_seq=np.arange(n, dtype=np.int64)
                    if seq_all is None
                    else np.asarray(seq_all[start:end], dtype=np.int64),
                    input_t=np.full(n, np.nan)
                    if input_t_all is None
                    else np.asarray(input_t_all[start:end], dtype=np.float64),
                    keys=np.zeros(n, dtype=np.int64),
                    raw=label,
                    corrupted=executed,
                    executed=executed,
                    obs=np.asarray(demos.obs[start:end], dtype=np.float64),
                    latency_ms=np.full(n, np.nan),
                    stutter=np.zeros(n, dtype=bool),
                )
                outcome = str(demos.outcomes[i]) if len(demos.outcomes) > i else ""
                seed = int(demos.seeds[i]) if len(demos.seeds) > i else i
                _add_episode(
                    db,
                    s,
                    str(demos.goals[i]),
                    seed,
                    frames,
                    outcome or None,
                    None,
                    None,
                    None,
                    True,
                )
                start = end
            s.next_seed = len(demos.episode_ends)
            return set_id
    except IntegrityError:  # the same name created at the same moment elsewhere
        raise DemoSetError(f"a demo set named {name.strip()!r} exists already") from None


def _plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    return v


def _jsonable(v: Any) -> bool:
    return isinstance(v, (str, int, float, bool, type(None), list, dict))
