"""The trial runner: the 10 Hz loop that turns input into a finished, measured trial.

Each control period: take the input source's *latest* sample → sanitize it → corrupt it with the
study's corruption (:mod:`study.corruption`, seeded per trial) → the condition's copilot → one
simulator step → outcome check → one trajectory frame. The loop ends when the task reports an
outcome, when the server-side deadline passes (outcome ``timeout``), or when it is aborted (the
experimenter, or the input source disconnecting). :func:`run_trial` knows nothing of the
database; :func:`study.session.trials.run_next_trial` wraps it in the session state machine so
a finished trial is committed with its metrics and frames in one transaction.

Clocks: :class:`WallClock` paces a live trial at the control period and its deadline is wall
time; :class:`VirtualClock` runs as fast as possible (bots, tests) with time advancing one
control period per frame — optionally sleeping a little per frame so a test can catch a trial in
flight. Either way the frame budget is ``round(time_limit_s / control_dt)``.

Interfaces: an input source (:class:`InputSource`: the browser through :class:`LiveInput`, a
surrogate pilot through :class:`SurrogateInput`, a script through :class:`ScriptedInput`) and a
copilot (:class:`Copilot`, the shape of ``policies.copilots.Copilot``). Every kind — No Copilot,
State-Based, DiSCo — comes from the one factory in ``policies.copilots``, the latter two with their
checkpoint (:func:`checkpoint_path`); a missing one is a :class:`CopilotUnavailableError` raised
before the trial starts.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, is_dataclass
from dataclasses import replace as dc_replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from sim.actions import sanitize_action
from sim.tasks import make_env
from study.config import ConditionConfig, ViewConfig
from study.corruption import CorruptionConfig, Corruptor
from study.errors import CopilotUnavailableError
from study.pilots import HumanModel, PilotConfig, SurrogatePilots
from study.trajectory import FrameRecorder, Frames

if TYPE_CHECKING:  # annotations only: the server imports this module without torch
    from policies.copilots import CopilotConfig

# --- seeds ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialSeeds:
    """The independent random streams of one trial, all derived from the trial's seed."""

    env: int
    corruption: int
    copilot: int
    pilot: int


def trial_seeds(seed: int) -> TrialSeeds:
    """Derive the trial's streams from its seed (stored on the trial row)."""
    children = np.random.SeedSequence([int(seed), 0x7121A1]).spawn(4)
    env, corruption, copilot, pilot = (int(c.generate_state(1)[0]) for c in children)
    return TrialSeeds(env=env, corruption=corruption, copilot=copilot, pilot=pilot)


# --- what the runner is given --------------------------------------------------------------


@dataclass(frozen=True)
class TrialPlan:
    """Everything needed to run one trial (built from the database by :mod:`study.session`)."""

    trial_id: int | None
    task: str
    goal: str
    seed: int
    condition: ConditionConfig
    corruption: CorruptionConfig
    time_limit_s: float
    control_dt: float
    is_practice: bool = False
    checkpoint_roots: tuple[Path, ...] | None = None
    """The checkpoint folders of the database the plan came from (its registry folder among
    them: :func:`study.registry.engine_checkpoint_roots`); None: the settings' folders."""
    view: ViewConfig = ViewConfig()
    """The participant's view (the study's ``[view]``): how many pose batches a live trial
    sends per frame, and the depth cues its viewer draws; it never changes the trajectory."""

    @property
    def max_frames(self) -> int:
        return max(1, int(round(self.time_limit_s / self.control_dt)))

    @property
    def seeds(self) -> TrialSeeds:
        return trial_seeds(self.seed)


@dataclass(frozen=True)
class InputSample:
    """One input sample: the action in [-1, 1]^dim, its sequence number, stamp and held keys."""

    action: np.ndarray
    seq: int = 0
    t: float = 0.0
    keys: int = 0


