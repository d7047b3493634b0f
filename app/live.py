"""Live sessions: each participant's trials run at 10 Hz in their own process, fed by the browser.

A :class:`LiveSession` exists for every participant whose page was opened since the server
started. It owns

* the session's :class:`~app.input.channel.InputChannel` (the ``/input/{token}`` websocket
  writes into it; the control loop reads its newest sample without a lock),
* one viewer (viser on 127.0.0.1, reached through ``/view/{token}/``), built from the task's
  scene on the first trial and reused for every later one: a
  :class:`~app.viewer.process.ViewerProcess` of its own beside the trial processes
  (``loop_process``), else a :class:`~app.viewer.server.LiveViewer` on threads of this one,
* at most one trial at a time: a thread here that drives it, and (``loop_process``, the
  default) the trial's own process running the control loop (:mod:`study.trial_process`).

:meth:`LiveManager.begin` prepares the session's next trial (practice or main), shows its start
configuration in the viewer, waits the countdown and runs
:func:`study.session.trials.run_next_trial` with a :class:`~study.runner.WallClock` (10 Hz), a
:class:`~app.input.mapping.BrowserInput` (mirrored into the trial process on every accepted frame)
and the runner's ``on_frame`` hook pushing the bodies' poses to the viewer and the copilot's
per-frame report into the run's :class:`CopilotStats` (plan latency, stutters, warm-up frames, for
the admin's live list). The arm's input map follows the viewer's camera heading
(:meth:`app.viewer.scene.SceneView.heading_deg`). Nothing a client does runs on the loop: input
frames are validated on the server's event loop and only replace the channel's newest sample; page
and status requests read counters. Practice trials chain on their own until the practice time is
used, then practice ends.

Admission (:mod:`app.admission`): a trial starts only with a live slot. :meth:`LiveManager.begin`
asks for one; without a free slot the session joins the queue and ``begin`` returns ``None``
(the status then carries the session's place). A thread here (started when someone first waits)
ticks the queue a few times a second: waiters with an open input socket count as seen, and each
waiter given a slot has its trial started (the page only follows the status).

The state that matters (the step, the trial's status, answers) lives in the database through
:class:`~study.session.flow.Flow`; what is here is only the in-flight view of it, rebuilt from the
database after a restart.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from sqlalchemy import select

from app.admission import Admission
from app.input.channel import InputChannel
from app.input.mapping import BrowserInput
from app.viewer.pacing import frame_view
from app.viewer.process import ViewerProcess
from app.viewer.server import LiveViewer
from sim.tasks import task_spec
from study.config import ViewConfig
from study.db import transaction
from study.errors import CopilotUnavailableError, NotFoundError, StateError, StudyError
from study.models import Participant, Study, StudySession, Trial
from study.runner import (
    CopilotFrame,
    TickStats,
    TrialControl,
    TrialPlan,
    WallClock,
    make_live_env,
    make_trial_env,
)
from study.session.flow import Flow
from study.session.steps import DONE, PRACTICE, TRIAL
from study.session.trials import run_next_trial
from study.session.views import SessionView
from study.store import hash_token
from study.trial_process import REALTIME_PRIORITY, TrialProcess
from study.trial_process import available as trial_process_available

log = logging.getLogger(__name__)

MAX_INPUT_CONNECTIONS = 4  # per session: a second tab is fine, a socket flood is not
VIEW_CACHE_S = 0.2  # status polls within this reuse the last database read
VIEW_CACHE_BUSY_S = 1.0
"""The same while a trial is in flight: its step cannot change until the trial ends (which drops
the cached step), and every live session's page polls at 4 Hz (docs/performance.md, ``disco
bench web --participants N``). A pause or an end from another server's admin page shows within
this."""
ADMIT_PERIOD_S = 0.25  # how often waiters are checked and free slots given
VIEWER_RETRY_S = 5.0  # a viewer that died during a trial is restarted at most this often


class CopilotStats:
    """The copilot of one trial as the admin list sees it: fed once per control period by the
    runner's frame hook (:meth:`record`), read by request threads (:meth:`summary`).

    A plan's latency is recorded once, when a new plan first plays (a new ``plan_frame``;
    State-Based: every frame); the last ``window`` latencies give p50 / p99. Stutter, warm-up
    and plan counts are the copilot's own running totals (counted from the per-frame flags for
    a copilot that reports none).
    """

    def __init__(self, window: int = 600) -> None:
        self._latencies: deque[float] = deque(maxlen=window)
        self._lock = threading.Lock()
        self._plan_frame: int | None = None
        self.latest_ms: float | None = None
        self.frames = 0
        self.stutters = 0
        self.warmup_frames = 0
        self.plans_requested = 0
        self.plans_used = 0

    @property
    def plans(self) -> int:
        """Plan latencies in the window."""
        return len(self._latencies)

    def record(self, frame: CopilotFrame) -> None:
        """One control period's report (cheap: a few attribute writes, one append per plan)."""
        with self._lock:
            self.frames += 1
            new_plan = frame.plan_frame is None or frame.plan_frame != self._plan_frame
            if frame.latency_ms is not None and new_plan:
                self._latencies.append(frame.latency_ms)
                self.latest_ms = frame.latency_ms
                self._plan_frame = frame.plan_frame
            c = frame.counters
            if c:
                self.stutters = int(c.get("stutters", self.stutters))
                self.warmup_frames = int(c.get("warmup_frames", self.warmup_frames))
                self.plans_requested = int(c.get("plans_requested", self.plans_requested))
                self.plans_used = int(c.get("plans_used", self.plans_used))
            else:
                self.stutters += frame.stutter
                self.warmup_frames += frame.warmup

    def summary(self) -> dict[str, Any]:
        """``latency_ms`` (the newest plan's), ``latency_p50_ms`` / ``latency_p99_ms`` over the
        window (``None`` before the first plan), ``plans`` (latencies in the window), and the
        ``frames`` / ``stutters`` / ``warmup_frames`` / ``plans_requested`` / ``plans_used``
        counts of the trial."""
        with self._lock:
            lat = np.fromiter(self._latencies, dtype=np.float64, count=len(self._latencies))
            out: dict[str, Any] = {
                "latency_ms": _round(self.latest_ms, 3),
                "latency_p50_ms": None,
                "latency_p99_ms": None,
                "plans": int(len(lat)),
                "frames": self.frames,
                "stutters": self.stutters,
                "warmup_frames": self.warmup_frames,
                "plans_requested": self.plans_requested,
                "plans_used": self.plans_used,
            }
        if len(lat):
            out["latency_p50_ms"] = round(float(np.percentile(lat, 50.0)), 3)
            out["latency_p99_ms"] = round(float(np.percentile(lat, 99.0)), 3)
        return out


