"""Replay a stored trial in a viser view, for the experimenter.

A trial's trajectory stores, per frame, the observation and the *executed* action (see
:mod:`study.trajectory`), and the trial row stores its seed. The observation alone does not give
every body's pose (the arm's links need its joint angles), so a replay *re-simulates*: the
task's environment is reset with the trial's environment seed and goal, then stepped with the
stored executed actions; ``env.poses()`` after the reset and after each step gives ``n + 1``
pose sets for ``n`` frames. The simulators are deterministic (numpy for the intersection,
MuJoCo + mink for the arm; same seed and actions → the same states, bit for bit), and every
re-simulated observation is compared with the stored one: a replay that no longer matches —
say the simulator changed since the trial was recorded — reports from which frame
(``diverged_at``) and by how much (``max_obs_error``). Nothing extra is stored per trial, and
every trial ever stored can be replayed.

:class:`Replay` shows one trial in its own :class:`~app.viewer.server.LiveViewer` (127.0.0.1,
reached through :mod:`app.proxy` at ``/view/<token>/`` with a random token) and plays it at the
task's control rate (10 Hz) from a thread, with viser GUI controls: Play / Pause and a frame
slider.
:class:`ReplayManager` keeps a few open (the oldest is closed beyond ``max_open``; one left
alone for ``idle_s`` is closed) and resolves tokens for the proxy.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import Engine, select

from app.viewer.markdown import md_text
from app.viewer.server import LiveViewer
from sim.scene import Poses, SceneDescription
from study.db import transaction
from study.errors import NotFoundError, StateError
from study.models import Participant, StudySession, Trajectory, Trial
from study.runner import make_trial_env, trial_seeds
from study.store import get_study, study_config
from study.trajectory import Frames

log = logging.getLogger(__name__)

OBS_TOLERANCE = 1e-6  # re-simulated vs stored observation, max abs difference
TOKEN_PREFIX = "replay-"


@dataclass
class ReplayData:
    """A trial re-simulated: ``poses[i]`` is the scene before frame ``i``'s action
    (``poses[n]``: after the last one)."""

    trial_id: int
    study_id: int
    task: str
    goal: str
    participant: str
    condition: str
    is_practice: bool
    status: str
    outcome: str | None
    control_dt: float
    n_frames: int
    scene: SceneDescription
    poses: list[Poses]
    max_obs_error: float
    diverged_at: int | None  # first frame whose observation differs from the stored one
    kind: str = "trial"  # trial | demo (then trial_id is the episode's id, study_id the set's)

    @property
    def summary(self) -> dict[str, Any]:
        """JSON-ready facts (no poses)."""
        return {
            "trial_id": self.trial_id,
            "study_id": self.study_id,
            "task": self.task,
            "goal": self.goal,
            "participant": self.participant,
            "condition": self.condition,
            "is_practice": self.is_practice,
            "status": self.status,
            "outcome": self.outcome,
            "control_dt": self.control_dt,
            "n_frames": self.n_frames,
            "n_poses": len(self.poses),
            "max_obs_error": self.max_obs_error,
            "diverged_at": self.diverged_at,
            "kind": self.kind,
        }


def _copy_poses(poses: Poses) -> Poses:
    return {
        k: (np.array(p, dtype=np.float64), np.array(q, dtype=np.float64))
        for k, (p, q) in poses.items()
    }


def load_replay(engine: Engine, trial_id: int, study_id: int | None = None) -> ReplayData:
    """Read trial ``trial_id`` (of ``study_id`` when given) and re-simulate it.

    :class:`NotFoundError` for an unknown trial (or one of another study); :class:`StateError`
    for a trial without stored frames (never run)."""
    with transaction(engine) as db:
        t = db.get(Trial, trial_id)
        if t is None:
            raise NotFoundError(f"no trial with id {trial_id}")
        s = db.get(StudySession, t.session_id)
        assert s is not None
        if study_id is not None and s.study_id != study_id:
            raise NotFoundError(f"trial {trial_id} is not in study {study_id}")
        traj = db.scalar(select(Trajectory).where(Trajectory.trial_id == trial_id))
        if traj is None:
            raise StateError(f"trial {trial_id} is {t.status} and has no stored frames to replay")
        study = get_study(db, s.study_id)
        cfg = study_config(study)
        p = db.get(Participant, s.participant_id)
        frames = Frames.decode(traj.data, traj.encoding)
        facts = dict(study.task_facts)
        info = {
            "trial_id": t.id,
            "study_id": s.study_id,
            "task": t.task,
            "goal": t.goal,
            "participant": p.code if p else "?",
            "condition": t.condition.label,
            "is_practice": bool(t.is_practice),
            "status": t.status,
            "outcome": t.outcome,
            "control_dt": float(facts["control_dt"]),
        }
        seed = int(t.seed)
        time_limit = float(cfg.time_limit_s or facts["time_limit_s"])
    return _resimulate(info, frames, seed, time_limit)


def load_demo_replay(engine: Engine, episode_id: int, set_id: int | None = None) -> ReplayData:
    """Read demo episode ``episode_id`` (of set ``set_id`` when given) and re-simulate it, as
    :func:`load_replay` does a trial (an episode's seed is its plan's, like a trial's)."""
    from sim.tasks import task_spec
    from study.demo_sets import episode_frames, set_info
    from study.models import Demonstrator

    ep, frames = episode_frames(engine, episode_id)
    if set_id is not None and ep.set_id != set_id:
        raise NotFoundError(f"episode {episode_id} is not in demo set {set_id}")
    info_set = set_info(engine, ep.set_id)
    with transaction(engine) as db:
        who = db.get(Demonstrator, ep.demonstrator_id) if ep.demonstrator_id else None
        code = who.code if who is not None else info_set.source
    info = {
        "trial_id": ep.id,
        "study_id": ep.set_id,
        "task": info_set.task,
        "goal": ep.goal,
        "participant": code,
        "condition": f"demo set {info_set.name}",
        "is_practice": False,
        "status": ep.status,
        "outcome": ep.outcome,
        "control_dt": float(task_spec(info_set.task).control_dt),
        "kind": "demo",
    }
    return _resimulate(info, frames, int(ep.seed), info_set.time_limit_s)


def _resimulate(info: dict[str, Any], frames: Frames, seed: int, time_limit: float) -> ReplayData:
    """Reset the task's environment with the seed and step it with the stored executed actions,
    checking every observation against the stored one."""
    env = make_trial_env(info["task"], time_limit)
    try:
        obs, _ = env.reset(seed=trial_seeds(seed).env, options={"goal": info["goal"]})
        scene = env.scene()
        poses = [_copy_poses(env.poses())]
        worst, diverged = 0.0, None
        for i in range(frames.n):
            err = float(np.max(np.abs(np.asarray(obs, dtype=np.float64) - frames.obs[i])))
            worst = max(worst, err)
            if diverged is None and not err <= OBS_TOLERANCE:
                diverged = i
            obs, *_ = env.step(frames.executed[i])
            poses.append(_copy_poses(env.poses()))
    finally:
        env.close()
    if diverged is not None:
        log.warning(
            "replay of %s %s diverges from frame %s (max %.3g)",
            info.get("kind", "trial"),
            info["trial_id"],
            diverged,
            worst,
        )
    return ReplayData(
        **info,
        n_frames=frames.n,
        scene=scene,
        poses=poses,
        max_obs_error=worst,
        diverged_at=diverged,
    )


class Replay:
    """One trial playing in its own viewer (use :meth:`open`)."""

    def __init__(self, data: ReplayData, viewer: LiveViewer, token: str) -> None:
        self.data = data
        self.viewer = viewer
        self.token = token
        self.frame = 0
        self.playing = False
        self.shown = 0  # pose sets pushed to the viewer
        self.last_active = time.monotonic()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        gui = viewer.server.gui
        d = data
        # the code, label and goal are the study's text, not ours: md_text shows them literally
        # (viser renders raw HTML in markdown)
        what = "Episode" if d.kind == "demo" else "Trial"
        self.title = gui.add_markdown(
            f"**{what} {d.trial_id}** · {md_text(d.participant)} · {md_text(d.condition)} · "
            f"goal *{md_text(d.goal)}* · {md_text(d.outcome or d.status)}"
        )
        if d.diverged_at is not None:
            gui.add_markdown(
                f"⚠ the re-simulation differs from the stored frames from frame {d.diverged_at} "
                f"(max {d.max_obs_error:.3g}): the simulator changed since this trial ran"
            )
        self._button = gui.add_button("Play")
        self._slider = gui.add_slider(
            "frame", min=0, max=max(1, d.n_frames), step=1, initial_value=0
        )
        self._clock = gui.add_markdown("")
        self._button.on_click(lambda _: self.toggle())
        self._slider.on_update(self._on_slider)
        if viewer.view.marker_geoms() and d.goal in viewer.view.marker_geoms():
            viewer.set_goal(d.goal)
        self.seek(0)
        self._thread = threading.Thread(target=self._run, name=f"replay-{d.trial_id}", daemon=True)
        self._thread.start()

    @classmethod
    def open(cls, data: ReplayData, **viewer_options: Any) -> Replay:
        """Start a viewer for ``data`` (viser's panel shown: it holds the controls)."""
        options = {"shadows": False, **viewer_options, "show_panel": True}
        viewer = LiveViewer.start(data.scene, **options)
        try:
            return cls(data, viewer, TOKEN_PREFIX + secrets.token_urlsafe(24))
        except BaseException:
            viewer.stop()
            raise

    @property
    def n_poses(self) -> int:
        return len(self.data.poses)

    @property
    def port(self) -> int:
        return self.viewer.port

    @property
    def running(self) -> bool:
        return self.viewer.running and not self._stop.is_set()

    def seek(self, i: int) -> None:
        """Show pose set ``i`` (clipped to the trial)."""
        with self._lock:
            i = int(min(max(i, 0), self.n_poses - 1))
            self.frame = i
            self.viewer.update(self.data.poses[i])
            self.shown += 1
            if self._slider.value != i:
                self._slider.value = i  # calls _on_slider with no client: ignored there
            t = i * self.data.control_dt
            self._clock.content = f"t = {t:.1f} s · frame {i} / {self.n_poses - 1}"

    def play(self) -> None:
        """Play from the current frame (from the start if at the end)."""
        with self._lock:
            if self.frame >= self.n_poses - 1:
                self.seek(0)
            self.playing = True
            self._button.label = "Pause"

    def pause(self) -> None:
        with self._lock:
            self.playing = False
            self._button.label = "Play"

    def toggle(self) -> None:
        """Play / Pause (the GUI button)."""
        self.pause() if self.playing else self.play()

    def _on_slider(self, event: Any) -> None:
        if event.client is None:  # our own assignment in seek()
            return
        self.pause()
        self.seek(int(self._slider.value))

    def _run(self) -> None:
        dt = self.data.control_dt
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += dt
            self._stop.wait(max(0.0, next_t - time.monotonic()))
            if self._stop.is_set():
                return
            try:
                with self._lock:
                    if not self.playing:
                        continue
                    if self.frame >= self.n_poses - 1:
                        self.pause()
                        continue
                    self.seek(self.frame + 1)
            except Exception:  # a viewer stopping under us: end quietly
                log.debug("replay %s stopped", self.data.trial_id, exc_info=True)
                return
            if next_t < time.monotonic() - 1.0:  # fell far behind: do not race to catch up
                next_t = time.monotonic()

    def close(self) -> None:
        """Stop playing and the viewer (idempotent)."""
        self._stop.set()
        self.viewer.stop()
        if self._thread is not threading.current_thread():
            self._thread.join(2.0)


@dataclass
class ReplayManager:
    """The open replays of this server (see the module docstring)."""

    engine: Engine
    max_open: int = 4
    idle_s: float = 1800.0
    viewer_options: dict[str, Any] = field(default_factory=dict)
    _by_token: dict[str, Replay] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def open(self, trial_id: int, study_id: int | None = None, kind: str = "trial") -> Replay:
        """The replay of ``trial_id`` (reusing an open one), re-simulated on first use.
        ``kind="demo"``: a demo episode (``study_id``: its set)."""
        self.reap()
        what = "demo set" if kind == "demo" else "study"
        with self._lock:
            for r in self._by_token.values():
                if r.data.kind == kind and r.data.trial_id == trial_id and r.running:
                    if study_id is not None and r.data.study_id != study_id:
                        raise NotFoundError(f"{kind} {trial_id} is not in {what} {study_id}")
                    r.last_active = time.monotonic()
                    return r
        load = load_demo_replay if kind == "demo" else load_replay
        replay = Replay.open(load(self.engine, trial_id, study_id), **self.viewer_options)
        with self._lock:
            self._by_token[replay.token] = replay
            extra = sorted(self._by_token.values(), key=lambda r: r.last_active)
            old = extra[: max(0, len(extra) - self.max_open)]
            for r in old:
                self._by_token.pop(r.token, None)
        for r in old:
            r.close()
        return replay

    def get(self, token: str) -> Replay | None:
        """The open replay of ``token``."""
        if not token.startswith(TOKEN_PREFIX):
            return None
        r = self._by_token.get(token)
        return r if r is not None and r.running else None

    def port_for(self, token: str) -> int | None:
        """The viewer port for the proxy (``None``: not a replay token, or closed)."""
        r = self.get(token)
        if r is None:
            return None
        r.last_active = time.monotonic()
        return r.port

    def reap(self) -> None:
        """Close replays nobody looked at for ``idle_s``."""
        now = time.monotonic()
        with self._lock:
            idle = [r for r in self._by_token.values() if now - r.last_active > self.idle_s]
            for r in idle:
                self._by_token.pop(r.token, None)
        for r in idle:
            r.close()

    def shutdown(self) -> None:
        """Close every replay."""
        with self._lock:
            replays = list(self._by_token.values())
            self._by_token.clear()
        for r in replays:
            r.close()