class InputSource(Protocol):
    """Where the participant's input comes from (browser websocket, surrogate pilot, script)."""

    def begin(self, plan: TrialPlan, obs: np.ndarray) -> None:
        """A trial starts from ``obs``; the plan tells the goal and seeds."""

    def latest(self, obs: np.ndarray) -> InputSample:
        """The most recent sample (``obs`` is what the participant sees now)."""

    def connected(self) -> bool:
        """False once the participant is gone: the runner then aborts with ``disconnect``."""


class ScriptedInput:
    """Plays back a fixed list of actions (the last one is held); for tests and replays."""

    def __init__(self, actions: np.ndarray | list, disconnect_at: int | None = None):
        self.actions = np.atleast_2d(np.asarray(actions, dtype=np.float64))
        self.disconnect_at = disconnect_at
        self._i = 0

    def begin(self, plan: TrialPlan, obs: np.ndarray) -> None:
        self._i = 0

    def latest(self, obs: np.ndarray) -> InputSample:
        a = self.actions[min(self._i, len(self.actions) - 1)]
        self._i += 1
        return InputSample(action=a, seq=self._i, t=float(self._i))

    def connected(self) -> bool:
        return self.disconnect_at is None or self._i < self.disconnect_at


class LiveInput:
    """The input source for a live participant: the web layer hands each sample to :meth:`push`
    as it arrives (from any thread); the runner reads the newest one each frame.

    Out-of-order samples (a lower ``seq`` than the newest) are dropped. Before the first sample
    the action is zero. ``connected()`` turns False after :meth:`disconnect`, or when no sample
    arrived for ``stale_after_s`` seconds (None: never), so the runner aborts with
    ``disconnect``. ``now`` is the clock used for staleness (injectable for tests).
    """

    def __init__(
        self,
        dim: int,
        stale_after_s: float | None = 2.0,
        now: Callable[[], float] = time.monotonic,
    ):
        self.dim = dim
        self.stale_after_s = stale_after_s
        self._now = now
        self._lock = threading.Lock()
        self._sample = InputSample(action=np.zeros(dim), seq=-1, t=0.0, keys=0)
        self._received_at = now()
        self._gone = False

    def push(self, action: Any, seq: int, t: float, keys: int = 0) -> bool:
        """Offer a sample; returns False if it was older than the newest and was dropped."""
        clean = sanitize_action(action, self.dim)
        with self._lock:
            if seq <= self._sample.seq:
                return False
            self._sample = InputSample(action=clean, seq=int(seq), t=float(t), keys=int(keys))
            self._received_at = self._now()
            return True

    def disconnect(self) -> None:
        """The participant's connection closed."""
        with self._lock:
            self._gone = True

    def begin(self, plan: TrialPlan, obs: np.ndarray) -> None:
        with self._lock:
            self._received_at = self._now()

    def latest(self, obs: np.ndarray) -> InputSample:
        with self._lock:
            return self._sample

    def connected(self) -> bool:
        with self._lock:
            if self._gone:
                return False
            if self.stale_after_s is None:
                return True
            return self._now() - self._received_at < self.stale_after_s


class SurrogateInput:
    """A surrogate pilot (the task's expert + a human model) as an input source.

    It emits the *raw* action only: its own corruption is "none" so the runner corrupts bot
    input exactly as it corrupts a live participant's.
    """

    def __init__(self, task: str, human: HumanModel | None = None):
        self.task = task
        self.human = human if human is not None else HumanModel.for_task(task)
        self.config = PilotConfig(
            kind="corrupted", human=self.human, corruption=CorruptionConfig.preset("none")
        )
        self._pilots: SurrogatePilots | None = None
        self._seq = 0

    def begin(self, plan: TrialPlan, obs: np.ndarray) -> None:
        self._pilots = SurrogatePilots(self.task, self.config, [plan.seeds.pilot])
        self._pilots.reset([plan.goal], np.asarray(obs)[None])
        self._seq = 0

    def latest(self, obs: np.ndarray) -> InputSample:
        if self._pilots is None:
            raise RuntimeError("SurrogateInput.latest called before begin")
        raw, _ = self._pilots.act(np.asarray(obs)[None])
        self._seq += 1
        return InputSample(action=raw[0], seq=self._seq, t=float(self._seq))

    def connected(self) -> bool:
        return True