@dataclass
class TrialRun:
    """The trial in flight (or the last one) as pages and the admin list see it."""

    trial_id: int | None
    is_practice: bool
    goal: str
    condition: str
    copilot: str
    time_limit_s: float
    control_dt: float
    countdown_until: float  # time.monotonic()
    phase: str = "countdown"  # countdown | starting | running | finished | error
    started: float | None = None  # monotonic time of the first frame
    last_frame: float | None = None
    ended: float | None = None
    frames: int = 0
    late_frames: int = 0  # control periods that came over 1.5 × dt after the previous one
    max_gap_s: float = 0.0
    viewer_errors: int = 0
    status: str | None = None  # completed | aborted
    outcome: str | None = None
    reason: str | None = None
    stutters: int = 0
    network: dict[str, Any] | None = None  # the input's network quality, once the trial ended
    message: str = ""  # for the participant
    detail: str = ""  # for the experimenter
    ticks: TickStats = field(default_factory=TickStats, repr=False)  # period start times
    copilot_stats: CopilotStats = field(default_factory=CopilotStats, repr=False)
    process: TrialProcess | None = field(default=None, repr=False)  # the loop's, if isolated

    @property
    def loop(self) -> dict[str, Any]:
        """Where the control loop runs: ``process`` (its pid and scheduling, and the copilot
        planner thread's) or ``thread``."""
        if self.process is None:
            return {"where": "thread", "pid": os.getpid(), "priority": "normal"}
        p = self.process
        return {"where": "process", "pid": p.pid, "priority": p.priority, "planner": p.planner}

    def time_left_s(self, now: float) -> float | None:
        if self.phase != "running" or self.started is None:
            return None
        return max(0.0, self.time_limit_s - (now - self.started))

    def loop_hz(self) -> float | None:
        """Control periods per second so far (None before two frames)."""
        if self.started is None or self.last_frame is None or self.frames < 2:
            return None
        span = self.last_frame - self.started
        return (self.frames - 1) / span if span > 0 else None


