"""The step order of a session: one table, :data:`STEPS`.

A session is at exactly one step; its name is what the ``study_session.state`` column stores,
so the names are data: renaming one would strand every stored session at it (and the column's
CHECK constraint, :data:`study.models.SESSION_STATES`, is built from this table). A step a
study does not have is skipped (``applies``); the per-trial steps repeat once per main trial,
in the order of the session's planned sequence, and :class:`~study.session.flow.Flow` decides
there, from the session's trials, whether a questionnaire is due and whether a trial is left.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from study.config import StudyConfig

CONSENT = "consent"
DEMOGRAPHICS = "demographics"
CHECK = "check"
PRACTICE = "practice"
INSTRUCTIONS = "instructions"
TRIAL = "trial"
QUESTIONNAIRE = "questionnaire"
DONE = "done"


def _always(cfg: StudyConfig) -> bool:
    return True


@dataclass(frozen=True)
class Step:
    """One step: its stored name, what the participant (or a bot) gives to leave it, and
    whether a study has it at all."""

    name: str
    needs: str
    applies: Callable[[StudyConfig], bool] = _always
    per_trial: bool = False  # repeats for every main trial (the trial loop)


STEPS: tuple[Step, ...] = (
    Step(CONSENT, "agreement to the consent text (declining ends the session)"),
    Step(
        DEMOGRAPHICS,
        "the demographics form (skipped when the study asks none)",
        lambda cfg: bool(cfg.demographics),
    ),
    Step(
        CHECK,
        "a passing pre-study check of the browser, device and network (skipped unless "
        "check.enabled; failing it too often, or once with on_failure = screen-out, ends the "
        "session)",
        lambda cfg: cfg.check.enabled,
    ),
    Step(
        PRACTICE,
        "practice trials until their simulated time reaches practice.duration_s "
        "(the experimenter may skip; skipped when it is 0 s)",
        lambda cfg: cfg.practice.duration_s > 0,
    ),
    Step(INSTRUCTIONS, "having read the instructions (the page runs the device check)"),
    Step(TRIAL, "the main trial at the session's position, run to its end", per_trial=True),
    Step(
        QUESTIONNAIRE,
        "answers to the instruments due after that trial (skipped when none is due)",
        per_trial=True,
    ),
    Step(DONE, "nothing: the session is over (completed, ended early or consent declined)"),
)

STEP_NAMES: tuple[str, ...] = tuple(step.name for step in STEPS)


def step_after(cfg: StudyConfig, name: str) -> str:
    """The step that follows ``name`` in the table, skipping the steps ``cfg`` does not have.

    After the last per-trial step this is :data:`DONE`; moving on to the next trial instead is
    the flow's decision (it depends on the session's trials, not on the config alone).
    """
    index = STEP_NAMES.index(name)
    for step in STEPS[index + 1 :]:
        if step.applies(cfg):
            return step.name
    raise ValueError(f"no step after {name!r}")