# --- copilots ------------------------------------------------------------------------------


class Copilot(Protocol):
    """The copilot interface of ``policies.copilots`` (one episode, one frame at a time)."""

    def reset(self, first_obs: np.ndarray) -> None: ...

    def step(
        self, obs: np.ndarray, user_action: np.ndarray
    ) -> tuple[np.ndarray, dict[str, Any]]: ...


def checkpoint_path(
    condition: ConditionConfig, task: str, roots: Sequence[Path] | None = None
) -> Path:
    """The policy file of a copilot condition: its ``checkpoint`` (resolved, and only inside
    the checkpoint folders ``roots``, default
    :func:`policies.checkpoint_paths.checkpoint_roots`:
    :func:`policies.checkpoint_paths.confine_checkpoint`, else
    :class:`~policies.checkpoint_paths.CheckpointError`), else the default location
    (:func:`policies.checkpoint_paths.default_checkpoint_path`). A ``registry:NAME`` left in a
    condition (a config that was never stored) is a :class:`CheckpointError` too: only the
    database can say which file it is."""
    from policies.checkpoint_paths import (
        CheckpointError,
        checkpoint_roots,
        confine_checkpoint,
        default_checkpoint_path,
        policy_kind_for,
        registry_name,
    )

    if registry_name(condition.checkpoint) is not None:
        raise CheckpointError(
            f"checkpoint {condition.checkpoint!r} names a registered checkpoint, which is "
            "resolved to its file when the study is created in a database"
        )
    if condition.checkpoint:
        return confine_checkpoint(
            condition.checkpoint, checkpoint_roots() if roots is None else roots
        )
    return default_checkpoint_path(task, policy_kind_for(condition.copilot))