@dataclass
class LiveSession:
    """One participant's live state (see the module docstring)."""

    session_id: int
    participant_id: int
    participant: str
    study_id: int
    task: str
    is_pilot: bool
    channel: InputChannel = field(default_factory=InputChannel)
    viewer: LiveViewer | ViewerProcess | None = None
    run: TrialRun | None = None
    control: TrialControl | None = None
    thread: threading.Thread | None = None
    preview_key: tuple | None = None
    viewer_cues: bool | None = None  # whether the viewer draws the depth cues
    trials_run: int = 0
    last_active: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)
    viewer_lock: threading.Lock = field(default_factory=threading.Lock)
    _view: SessionView | None = None
    _view_at: float = 0.0

    @property
    def action_dim(self) -> int:
        return task_spec(self.task).action_dim

    @property
    def busy(self) -> bool:
        """A trial is counting down or running."""
        run = self.run
        return run is not None and run.phase in ("countdown", "starting", "running")


class TokenRoutes:
    """What the input websocket and the view proxy ask a manager of live pages (participants'
    sessions, demonstrators' stations): the channel and the viewer port behind a token. A
    subclass has ``lookup(token)`` (an object with ``channel`` and ``viewer``) and
    ``_closing``."""

    _closing: bool

    def lookup(self, token: str) -> Any:
        raise NotImplementedError

    def channel_for(self, token: str) -> InputChannel | None:
        """The input channel for the ``/input/{token}`` websocket (``None`` refuses it)."""
        live = self.lookup(token)
        if live is None or self._closing:
            return None
        if live.channel.connections >= MAX_INPUT_CONNECTIONS:
            return None
        return live.channel

    def viewer_port_for(self, token: str) -> int | None:
        """The viewer port for the viser proxy (``None`` refuses it)."""
        live = self.lookup(token)
        if live is None or live.viewer is None or not live.viewer.running:
            return None
        return live.viewer.port


