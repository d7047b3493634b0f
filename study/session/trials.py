"""Running a session's next trial through the flow: prepare, start, run, commit.

The loop itself is :func:`study.runner.run_trial` (or a :mod:`study.trial_process` child);
this wraps it in the session's state machine so that a finished trial is stored and moves the
session on, and a failed or aborted one is recorded as aborted with why.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from study.errors import StateError
from study.runner import (
    Clock,
    EnvFactory,
    FrameCallback,
    InputSource,
    TrialControl,
    TrialResult,
    VirtualClock,
    make_copilot,
    make_trial_env,
    run_trial,
)
from study.session.flow import Flow

if TYPE_CHECKING:
    from study.trial_process import TrialProcess


def run_next_trial(
    flow: Flow,
    session_id: int,
    source: InputSource,
    clock: Clock | None = None,
    control: TrialControl | None = None,
    env_factory: EnvFactory | None = None,
    on_frame: FrameCallback | None = None,
    actor: str = "participant",
    isolate: Callable[[TrialProcess], None] | None = None,
    network: Callable[[], dict[str, Any] | None] | None = None,
) -> TrialResult:
    """Prepare, start, run and commit the session's next trial (practice or main).

    A copilot that is not available fails before anything is written. An exception while the
    trial runs records it as aborted (``error: ...``) and is re-raised.

    ``isolate``: run the loop in its own process at real-time priority
    (:mod:`study.trial_process`; wall clock only, ``env_factory`` is not used). The callable
    gets the :class:`~study.trial_process.TrialProcess` before the trial starts, so the caller
    can have its input channel call ``publish`` on every sample; ``clock`` supplies the
    :class:`~study.runner.TickStats` the periods are recorded in.

    ``network``: called once the loop has ended, before the result is stored; what it returns
    (the input channel's network quality, ``input_rtt_p50_ms`` …) is stored with the trial
    (``result.extra["network"]``).
    """
    clock = clock or VirtualClock()
    if isolate is not None and clock.kind != "wall":
        raise ValueError("a trial in its own process runs on the wall clock: pass a WallClock")
    plan = flow.prepare(session_id)
    proc: TrialProcess | None = None
    if isolate is not None:
        from sim.tasks import task_spec
        from study.trial_process import TrialProcess

        proc = TrialProcess(plan, source, task_spec(plan.task).action_dim)
        proc.wait_ready()  # CopilotUnavailableError before anything is written
        copilot = None
    else:
        copilot = make_copilot(
            plan.condition, plan.task, plan.seeds.copilot, clock.kind, plan.checkpoint_roots
        )
    try:
        plan = flow.start(session_id, plan)
    except BaseException:
        if proc is not None:
            proc.cancel()
        raise
    assert plan.trial_id is not None
    factory = env_factory or (lambda task: make_trial_env(task, plan.time_limit_s))
    try:
        if proc is not None and isolate is not None:
            try:
                isolate(proc)
            except BaseException:
                proc.cancel()
                raise
            ticks = getattr(clock, "ticks", None)
            result = proc.run(plan, control or TrialControl(), on_frame, ticks)
        else:
            result = run_trial(plan, source, clock, copilot, control, factory, on_frame)
    except BaseException as exc:
        flow.abort_trial(plan.trial_id, f"error: {type(exc).__name__}: {exc}", actor="system")
        raise
    if network is not None:
        result = replace(result, extra={**result.extra, "network": network()})
    try:
        if result.status == "completed":
            flow.complete_trial(plan.trial_id, result)
        else:
            reason = result.abort_reason or "aborted"
            who = actor if reason == "disconnect" else "admin"
            flow.abort_trial(plan.trial_id, reason, actor=who, result=result)
    except StateError:
        # Someone ended the session or aborted the trial in the database meanwhile: that
        # decision stands and this result is not stored.
        flow.log_event(session_id, "result-discarded", "system", trial_id=plan.trial_id)
        result = replace(result, status="aborted", abort_reason="superseded")
    return result