class _AdaptedCopilot:
    """``policies.copilots.Copilot`` with its info dataclass turned into the runner's dict."""

    def __init__(self, inner: Any):
        self.inner = inner

    def reset(self, first_obs: np.ndarray) -> None:
        self.inner.reset(first_obs)

    def step(self, obs: np.ndarray, user_action: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        action, info = self.inner.step(obs, user_action)
        return action, {  # no plan array: the frame hook gets this dict's contents every frame
            "latency_ms": getattr(info, "latency_ms", None),
            "stutter": bool(getattr(info, "stutter", False)),
            "warmup": bool(getattr(info, "warmup", False)),
            "plan_frame": getattr(info, "plan_frame", None),
            "counters": getattr(info, "counters", None) or {},
        }

    @property
    def planner_priority(self) -> int:
        """The real-time priority of the copilot's planner thread (0: normal; DiSCo only)."""
        return int(getattr(self.inner, "planner_priority", 0))

    @planner_priority.setter
    def planner_priority(self, priority: int) -> None:
        if hasattr(self.inner, "planner_priority"):
            self.inner.planner_priority = priority

    @property
    def planner_obtained(self) -> str | None:
        """What the planner thread got when it raised itself (None: not yet, or no planner)."""
        return getattr(self.inner, "planner_obtained", None)

    def close(self) -> None:
        close = getattr(self.inner, "close", None)
        if close is not None:
            close()


def copilot_config(
    condition: ConditionConfig,
    task: str,
    seed: int = 0,
    clock: str = "virtual",
) -> CopilotConfig:
    """The :class:`~policies.copilots.CopilotConfig` a trial of ``condition`` runs: the task's
    preset (``CopilotConfig.preset``) with the condition's parameters (None: the preset's)."""
    from policies.copilots import CopilotConfig

    params = {k: v for k, v in condition.copilot_params().items() if v is not None}
    return CopilotConfig.preset(task, condition.copilot, seed=seed, clock=clock, **params)


def make_copilot(
    condition: ConditionConfig,
    task: str,
    seed: int,
    clock: str,
    roots: Sequence[Path] | None = None,
) -> Copilot:
    """The condition's copilot, from the one copilot factory (``policies.copilots``), with its
    checkpoint (:func:`checkpoint_path` in ``roots``; holding the condition's
    ``checkpoint_sha256``, when it has one). Anything missing raises
    :class:`CopilotUnavailableError` naming the condition."""
    try:
        from policies.copilots import make_copilot as factory
    except ImportError as exc:
        raise CopilotUnavailableError(
            f"copilot {condition.copilot!r} (condition {condition.label!r}) is not available: {exc}"
        ) from None
    try:
        path = None
        if condition.copilot != "none":
            from policies.checkpoint_paths import check_sha256

            path = check_sha256(
                checkpoint_path(condition, task, roots), condition.checkpoint_sha256
            )
        config = copilot_config(condition, task, seed, clock)
        return _AdaptedCopilot(factory(config, path, task=task))
    except ValueError as exc:  # CopilotConfigError, CheckpointError
        raise CopilotUnavailableError(
            f"copilot {condition.copilot!r} (condition {condition.label!r}) is not available: {exc}"
        ) from None


# --- clocks --------------------------------------------------------------------------------


class Clock(Protocol):
    """Time as the runner sees it."""

    kind: str  # "wall" | "virtual" (also what the copilot is told)

    def now(self) -> float: ...

    def wait_until(self, t: float) -> None: ...


class TickStats:
    """When each control period of a wall-clock loop really began (the last ``maxlen``).

    :meth:`record` costs one deque append per period. :meth:`summary` gives the *jitter* — how
    far each period (start to next start) was from the nominal one, ``|Δt − dt|`` — and the
    *lateness* of each start behind its schedule (``t0 + i · dt``), as p50 / p99 / max in ms.
    """

    def __init__(self, maxlen: int = 6000) -> None:
        self._starts: deque[float] = deque(maxlen=maxlen)
        self._late: deque[float] = deque(maxlen=maxlen)
        self._lock = threading.Lock()

    def record(self, scheduled: float, actual: float) -> None:
        """A period scheduled at ``scheduled`` began at ``actual`` (same clock, seconds)."""
        with self._lock:
            self._starts.append(actual)
            self._late.append(max(0.0, actual - scheduled))

    def __len__(self) -> int:
        return len(self._starts)

    def summary(self, period_s: float, last: int | None = None) -> dict[str, Any]:
        """``n`` periods seen, ``jitter_{p50,p99,max}_ms`` and ``late_{p50,p99,max}_ms``
        (``None`` until there are two starts). ``last``: only the newest ``last`` periods (a
        measurement window, e.g. ``disco bench web``'s); ``n`` is then how many were used."""
        with self._lock:
            starts = np.fromiter(self._starts, dtype=np.float64, count=len(self._starts))
            late = np.fromiter(self._late, dtype=np.float64, count=len(self._late))
        if last is not None:
            if last < 1:
                raise ValueError(f"last must be >= 1, got {last}")
            starts, late = starts[-last:], late[-last:]
        out: dict[str, Any] = {"n": int(len(starts))}
        jitter = np.abs(np.diff(starts) - period_s) * 1e3 if len(starts) > 1 else None
        for name, values in (("jitter", jitter), ("late", late * 1e3 if len(late) > 1 else None)):
            for label, q in (("p50", 50.0), ("p99", 99.0), ("max", 100.0)):
                out[f"{name}_{label}_ms"] = (
                    None if values is None else round(float(np.percentile(values, q)), 3)
                )
        return out


class TickRecorder(Protocol):
    """Where a wall clock reports each period's start (:class:`TickStats`, or a forwarder)."""

    def record(self, scheduled: float, actual: float) -> None: ...


class WallClock:
    """Real time: ``wait_until`` sleeps; the deadline is wall time. With ``ticks``, each
    ``wait_until`` (one per control period) records when the period really began."""

    kind = "wall"

    def __init__(self, ticks: TickRecorder | None = None) -> None:
        self.ticks = ticks

    def now(self) -> float:
        return time.monotonic()

    def wait_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if self.ticks is not None:
            self.ticks.record(t, time.monotonic())


class VirtualClock:
    """Simulated time, as fast as possible; ``sleep_per_frame`` slows it for tests."""

    kind = "virtual"

    def __init__(self, sleep_per_frame: float = 0.0):
        self.sleep_per_frame = sleep_per_frame
        self._t = 0.0

    def now(self) -> float:
        return self._t

    def wait_until(self, t: float) -> None:
        self._t = max(self._t, t)
        if self.sleep_per_frame > 0:
            time.sleep(self.sleep_per_frame)


# --- the loop ------------------------------------------------------------------------------


class TrialControl:
    """Thread-safe handle to stop a running trial from outside (experimenter, web layer)."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason: str | None = None

    def abort(self, reason: str) -> None:
        """Ask the loop to stop and record the trial as aborted with ``reason``."""
        if not self._event.is_set():
            self.reason = reason
            self._event.set()

    @property
    def aborted(self) -> bool:
        return self._event.is_set()


@dataclass
class TrialResult:
    """What a trial produced: ``status`` is ``completed`` (with outcome) or ``aborted``."""

    status: str
    outcome: str | None
    metrics: dict[str, Any]
    frames: Frames
    abort_reason: str | None = None
    stutters: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return self.frames.n


EnvFactory = Callable[[str], Any]


def make_trial_env(task: str, time_limit_s: float | None = None) -> Any:
    """The task's environment, with its own time limit set to the study's where it has one.

    Environments that keep a ``config`` dataclass with ``time_limit_s`` (the intersection and
    Panda tasks) are rebuilt with the study's limit; the runner's frame budget applies anyway.
    """
    env = make_env(task)
    config = getattr(env, "config", None)
    if (
        time_limit_s is not None
        and is_dataclass(config)
        and hasattr(config, "time_limit_s")
        and abs(float(config.time_limit_s) - time_limit_s) > 1e-9
    ):
        env.close()
        env = make_env(task, config=dc_replace(config, time_limit_s=float(time_limit_s)))
    return env


def make_live_env(plan: TrialPlan) -> Any:
    """The environment of a live trial: :func:`make_trial_env`, with the study's view batches
    per control frame (``[view] update_hz``) on the environments that make them. They are
    read-only copies of the poses: the trajectory is the same."""
    env = make_trial_env(plan.task, plan.time_limit_s)
    if hasattr(env, "display_steps"):
        env.display_steps = plan.view.display_steps(plan.control_dt)
    return env


@dataclass(frozen=True)
class CopilotFrame:
    """What the copilot did at one frame, as the frame hook sees it (no plan array).

    ``latency_ms``: compute time of the plan that produced this frame's action (DiSCo: the same
    plan's for every frame it plays; ``None`` before the first plan and for No Copilot);
    ``plan_frame``: the frame that plan was requested at (a new value = a new plan);
    ``counters``: the copilot's running totals (``frames``, ``plans_requested``, ``plans_used``,
    ``stutters``, ``warmup_frames``; empty for a stub).
    """

    latency_ms: float | None = None
    stutter: bool = False
    warmup: bool = False
    plan_frame: int | None = None
    counters: dict[str, int] = field(default_factory=dict)

    @classmethod
    def of(cls, info: dict[str, Any]) -> CopilotFrame:
        """From a copilot's per-frame info dict (missing keys take the defaults)."""
        latency = info.get("latency_ms")
        plan_frame = info.get("plan_frame")
        return cls(
            latency_ms=None if latency is None else float(latency),
            stutter=bool(info.get("stutter", False)),
            warmup=bool(info.get("warmup", False)),
            plan_frame=None if plan_frame is None else int(plan_frame),
            counters=info.get("counters") or {},
        )