class LiveManager(TokenRoutes):
    """All live sessions of this server process; thread-safe.

    Args:
        flow: the session state machine.
        countdown_s: seconds between "start" and the first control period.
        grace_s: a trial is aborted (``disconnect``) once no input socket was open this long.
        viewer_options: passed to :meth:`LiveViewer.start` (``shadows`` off by default: cheap
            for software WebGL).
        loop_process: run each trial's control loop in its own process at real-time priority
            where allowed (:mod:`study.trial_process`); off, it runs on a thread of this one.
        loop_priority: the ``SCHED_FIFO`` priority that process's loop asks for (0: normal).
        admission: the live slots and their queue (default: no limit).
    """

    def __init__(
        self,
        flow: Flow,
        *,
        countdown_s: float = 3.0,
        grace_s: float = 3.0,
        viewer_options: dict[str, Any] | None = None,
        loop_process: bool = True,
        loop_priority: int = REALTIME_PRIORITY,
        admission: Admission | None = None,
    ) -> None:
        self.flow = flow
        self.admission = admission if admission is not None else Admission(0)
        self._pump: threading.Thread | None = None
        self.loop_process = bool(loop_process) and trial_process_available()
        if loop_process and not self.loop_process:
            log.warning("no forkserver on this platform: trial loops run on server threads")
        self.loop_priority = int(loop_priority)
        self.engine = flow.engine
        self.countdown_s = float(countdown_s)
        self.grace_s = float(grace_s)
        self.viewer_options = {"shadows": False, **(viewer_options or {})}
        self._by_token: dict[str, LiveSession] = {}
        self._by_session: dict[int, LiveSession] = {}
        self._lock = threading.Lock()
        self._closing = False
        self._last_reap = time.monotonic()

    # --- finding sessions
    def attach(self, token: str) -> LiveSession:
        """The live session of ``token``'s participant, opening their session on first use.

        Raises :class:`NotFoundError` for an unknown token (checked against the stored hash)."""
        if not token or len(token) > 128:
            raise NotFoundError("unknown access token")
        key = hash_token(token)
        self._reap_idle()
        live = self._by_token.get(key)
        if live is not None:
            live.last_active = time.monotonic()
            return live
        with transaction(self.engine) as db:
            p = db.scalar(select(Participant).where(Participant.token_hash == key))
            if p is None:
                raise NotFoundError("unknown access token")
            study = db.get(Study, p.study_id)
            assert study is not None
            pid, code, pilot, study_id, task = p.id, p.code, p.is_pilot, study.id, study.task
        view = self.flow.open_session(pid)
        if view.trial is not None and view.trial.status == "running":
            # Its trial is running, but not here: if its server died (the participant was sent
            # here instead), record it as aborted now rather than at the next lease renewal.
            if self.flow.recover_interrupted(session_ids=[view.session_id]):
                view = self.flow.view(view.session_id)
        with self._lock:
            live = self._by_token.get(key)
            if live is None:
                live = LiveSession(
                    session_id=view.session_id,
                    participant_id=pid,
                    participant=code,
                    study_id=study_id,
                    task=task,
                    is_pilot=bool(pilot),
                )
                self._by_token[key] = live
                self._by_session[live.session_id] = live
        return live

    def lookup(self, token: str) -> LiveSession | None:
        """The live session of ``token`` if it is attached (memory only: safe on the loop)."""
        if not token or len(token) > 128:
            return None
        return self._by_token.get(hash_token(token))

    def by_session(self, session_id: int) -> LiveSession | None:
        """The live session of ``session_id``, if attached."""
        return self._by_session.get(session_id)

    def sessions(self) -> list[LiveSession]:
        """Every attached session, oldest first."""
        with self._lock:
            return list(self._by_session.values())

    def view(self, live: LiveSession, fresh: bool = False) -> SessionView:
        """The session's step from the database (cached for a fraction of a second, for up to a
        second while a trial is in flight: :data:`VIEW_CACHE_BUSY_S`). A session
        seen at its end gives up its live slot (every way there — the last answers, the
        experimenter ending it, declining consent — is followed by a read of its step)."""
        now = time.monotonic()
        ttl = VIEW_CACHE_BUSY_S if live.busy else VIEW_CACHE_S
        if fresh or live._view is None or now - live._view_at > ttl:
            live._view = self.flow.view(live.session_id)
            live._view_at = now
            if live._view.state == DONE:
                self.admission.release(live.session_id)
        return live._view

    def forget_view(self, live: LiveSession) -> None:
        """Drop the cached step (after anything that changes it)."""
        live._view = None

    # --- the viewer
    IDLE_VIEWER_S = 1800.0  # a viewer nobody looked at for this long is stopped

    def _reap_idle(self) -> None:
        """Stop the viewers of sessions left alone (no trial, no input socket, no page)."""
        now = time.monotonic()
        if now - self._last_reap < 60.0:
            return
        self._last_reap = now
        for live in self.sessions():
            idle = now - live.last_active > self.IDLE_VIEWER_S
            if idle and live.viewer is not None and not live.busy and not live.channel.connections:
                # off the request thread that noticed: a stop waits for the viewer's process
                threading.Thread(target=self.stop_viewer, args=(live,), daemon=True).start()

    def _ensure_viewer(
        self, live: LiveSession, env: Any, view: ViewConfig
    ) -> LiveViewer | ViewerProcess:
        """The session's viewer, started if needed, drawing the study's depth cues."""
        cues = bool(view.depth_cues)
        if live.viewer is None or not live.viewer.running or live.viewer_cues != cues:
            old, live.viewer = live.viewer, None
            if old is not None:
                old.stop()  # a viewer process that died: free its pipes
            kind = ViewerProcess if self.loop_process else LiveViewer
            live.viewer = kind.start(env.scene(), depth_cues=cues, **self.viewer_options)
            live.viewer_cues = cues
        return live.viewer

    def _revive_viewer(self, live: LiveSession, plan: TrialPlan, last: list[float]) -> None:
        """A session's viewer process died during a trial: start another, showing the trial's
        scene (the browser's viewer reconnects by itself), at most once per
        :data:`VIEWER_RETRY_S` (``last`` holds the previous attempt's time)."""
        now = time.monotonic()
        if now - last[0] < VIEWER_RETRY_S or self._closing:
            return
        last[0] = now
        log.warning("the viewer of session %s died; starting another", live.session_id)
        live.preview_key = None
        self._show_start(live, plan)  # the trial's next frame moves it on from its start

    def preview(self, live: LiveSession) -> bool:
        """Show the start of the session's next trial in its viewer (building the viewer if
        needed); False when there is no trial to show or one is in flight."""
        if live.busy or self._closing:
            return False
        try:
            plan = self.flow.prepare(live.session_id)
        except StudyError:
            return False
        try:
            self._show_start(live, plan)
        except Exception:  # a page must render even when the view cannot be built
            log.exception("viewer preview failed for session %s", live.session_id)
            return False
        return True

    def _show_start(self, live: LiveSession, plan: TrialPlan) -> None:
        key = (plan.trial_id, plan.is_practice, plan.seed, plan.goal)
        with live.viewer_lock:
            if live.preview_key == key and live.viewer is not None and live.viewer.running:
                return
            env = make_trial_env(plan.task, plan.time_limit_s)
            try:
                env.reset(seed=plan.seeds.env, options={"goal": plan.goal})
                viewer = self._ensure_viewer(live, env, plan.view)
                if viewer.has_markers:
                    viewer.set_goal(plan.goal)
                viewer.update(env.poses())
                live.preview_key = key
            finally:
                env.close()

    # --- trials
    def begin(self, live: LiveSession) -> TrialRun | None:
        """Start the session's next trial after the countdown (idempotent while one is in
        flight), or, when every live slot is taken, put the session in the queue and return
        ``None`` (its trial then starts by itself when a slot is given to it). Raises
        :class:`StateError` when the session has no trial to start now."""
        with live.lock:
            if live.busy:
                assert live.run is not None
                return live.run
            self._check_startable(live)
            if self.admission.start(live.session_id):
                self._ensure_pump()
                return None
            try:
                return self._launch(live)
            except BaseException:
                self.admission.finished(live.session_id)
                raise

    def _check_startable(self, live: LiveSession) -> None:
        if self._closing:
            raise StateError("the server is shutting down")
        view = self.view(live, fresh=True)
        if view.paused:
            raise StateError("the session is paused by the experimenter; please wait")
        if view.state not in (PRACTICE, TRIAL):
            raise StateError(f"the session is at step {view.state!r}; no trial to start")

    def _launch(self, live: LiveSession) -> TrialRun:
        """Prepare the next trial and start its thread (``live.lock`` held, a slot held)."""
        plan = self.flow.prepare(live.session_id)
        run = TrialRun(
            trial_id=plan.trial_id,
            is_practice=plan.is_practice,
            goal=plan.goal,
            condition=plan.condition.label,
            copilot=plan.condition.copilot,
            time_limit_s=plan.time_limit_s,
            control_dt=plan.control_dt,
            countdown_until=time.monotonic() + self.countdown_s,
        )
        control = TrialControl()
        live.run, live.control = run, control
        live.thread = threading.Thread(
            target=self._trial_thread,
            args=(live, run, control, plan),
            name=f"trial-session-{live.session_id}",
            daemon=True,
        )
        live.thread.start()
        return run

    def _trial_thread(
        self, live: LiveSession, run: TrialRun, control: TrialControl, plan: TrialPlan
    ) -> None:
        try:
            try:
                self._show_start(live, plan)
            except Exception:  # the view is a convenience: the trial can run without it
                log.exception("viewer preview failed for session %s", live.session_id)
                run.viewer_errors += 1
            while time.monotonic() < run.countdown_until and not control.aborted:
                time.sleep(0.02)
            if self._closing:
                run.phase, run.message = "error", "the server is shutting down"
                return
            self._run_trial(live, run, control, plan)
        except CopilotUnavailableError as exc:
            log.error("session %s: %s", live.session_id, exc)
            run.phase = "error"
            run.message = "This trial cannot run right now. Please tell the experimenter."
            run.detail = str(exc)
        except StudyError as exc:  # paused or moved on meanwhile
            run.phase, run.message, run.detail = "error", str(exc), str(exc)
        except Exception as exc:
            log.exception("trial thread of session %s failed", live.session_id)
            run.phase = "error"
            run.message = "Something went wrong with this trial. Please tell the experimenter."
            run.detail = f"{type(exc).__name__}: {exc}"
        finally:
            run.ended = time.monotonic()
            if run.phase != "error":
                run.phase = "finished"
            self.forget_view(live)
            self.admission.finished(live.session_id)
            self._after_trial(live, run)

    def _run_trial(
        self, live: LiveSession, run: TrialRun, control: TrialControl, plan: TrialPlan
    ) -> None:
        holder: dict[str, Any] = {}
        viewer = live.viewer
        revived = [0.0]  # when a dead viewer was last restarted
        slow = 1.5 * plan.control_dt

        def factory(task: str) -> Any:  # the loop on a thread of this process only
            env = make_live_env(plan)
            holder["env"] = env
            return env

        def on_frame(
            frame: int, obs: Any, executed: Any, info: dict[str, Any], copilot: CopilotFrame
        ) -> None:
            now = time.monotonic()
            run.copilot_stats.record(copilot)
            run.stutters = run.copilot_stats.stutters
            if run.started is None:
                run.started, run.phase = now, "running"
                live.channel.network.begin_window(late_after_ms=1000.0 * plan.control_dt)
            elif run.last_frame is not None:
                gap = now - run.last_frame
                run.max_gap_s = max(run.max_gap_s, gap)
                run.late_frames += gap > slow
            run.last_frame = now
            run.frames += 1
            if viewer is not None:
                try:
                    current = live.viewer  # None: stopped on purpose (the session ended)
                    if current is not None and not current.running and not control.aborted:
                        run.viewer_errors += 1  # it died
                        self._revive_viewer(live, plan, revived)
                        current = live.viewer
                    if current is not None and current.running:
                        current.update_frames(frame_view(info, holder.get("env"), plan.control_dt))
                except Exception:
                    run.viewer_errors += 1
                    if run.viewer_errors == 1:
                        log.exception("viewer update failed (session %s)", live.session_id)

        heading = viewer.heading_deg() if viewer is not None else 0.0
        source = BrowserInput(
            live.channel, live.action_dim, grace_s=self.grace_s, heading_deg=heading
        )
        run.phase = "starting"  # "running" from the first control period on
        run.started = None

        def network() -> dict[str, Any] | None:
            stats = live.channel.network.end_window()  # None: no control period ran
            run.network = None if stats is None else stats.as_dict()
            return None if stats is None else stats.columns()

        def isolate(proc: TrialProcess) -> None:
            run.process = proc
            proc.realtime_priority = self.loop_priority
            live.channel.on_sample = proc.publish

        try:
            result = run_next_trial(
                self.flow,
                live.session_id,
                source,
                clock=WallClock(run.ticks),
                control=control,
                env_factory=factory,
                on_frame=on_frame,
                isolate=isolate if self.loop_process else None,
                network=network,
            )
        finally:
            live.channel.on_sample = None
        live.preview_key = None  # the view now shows the end of this trial
        live.trials_run += 1
        run.status, run.outcome = result.status, result.outcome
        run.reason, run.stutters = result.abort_reason, result.stutters

    def _after_trial(self, live: LiveSession, run: TrialRun) -> None:
        """Practice: chain the next practice trial, or end practice once its time is used.
        A finished session: free the viewer."""
        if self._closing:
            return
        try:
            view = self.view(live, fresh=True)
            if view.state == PRACTICE and run.status == "completed":
                if view.practice_remaining_s <= 0:
                    self.flow.finish_practice(live.session_id)
                    self.forget_view(live)
                elif live.channel.connections > 0 and not view.paused:
                    self.begin(live)
            elif view.state == DONE:
                self.admission.release(live.session_id)
                self.stop_viewer(live)
        except StudyError as exc:
            log.info("after trial (session %s): %s", live.session_id, exc)
        except Exception:
            log.exception("after trial (session %s) failed", live.session_id)

    # --- admission
    def _ensure_pump(self) -> None:
        with self._lock:
            if self._pump is None and not self._closing:
                self._pump = threading.Thread(
                    target=self._admit_loop, name="admission", daemon=True
                )
                self._pump.start()

    def _admit_loop(self) -> None:
        """Tick the queue until shutdown (see the module docstring); never raises."""
        while not self._closing:
            time.sleep(ADMIT_PERIOD_S)
            try:
                self.admit_waiting()
            except Exception:
                log.exception("admission tick failed")

    def admit_waiting(self) -> list[int]:
        """One tick of the queue: waiters with an open input socket count as seen; each waiter
        given a slot has its trial started. Returns the sessions admitted."""
        for key in self.admission.waiting():
            live = self.by_session(key)
            if live is None:
                self.admission.release(key)
            elif live.channel.connections > 0:
                self.admission.seen(key)
        admitted = self.admission.tick(self._may_admit)
        for key in admitted:
            self._start_admitted(key)
        return admitted

    def _may_admit(self, key: int) -> bool:
        """A waiter passes its turn while the experimenter has its session paused."""
        live = self.by_session(key)
        if live is None:
            return False
        try:
            return not self.view(live).paused
        except StudyError:
            return False

    def _start_admitted(self, key: int) -> None:
        """Start the trial of a waiter just given a slot; one that cannot start now (moved on,
        ended meanwhile) gives the slot back and leaves the queue."""
        live = self.by_session(key)
        try:
            if live is None:
                raise StateError(f"session {key} is not attached")
            with live.lock:
                if not live.busy:
                    self._check_startable(live)
                    self._launch(live)
        except Exception as exc:
            if not isinstance(exc, StudyError):
                log.exception("admitted session %s could not start", key)
            self.admission.finished(key)
            self.admission.release(key)

    def admission_view(self) -> dict[str, Any]:
        """The slots and the queue for the experimenter and the benchmark:
        :meth:`app.admission.AdmissionSnapshot.as_dict` plus ``queue``, one entry per waiter
        (``session_id``, ``participant``, ``study_id``, ``task``, ``position``, ``since`` (Unix
        time), ``waiting_s``), first first."""
        snap = self.admission.snapshot()
        out = snap.as_dict()
        queue = []
        for e in snap.queue:
            live = self.by_session(e.key)
            queue.append(
                {
                    "session_id": e.key,
                    "participant": live.participant if live else None,
                    "study_id": live.study_id if live else None,
                    "task": live.task if live else None,
                    "position": e.position,
                    "since": round(e.since, 3),
                    "waiting_s": round(e.waiting_s, 1),
                }
            )
        out["queue"] = queue
        return out

    def stop_viewer(self, live: LiveSession) -> None:
        """Stop the session's viewer (a later trial starts a new one)."""
        with live.viewer_lock:
            if live.viewer is not None:
                live.viewer.stop()
                live.viewer = None
                live.preview_key = None

    # --- the experimenter
    def abort(self, session_id: int, reason: str, actor: str = "admin") -> str:
        """Abort the session's trial in flight (or a ``running`` trial no thread owns)."""
        if not reason or not reason.strip():
            raise StateError("an abort needs a reason")
        live = self.by_session(session_id)
        if live is not None and live.busy and live.control is not None:
            live.control.abort(reason.strip())
            return "the running trial is being stopped"
        with transaction(self.engine) as db:
            orphan = db.scalar(
                select(Trial.id).where(Trial.session_id == session_id, Trial.status == "running")
            )
        if orphan is None:
            raise StateError(f"session {session_id} has no running trial")
        self.flow.abort_trial(orphan, reason.strip(), actor=actor)
        if live is not None:
            self.forget_view(live)
        return f"trial {orphan} recorded as aborted"

    def end_session(self, session_id: int, reason: str, actor: str = "admin") -> None:
        """End the session early; a trial in flight is stopped and recorded as aborted."""
        self.flow.end_session(session_id, reason, actor=actor)
        self.admission.release(session_id)  # a trial in flight keeps its slot until it ends
        live = self.by_session(session_id)
        if live is not None:
            if live.control is not None and live.busy:
                live.control.abort(f"session ended: {reason}")
            self.forget_view(live)
            if not live.busy:
                self.stop_viewer(live)

    def detach(self, session_id: int) -> None:
        """Forget the session (its participant withdrew): the next request with its token asks
        the database again, and its viewer stops (once a trial in flight has ended)."""
        with self._lock:
            live = self._by_session.pop(session_id, None)
            if live is not None:
                self._by_token = {k: v for k, v in self._by_token.items() if v is not live}
        if live is None:
            return
        self.admission.release(session_id)
        thread = live.thread
        if live.busy and thread is not None:

            def stop_after() -> None:
                thread.join()  # the trial was told to stop (end_session)
                self.stop_viewer(live)

            threading.Thread(target=stop_after, daemon=True).start()
        else:
            self.stop_viewer(live)

    def reconcile(self) -> None:
        """Stop the trials in flight here that the database says were aborted meanwhile: by
        the experimenter on another server's admin page, or recovered by another server after
        this one's lease lapsed — or whose session is gone (its participant withdrew and was
        deleted from another process: ``disco participant delete``, another server's page).
        Their results are then discarded, never stored twice."""
        busy = [live for live in self.sessions() if live.busy and live.run is not None]
        if not busy:
            return
        trials = {live.run.trial_id: live for live in busy if live.run and live.run.trial_id}
        with transaction(self.engine) as db:
            sessions = [live.session_id for live in busy]
            kept = set(db.scalars(select(StudySession.id).where(StudySession.id.in_(sessions))))
            rows = db.execute(select(Trial.id, Trial.status).where(Trial.id.in_(trials)))
            aborted = {trial_id for trial_id, status in rows if status == "aborted"}
        for live in busy:
            run = live.run
            gone = live.session_id not in kept
            if gone or (run is not None and run.trial_id in aborted):
                if live.control is not None:
                    live.control.abort("deleted elsewhere" if gone else "aborted elsewhere")
                self.forget_view(live)
                if gone:  # nothing left to show: its viewer stops once the trial has ended
                    self.detach(live.session_id)

    def changed(self, session_id: int) -> None:
        """Something outside changed the session (pause / resume): drop cached steps."""
        live = self.by_session(session_id)
        if live is not None:
            self.forget_view(live)

    # --- reporting
    def status(self, live: LiveSession) -> dict[str, Any]:
        """What the participant page polls: the step, the trial in flight and its clock."""
        view = self.view(live)
        now = time.monotonic()
        live.last_active = now
        run = live.run
        out: dict[str, Any] = {
            "state": view.state,
            "paused": view.paused,
            "position": view.position,
            "n_trials": view.n_trials,
            "trial_id": view.trial.trial_id if view.trial else None,
            "practice_left_s": round(max(0.0, view.practice_remaining_s), 1),
            "viewer": live.viewer is not None and live.viewer.running,
            "input_connections": live.channel.connections,
            "queue": None,
            "run": None,
        }
        entry = self.admission.entry(live.session_id)
        if entry is not None:
            self.admission.seen(live.session_id)  # the waiting page's poll keeps its place
            out["queue"] = {
                "position": entry.position,
                "waiting_s": round(entry.waiting_s, 1),
                "max_live": self.admission.max_live,
            }
        if run is not None:
            elapsed = (now - run.started) if run.started is not None else 0.0
            out["run"] = {
                "trial_id": run.trial_id,
                "is_practice": run.is_practice,
                "phase": run.phase,
                "countdown_s": round(max(0.0, run.countdown_until - now), 2),
                "time_left_s": _round(run.time_left_s(now)),
                "time_limit_s": run.time_limit_s,
                "elapsed_s": round(elapsed, 2) if run.phase == "running" else None,
                "status": run.status,
                "outcome": run.outcome,
                "reason": run.reason,
                "message": run.message,
            }
        return out

    def snapshot(self, live: LiveSession, ticks_last: int | None = None) -> dict[str, Any]:
        """One row of the admin's live list (condition labels included), with the counters
        ``disco bench web`` reads: ``input_received``, ``viewer_updates`` and, for the trial,
        ``ticks`` (:meth:`study.runner.TickStats.summary` of its control periods; the newest
        ``ticks_last`` only, when given), ``copilot_stats`` (:meth:`CopilotStats.summary`:
        plan latency, stutters, warm-up) and ``network`` (the input's round trips, messages/s
        and late frames: :class:`app.input.network.NetworkStats`, so far while it runs)."""
        stats = live.channel.stats()
        run = live.run
        try:
            view = self.view(live)
            state, paused, position, n = view.state, view.paused, view.position, view.n_trials
        except StudyError:
            state, paused, position, n = "unknown", False, 0, 0
        row: dict[str, Any] = {
            "session_id": live.session_id,
            "participant": live.participant,
            "study_id": live.study_id,
            "task": live.task,
            "is_pilot": live.is_pilot,
            "state": state,
            "paused": paused,
            "position": position,
            "n_trials": n,
            "input_hz": round(stats.rate_hz, 1),
            "input_received": stats.received,
            "input_connections": stats.connections,
            "input_dropped": sum(stats.dropped.values()),
            "input_last_error": stats.last_error,
            "viewer_clients": live.viewer.clients if live.viewer else 0,
            "viewer_updates": live.viewer.updates if live.viewer else 0,
            "viewer_pid": live.viewer.pid if live.viewer else None,
            "trials_run": live.trials_run,
            "slot": self.admission.holds(live.session_id),
            "queue_position": self.admission.position(live.session_id),
            "run": None,
        }
        if run is not None:
            hidden = (
                "countdown_until",
                "started",
                "last_frame",
                "ended",
                "ticks",
                "copilot_stats",
                "process",
            )
            r = {f.name: getattr(run, f.name) for f in fields(run) if f.name not in hidden}
            r["loop"] = run.loop
            r["ticks"] = run.ticks.summary(run.control_dt, last=ticks_last)
            r["copilot_stats"] = run.copilot_stats.summary()
            r["loop_hz"] = _round(run.loop_hz())
            r["time_left_s"] = _round(run.time_left_s(time.monotonic()))
            r["max_gap_s"] = round(run.max_gap_s, 3)
            window = live.channel.network.window() if run.phase == "running" else None
            r["network"] = window.as_dict() if window is not None else run.network
            row["run"] = r
        return row

    # --- lifecycle
    def shutdown(self, timeout_s: float = 5.0) -> None:
        """Stop every trial in flight (recorded as aborted, re-run later) and every viewer."""
        self._closing = True
        pump = self._pump
        lives = self.sessions()
        for live in lives:
            if live.control is not None and live.busy:
                live.control.abort("server stopped")
        for live in lives:  # every viewer process is told first, then each is waited for
            stop_now = getattr(live.viewer, "request_stop", None)
            if stop_now is not None:
                stop_now()
        deadline = time.monotonic() + timeout_s
        for live in lives:
            t = live.thread
            if t is not None and t.is_alive():
                t.join(max(0.0, deadline - time.monotonic()))
            if live.viewer is not None:
                live.viewer.stop()
        if pump is not None:
            pump.join(max(0.0, deadline - time.monotonic()))


def _round(x: float | None, nd: int = 2) -> float | None:
    return None if x is None else round(x, nd)
