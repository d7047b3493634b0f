"""The study core's error types, in one place so callers (CLI, web pages) can catch by kind.

Every error a participant's or experimenter's bad input can cause is a ``ValueError`` subclass
whose message names the field, item or state at fault; the CLI prints it as one line.
"""

from __future__ import annotations


class StudyError(ValueError):
    """Base class of the study core's user-facing errors."""


class StudyConfigError(StudyError):
    """An invalid study configuration; the message names the field (``conditions[1].gamma``)."""


class AnswerError(StudyError):
    """A questionnaire or demographics answer that is rejected (unknown item, out of range)."""


class NotAwaitingError(StudyError):
    """An answer or action for a trial or session that is not at that step."""


class StateError(StudyError):
    """A session action that the session's current state does not allow."""


class NotFoundError(StudyError):
    """An unknown study, participant, session or trial id."""


class CopilotUnavailableError(StudyError):
    """A condition's copilot kind has no implementation installed yet."""


class DatabaseError(StudyError):
    """A database that cannot be used: corrupt, not a database, or at an unknown revision."""


class WithdrawnError(StudyError):
    """The participant has withdrawn from the study: their link opens no session any more."""


class StudyFullError(StudyError):
    """The open study link admits no new participant: ``max_participants`` is reached."""