# (frame, obs after the step, executed action, env info, what the copilot did)
FrameCallback = Callable[[int, np.ndarray, np.ndarray, dict[str, Any], CopilotFrame], None]


def run_trial(
    plan: TrialPlan,
    source: InputSource,
    clock: Clock | None = None,
    copilot: Copilot | None = None,
    control: TrialControl | None = None,
    env_factory: EnvFactory = make_env,
    on_frame: FrameCallback | None = None,
) -> TrialResult:
    """Run one trial to its end; returns the result (does not touch the database).

    ``on_frame(frame, obs, executed, info, copilot)`` runs after every simulator step, on the
    loop's thread (``copilot``: a :class:`CopilotFrame`); keep it cheap."""
    clock = clock or VirtualClock()
    control = control or TrialControl()
    copilot = copilot or make_copilot(
        plan.condition, plan.task, plan.seeds.copilot, clock.kind, plan.checkpoint_roots
    )
    env = env_factory(plan.task)
    try:
        return _loop(plan, source, clock, copilot, control, env, on_frame)
    finally:
        for part in (env, copilot):
            close = getattr(part, "close", None)
            if close is not None:
                close()


def _loop(
    plan: TrialPlan,
    source: InputSource,
    clock: Clock,
    copilot: Copilot,
    control: TrialControl,
    env: Any,
    on_frame: FrameCallback | None,
) -> TrialResult:
    seeds = plan.seeds
    obs, _ = env.reset(seed=seeds.env, options={"goal": plan.goal})
    obs = np.asarray(obs, dtype=np.float64)
    dim = int(np.prod(env.action_space.shape))
    corruptor = Corruptor(plan.corruption, dim, [seeds.corruption])
    copilot.reset(obs)
    source.begin(plan, obs)
    recorder = FrameRecorder(dim, obs.size)
    dt = plan.control_dt
    t0 = clock.now()
    outcome: str | None = None
    metrics: dict[str, Any] = {}
    stutters = 0
    abort_reason: str | None = None
    for frame in range(plan.max_frames):
        clock.wait_until(t0 + frame * dt)
        if control.aborted:
            abort_reason = control.reason or "aborted"
            break
        if not source.connected():
            abort_reason = "disconnect"
            break
        if clock.now() - t0 >= plan.time_limit_s:  # wall-clock deadline (late loop)
            break
        sample = source.latest(obs)
        raw = sanitize_action(sample.action, dim)
        corrupted = np.clip(corruptor(raw[None])[0], -1.0, 1.0)
        executed, cinfo = copilot.step(obs, corrupted)
        executed = sanitize_action(executed, dim)
        stutter = bool(cinfo.get("stutter", False))
        stutters += stutter
        recorder.add(
            t=clock.now() - t0,
            input_seq=sample.seq,
            input_t=sample.t,
            keys=sample.keys,
            raw=raw,
            corrupted=corrupted,
            executed=executed,
            obs=obs,
            latency_ms=cinfo.get("latency_ms"),
            stutter=stutter,
        )
        obs, _, terminated, truncated, info = env.step(executed)
        obs = np.asarray(obs, dtype=np.float64)
        metrics = dict(info.get("metrics", {}))
        if on_frame is not None:
            on_frame(frame, obs, executed, info, CopilotFrame.of(cinfo))
        if terminated or truncated:
            outcome = str(info.get("outcome", metrics.get("outcome", "timeout")))
            break
    frames = recorder.frames()
    if abort_reason is not None:
        return TrialResult("aborted", None, metrics, frames, abort_reason, stutters)
    if outcome is None or outcome == "running":  # the runner's deadline ended it
        outcome = "timeout"
        metrics = {**metrics, "outcome": "timeout", "time_s": round(frames.n * dt, 6)}
    metrics["outcome"] = outcome
    return TrialResult("completed", outcome, metrics, frames, None, stutters)
