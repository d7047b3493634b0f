"""Recording demonstrations live: a demonstrator's episodes run like a participant's trials.

A demonstrator opens their link (``/d/{token}``, :mod:`app.routes_demonstrator`) and gets the
participant's live view with no corruption and no copilot: the goal in words and colour,
Start, 3-2-1, the live view, the outcome. Each :class:`DemoStation` owns what a
:class:`~app.live.LiveSession` owns — an input channel (the same ``/input/{token}`` websocket),
one viewer (the same ``/view/{token}/`` proxy), at most one episode in flight — and runs each
episode the same way: the control loop in its own process at real-time priority where allowed
(:class:`~study.trial_process.TrialProcess`), the browser's input mirrored into it, the poses
pushed to the viewer. The episode's plan is a trial plan with copilot ``none`` and corruption
``none`` (plus the set's executed-action noise, when it has one).

The goal of the next episode is the set's goal with the fewest kept episodes, counting the
episodes in flight at other stations of the same set (:meth:`DemoSetInfo.next_goal`); each
episode claims a start seed of its own (:func:`study.demo_sets.claim_seed`). An ended episode
is committed at once with its frames (:func:`study.demo_sets.commit_episode`): kept when it
succeeded, else stored as discarded for review. An episode stopped before its end (the tab
closed, the server stopping) is not stored: a crash loses at most the episode in flight.

Episodes take live slots like trials (:mod:`app.admission`, shared with the participants):
a demonstrator whose Start finds every slot taken is told to try again rather than queued,
so a waiting participant is never passed over by a recording.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.engine import Engine

from app.admission import Admission
from app.goals import goal_prompt
from app.input.channel import InputChannel
from app.input.mapping import BrowserInput
from app.live import TokenRoutes, TrialRun
from app.viewer.pacing import frame_view
from app.viewer.process import ViewerProcess
from app.viewer.server import LiveViewer
from sim.tasks import task_spec
from study.config import ConditionConfig, ViewConfig
from study.corruption import CorruptionConfig
from study.demo_sets import (
    DemoSetInfo,
    claim_seed,
    commit_episode,
    demonstrator_for_token,
    discard_last,
    set_info,
)
from study.errors import CopilotUnavailableError, NotFoundError, StateError
from study.models import utcnow
from study.runner import (
    TrialControl,
    TrialPlan,
    WallClock,
    make_copilot,
    make_live_env,
    make_trial_env,
    run_trial,
)
from study.store import hash_token
from study.trial_process import REALTIME_PRIORITY, TrialProcess
from study.trial_process import available as trial_process_available

log = logging.getLogger(__name__)

DEMO_LABEL = "Demonstration"
INFO_CACHE_S = 0.5  # progress polls within this reuse the last database read
OUTCOME_SHOWN_S = 1.5  # an episode's end stays in the view this long before the next start


@dataclass
class LastEpisode:
    """What the demonstrator's newest episode became."""

    episode_id: int | None
    goal: str
    outcome: str | None
    kept: bool
    status: str  # completed | aborted
    reason: str | None = None
    discarded: bool = False


@dataclass
class DemoStation:
    """One demonstrator's live state (see the module docstring)."""

    demonstrator_id: int
    code: str
    set_id: int
    task: str
    channel: InputChannel = field(default_factory=InputChannel)
    viewer: LiveViewer | ViewerProcess | None = None
    run: TrialRun | None = None
    control: TrialControl | None = None
    thread: threading.Thread | None = None
    last: LastEpisode | None = None
    plan: TrialPlan | None = None  # the episode in flight's (or the last one's)
    # (frame, observation after it) of the episode in flight: what a scripted driver of the
    # page's fake gamepad acts on (app.bench_demos); one reference, replaced each frame
    last_obs: tuple[int, Any] | None = None
    preview_key: tuple | None = None
    last_active: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)
    viewer_lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def key(self) -> int:
        """The station's admission key: negative, so it never meets a session id."""
        return -self.demonstrator_id

    @property
    def busy(self) -> bool:
        run = self.run
        return run is not None and run.phase in ("countdown", "starting", "running")


