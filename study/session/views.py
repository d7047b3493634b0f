"""What a page sees of a session: frozen snapshots built by
:class:`~study.session.flow.Flow`, never database rows (so a page cannot change the study)."""

from __future__ import annotations

from dataclasses import dataclass

from study.questionnaires import FormField, instrument_items


@dataclass(frozen=True)
class ItemView:
    """An item as a page shows it."""

    key: str
    instrument: str
    label: str
    prompt: str
    scale_min: int
    scale_max: int
    anchor_low: str
    anchor_high: str


def item_views(instruments: list[str]) -> tuple[ItemView, ...]:
    """The items of ``instruments``, in order, as a page shows them."""
    return tuple(
        ItemView(
            i.key,
            i.instrument,
            i.label,
            i.prompt,
            i.scale_min,
            i.scale_max,
            i.anchor_low,
            i.anchor_high,
        )
        for name in instruments
        for i in instrument_items(name)
    )


@dataclass(frozen=True)
class TrialView:
    """The current trial as the participant page needs it (no condition label: blinding)."""

    trial_id: int
    position: int | None
    round: int | None
    goal: str
    status: str
    is_practice: bool
    questionnaires: tuple[str, ...] = ()
    items: tuple[ItemView, ...] = ()


@dataclass(frozen=True)
class SessionView:
    """Where a session stands: everything a page needs to render the current step."""

    session_id: int
    study_id: int
    participant: str
    is_pilot: bool
    state: str  # a step name of study.session.steps.STEPS
    paused: bool
    ended_early: bool
    position: int
    n_trials: int
    trial: TrialView | None
    practice_s: float
    practice_remaining_s: float
    demographics: tuple[FormField, ...] = ()
    consent_text: str = ""
    instructions: str | None = None
    end_reason: str | None = None  # why a session ended early (``consent declined``, ...)