class DemoManager(TokenRoutes):
    """Every demonstrator station of this server; thread-safe.

    Args mirror :class:`~app.live.LiveManager`'s (and share its ``admission``)."""

    def __init__(
        self,
        engine: Engine,
        *,
        admission: Admission,
        countdown_s: float = 3.0,
        grace_s: float = 3.0,
        viewer_options: dict[str, Any] | None = None,
        loop_process: bool = True,
        loop_priority: int = REALTIME_PRIORITY,
    ) -> None:
        self.engine = engine
        self.admission = admission
        self.countdown_s = float(countdown_s)
        self.grace_s = float(grace_s)
        self.viewer_options = {"shadows": False, **(viewer_options or {})}
        self.loop_process = bool(loop_process) and trial_process_available()
        self.loop_priority = int(loop_priority)
        self._by_token: dict[str, DemoStation] = {}
        # held from choosing an episode's goal until its run is in place, so two demonstrators
        # pressing Start together never get the same last goal
        self._goal_lock = threading.Lock()
        self._info: dict[int, tuple[float, DemoSetInfo]] = {}
        self._lock = threading.Lock()
        self._closing = False

    # --- finding stations
    def attach(self, token: str) -> DemoStation:
        """The station of ``token``'s demonstrator (:class:`NotFoundError` for an unknown one)."""
        if not token or len(token) > 128:
            raise NotFoundError("unknown demonstrator link")
        key = hash_token(token)
        station = self._by_token.get(key)
        if station is not None:
            station.last_active = time.monotonic()
            return station
        who = demonstrator_for_token(self.engine, token)
        with self._lock:
            station = self._by_token.get(key)
            if station is None:
                station = DemoStation(who.demonstrator_id, who.code, who.set_id, who.task)
                self._by_token[key] = station
        return station

    def lookup(self, token: str) -> DemoStation | None:
        """The attached station of ``token`` (memory only: safe on the event loop)."""
        if not token or len(token) > 128:
            return None
        return self._by_token.get(hash_token(token))

    def stations(self) -> list[DemoStation]:
        with self._lock:
            return list(self._by_token.values())

    def busy(self) -> bool:
        """An episode is counting down or running somewhere on this server."""
        return any(s.busy for s in self.stations())

    # --- the set's progress
    def info(self, set_id: int, fresh: bool = False) -> DemoSetInfo:
        now = time.monotonic()
        cached = self._info.get(set_id)
        if fresh or cached is None or now - cached[0] > INFO_CACHE_S:
            cached = (now, set_info(self.engine, set_id))
            self._info[set_id] = cached
        return cached[1]

    def in_flight(self, set_id: int, but: DemoStation | None = None) -> Counter[str]:
        """Goals of the episodes in flight in ``set_id`` (other than ``but``'s)."""
        return Counter(
            s.run.goal
            for s in self.stations()
            if s.set_id == set_id and s is not but and s.busy and s.run is not None
        )

    def next_goal(self, station: DemoStation, fresh: bool = False) -> str | None:
        info = self.info(station.set_id, fresh=fresh)
        return info.next_goal(self.in_flight(station.set_id, but=station))

    # --- the viewer
    def _ensure_viewer(self, station: DemoStation, env: Any) -> LiveViewer | ViewerProcess:
        if station.viewer is None or not station.viewer.running:
            old, station.viewer = station.viewer, None
            if old is not None:
                old.stop()
            kind = ViewerProcess if self.loop_process else LiveViewer
            # the task's default view: a set is recorded under no study
            cues = ViewConfig().depth_cues
            station.viewer = kind.start(env.scene(), depth_cues=cues, **self.viewer_options)
        return station.viewer

    def _show(
        self,
        station: DemoStation,
        task: str,
        goal: str,
        seed: int,
        limit: float,
        preview: bool = False,
    ) -> None:
        """Show the start of episode ``(goal, seed)`` in the station's view. A ``preview`` gives
        way to an episode that began meanwhile (its start is shown by :meth:`begin`)."""
        key = (goal, seed)
        with station.viewer_lock:
            if preview and station.busy:
                return
            if station.preview_key == key and station.viewer is not None and station.viewer.running:
                return
            env = make_trial_env(task, limit)
            try:
                from study.runner import trial_seeds

                env.reset(seed=trial_seeds(seed).env, options={"goal": goal})
                viewer = self._ensure_viewer(station, env)
                if viewer.has_markers:
                    viewer.set_goal(goal)
                viewer.update(env.poses())
                station.preview_key = key
            finally:
                env.close()

    def preview(self, station: DemoStation) -> str | None:
        """Show the start of the next episode (the next goal, the next free seed); returns the
        goal (None when the set is complete or an episode is in flight)."""
        if station.busy or self._closing:
            return None
        goal = self.next_goal(station)
        if goal is None:
            return None
        info = self.info(station.set_id)
        try:
            seed = info.seed + _peek_seed(self, info)
            self._show(station, info.task, goal, seed, info.time_limit_s, preview=True)
        except Exception:
            log.exception("viewer preview failed for demonstrator %s", station.code)
        return goal

    # --- episodes
    def begin(self, station: DemoStation) -> TrialRun:
        """Start the station's next episode after the countdown (idempotent while one is in
        flight). :class:`StateError` when the set is complete or no live slot is free."""
        with station.lock, self._goal_lock:
            if station.busy:
                assert station.run is not None
                return station.run
            if self._closing:
                raise StateError("the server is shutting down")
            info = self.info(station.set_id, fresh=True)
            goal = info.next_goal(self.in_flight(station.set_id, but=station))
            if goal is None:
                raise StateError("this set has every episode it needs; thank you!")
            if self.admission.start(station.key):
                self.admission.release(station.key)
                raise StateError(
                    "every live place is in use right now; please press Start again in a moment"
                )
            try:
                seed = claim_seed(self.engine, station.set_id)
                spec = task_spec(info.task)
                plan = TrialPlan(
                    trial_id=None,
                    task=info.task,
                    goal=goal,
                    seed=seed,
                    condition=ConditionConfig(label=DEMO_LABEL, copilot="none"),
                    corruption=CorruptionConfig.preset("none", noise_std=info.noise),
                    time_limit_s=info.time_limit_s,
                    control_dt=spec.control_dt,
                )
                run = TrialRun(
                    trial_id=None,
                    is_practice=False,
                    goal=goal,
                    condition=DEMO_LABEL,
                    copilot="none",
                    time_limit_s=info.time_limit_s,
                    control_dt=spec.control_dt,
                    countdown_until=time.monotonic() + self.countdown_s,
                )
                control = TrialControl()
                thread = threading.Thread(
                    target=self._thread,
                    args=(station, run, control, plan),
                    name=f"demo-{station.code}",
                    daemon=True,
                )
                station.last_obs = None
                station.plan = plan  # before the run: whoever sees the new run reads its plan
                station.control, station.run, station.thread = control, run, thread
                try:
                    thread.start()
                except BaseException:
                    station.run = station.control = None
                    raise
            except BaseException:
                self._free_slot(station)
                raise
            return run

    def _free_slot(self, station: DemoStation) -> None:
        """The episode is over: its slot goes back at once (a demonstrator holds none between
        episodes, so a waiting participant is never passed over)."""
        self.admission.finished(station.key)
        self.admission.release(station.key)

    def _thread(
        self, station: DemoStation, run: TrialRun, control: TrialControl, plan: TrialPlan
    ) -> None:
        started_at = utcnow()
        try:
            try:
                self._show(station, plan.task, plan.goal, plan.seed, plan.time_limit_s)
            except Exception:
                log.exception("viewer preview failed for demonstrator %s", station.code)
                run.viewer_errors += 1
            while time.monotonic() < run.countdown_until and not control.aborted:
                time.sleep(0.02)
            if self._closing or control.aborted:
                run.phase, run.message = "error", "the episode was stopped before it began"
                return
            result = self._run(station, run, control, plan)
            run.status, run.outcome = result.status, result.outcome
            run.reason, run.stutters = result.abort_reason, result.stutters
            if result.status == "completed" and result.n_frames > 0:
                episode_id = commit_episode(
                    self.engine,
                    station.set_id,
                    goal=plan.goal,
                    seed=plan.seed,
                    frames=result.frames,
                    outcome=result.outcome,
                    metrics=result.metrics,
                    demonstrator_id=station.demonstrator_id,
                    started_at=started_at,
                )
                kept = result.outcome == "success"
                station.last = LastEpisode(episode_id, plan.goal, result.outcome, kept, "completed")
            else:
                station.last = LastEpisode(
                    None, plan.goal, None, False, "aborted", reason=result.abort_reason
                )
        except CopilotUnavailableError as exc:
            run.phase, run.message, run.detail = "error", "This episode cannot run now.", str(exc)
        except Exception as exc:
            log.exception("demo episode of %s failed", station.code)
            run.phase = "error"
            run.message = "Something went wrong with this episode; it was not stored."
            run.detail = f"{type(exc).__name__}: {exc}"
        finally:
            run.ended = time.monotonic()
            if run.phase != "error":
                run.phase = "finished"
            station.preview_key = None
            self._info.pop(station.set_id, None)
            self._free_slot(station)
        # after the outcome has been on screen a moment, the view shows the next start
        time.sleep(OUTCOME_SHOWN_S)
        try:
            if not station.busy and not self._closing:
                self.preview(station)
        except Exception:  # the set was deleted meanwhile, the database is gone: no preview
            log.exception("the preview after an episode of %s failed", station.code)

    def _run(
        self, station: DemoStation, run: TrialRun, control: TrialControl, plan: TrialPlan
    ) -> Any:
        viewer = station.viewer
        slow = 1.5 * plan.control_dt
        holder: dict[str, Any] = {}

        def on_frame(frame: int, obs: Any, executed: Any, info: dict, copilot: Any) -> None:
            now = time.monotonic()
            if run.started is None:
                run.started, run.phase = now, "running"
            elif run.last_frame is not None:
                gap = now - run.last_frame
                run.max_gap_s = max(run.max_gap_s, gap)
                run.late_frames += gap > slow
            run.last_frame = now
            run.frames += 1
            station.last_obs = (frame, obs)
            current = station.viewer
            if viewer is None or current is None or not current.running:
                return
            try:
                current.update_frames(frame_view(info, holder.get("env"), plan.control_dt))
            except Exception:
                run.viewer_errors += 1

        heading = viewer.heading_deg() if viewer is not None else 0.0
        dim = task_spec(plan.task).action_dim
        source = BrowserInput(station.channel, dim, grace_s=self.grace_s, heading_deg=heading)
        run.phase, run.started = "starting", None
        if not self.loop_process:

            def factory(task: str) -> Any:
                holder["env"] = make_live_env(plan)
                return holder["env"]

            copilot = make_copilot(plan.condition, plan.task, plan.seeds.copilot, "wall")
            return run_trial(
                plan, source, WallClock(run.ticks), copilot, control, factory, on_frame
            )
        proc = TrialProcess(plan, source, dim)
        try:
            proc.wait_ready()
        except BaseException:
            proc.cancel()
            raise
        run.process = proc
        proc.realtime_priority = self.loop_priority
        station.channel.on_sample = proc.publish
        try:
            return proc.run(plan, control, on_frame, run.ticks)
        finally:
            station.channel.on_sample = None

    def discard_last(self, station: DemoStation) -> int | None:
        """Discard the demonstrator's newest kept episode (not while one is in flight)."""
        if station.busy:
            raise StateError("wait for the episode to end")
        episode_id = discard_last(self.engine, station.demonstrator_id)
        if station.last is not None and station.last.episode_id == episode_id:
            station.last.kept, station.last.discarded = False, True
        self._info.pop(station.set_id, None)
        return episode_id

    # --- what the page polls
    def status(self, station: DemoStation) -> dict[str, Any]:
        now = time.monotonic()
        station.last_active = now
        info = self.info(station.set_id)
        goal = None if station.busy else self.next_goal(station)
        run = station.run
        out: dict[str, Any] = {
            "set": info.as_dict(),
            "next_goal": goal,
            "next_prompt": _prompt(info.task, goal) if goal else None,
            "complete": info.complete,
            "viewer": station.viewer is not None and station.viewer.running,
            "input_connections": station.channel.connections,
            "run": None,
            "last": None,
        }
        if run is not None:
            elapsed = (now - run.started) if run.started is not None else 0.0
            out["run"] = {
                "goal": run.goal,
                "prompt": _prompt(info.task, run.goal),
                "phase": run.phase,
                "countdown_s": round(max(0.0, run.countdown_until - now), 2),
                "time_left_s": None
                if run.time_left_s(now) is None
                else round(run.time_left_s(now) or 0.0, 2),
                "time_limit_s": run.time_limit_s,
                "elapsed_s": round(elapsed, 2) if run.phase == "running" else None,
                "status": run.status,
                "outcome": run.outcome,
                "reason": run.reason,
                "message": run.message,
                "frames": run.frames,
            }
        if station.last is not None:
            last = station.last
            out["last"] = {
                "episode_id": last.episode_id,
                "goal": last.goal,
                "outcome": last.outcome,
                "kept": last.kept,
                "discarded": last.discarded,
                "status": last.status,
                "reason": last.reason,
            }
        return out

    def snapshot(self) -> list[dict[str, Any]]:
        """The stations for the admin's live list (and the training runner's "is a trial live")."""
        rows = []
        for s in self.stations():
            run = s.run
            rows.append(
                {
                    "demonstrator": s.code,
                    "set_id": s.set_id,
                    "task": s.task,
                    "busy": s.busy,
                    "goal": run.goal if run else None,
                    "phase": run.phase if run else None,
                    "frames": run.frames if run else 0,
                    "late_frames": run.late_frames if run else 0,
                    "loop": run.loop if run else None,
                    "input": s.channel.stats(),
                }
            )
        return rows

    def shutdown(self, timeout_s: float = 5.0) -> None:
        """Stop every episode in flight (not stored) and every viewer, waiting at most
        ``timeout_s`` in all for the episodes' threads."""
        self._closing = True
        stations = self.stations()
        for s in stations:
            if s.control is not None and s.busy:
                s.control.abort("server shutting down")
        deadline = time.monotonic() + timeout_s
        for s in stations:
            if s.thread is not None:
                s.thread.join(timeout=max(0.0, deadline - time.monotonic()))
            with s.viewer_lock:
                if s.viewer is not None:
                    s.viewer.stop()
                    s.viewer = None


def _peek_seed(manager: DemoManager, info: DemoSetInfo) -> int:
    """The set's next unclaimed seed offset (what the preview shows; Start claims it)."""
    from study.db import read_transaction
    from study.models import DemoSet

    with read_transaction(manager.engine) as db:
        row = db.get(DemoSet, info.id)
        return int(row.next_seed) if row is not None else 0


def _prompt(task: str, goal: str) -> dict[str, str]:
    p = goal_prompt(task, goal)
    return {
        "before": p.before,
        "word": p.word,
        "after": p.after,
        "color": p.color,
        "detail": p.detail,
    }
