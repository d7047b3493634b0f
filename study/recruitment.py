"""Recruitment and withdrawal: who comes in through a study's open link, and who leaves.

**The open link** ``/s/<slug>`` (:func:`enter_by_link`). The slug is random and unguessable
and made when the study is created with ``[recruitment] open_link = true``. A visit creates a
participant (``source = "link"``) under the study row's lock, so two visits at once, on any
number of servers sharing the database, are one at a time:

* with ``participant_id_param`` the platform's id is the participant's ``external_id`` (unique
  per study) and their access token is derived from it with the study's secret key
  (:func:`link_token`), so the same id always returns the same participant, session and
  balancing slot without the plain token ever being stored;
* without it each visitor gets a random token, which the route keeps in a cookie.

The cap ``max_participants`` counts the study's link participants that have not withdrawn;
a returning participant is always let back in.

**Withdrawal** (:func:`withdraw_participant`): the session is ended first (a running trial
recorded as aborted, not re-run), then, in one transaction under the study lock, either the
participant is marked withdrawn and every row kept (``keep``), or the session and everything
that hangs off it — trials, trajectories, answers, demographics, its events — is deleted by
the foreign keys' cascades and the participant row is kept only as a marker: code and token
hash (so their link says they withdrew), ``withdrawn_at``, and the platform id's hash in
place of the id (so the same id cannot enter again), its stored URL parameters dropped
(``delete``). Either way an ``event`` row attached to the study only (it survives the
deletion) records who, when, and how. A withdrawn participant is left out of every export, the
analysis and the balancing count (:meth:`study.session.flow.Flow.open_session`).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
from dataclasses import dataclass
from typing import Literal

from sqlalchemy import Engine, delete, func, or_, select
from sqlalchemy.orm import Session

from study.config import RecruitmentConfig
from study.db import transaction
from study.errors import NotFoundError, StateError, StudyFullError, WithdrawnError
from study.models import Event, Participant, Study, StudySession, utcnow
from study.session.steps import DONE
from study.store import STUDY_LOCK, get_study, hash_token, insert_participant, study_config

MAX_PARAM_LENGTH = 200
"""The longest value a stored URL parameter or a participant id may have."""
WithdrawalMode = Literal["delete", "keep"]
WITHDRAWN_REASON = "withdrawn"
"""The ``end_reason`` of a session its participant withdrew from."""


def new_open_link() -> tuple[str, str]:
    """A new open link: its slug (96 random bits) and the key that derives tokens from ids."""
    return secrets.token_urlsafe(12), secrets.token_hex(32)


def link_token(secret: str, external_id: str) -> str:
    """The access token of the link participant with platform id ``external_id`` (192 bits of
    HMAC-SHA256 under the study's key: as long as a random token)."""
    mac = hmac.new(secret.encode(), b"participant:" + external_id.encode(), hashlib.sha256)
    return base64.urlsafe_b64encode(mac.digest()[:24]).decode()


def withdrawn_marker(external_id: str) -> str:
    """What a deleted participant's ``external_id`` becomes: its hash, so it blocks re-entry."""
    return "sha256:" + hashlib.sha256(external_id.encode()).hexdigest()


@dataclass(frozen=True)
class LinkVisit:
    """Where an open-link visit goes: the participant and the access token of their page."""

    study_id: int
    participant_id: int
    code: str
    token: str
    created: bool


def link_settings(engine: Engine, slug: str) -> tuple[int, RecruitmentConfig]:
    """The study of open link ``slug`` and its recruitment settings; :class:`NotFoundError`
    for an unknown slug or a study whose link is switched off."""
    with transaction(engine) as db:
        study = db.scalar(select(Study).where(Study.open_slug == slug))
        return _open(study)


def _open(study: Study | None) -> tuple[int, RecruitmentConfig]:
    if study is None:
        raise NotFoundError("unknown study link")
    cfg = study_config(study).recruitment
    if not cfg.open_link:
        raise NotFoundError("this study link is closed")
    return study.id, cfg


def enter_by_link(
    engine: Engine,
    slug: str,
    external_id: str | None,
    params: dict[str, str],
    known_token: str | None = None,
) -> LinkVisit:
    """The participant of this visit to open link ``slug``, created on their first visit.

    ``external_id``: the platform's id (None when the study names no id parameter);
    ``params``: the URL parameters to store; ``known_token``: the token a cookie remembered
    (studies without an id parameter). Raises :class:`NotFoundError` (no such open link),
    :class:`WithdrawnError` (this participant withdrew) or :class:`StudyFullError`.
    """
    with transaction(engine) as db:
        study = db.scalar(
            select(Study).where(Study.open_slug == slug).with_for_update(**STUDY_LOCK)
        )
        study_id, cfg = _open(study)
        assert study is not None and study.open_secret is not None
        if external_id is not None:
            token = link_token(study.open_secret, external_id)
            known = db.scalar(
                select(Participant).where(
                    Participant.study_id == study_id,
                    or_(
                        Participant.external_id == external_id,
                        Participant.external_id == withdrawn_marker(external_id),
                    ),
                )
            )
        else:
            token = secrets.token_urlsafe(24)
            known = None
            if known_token:
                known = db.scalar(
                    select(Participant).where(
                        Participant.study_id == study_id,
                        Participant.token_hash == hash_token(known_token),
                    )
                )
                token = known_token if known is not None else token
        if known is not None:
            if known.withdrawn_at is not None:
                raise WithdrawnError("you have withdrawn from this study")
            return LinkVisit(study_id, known.id, known.code, token, created=False)
        if cfg.max_participants is not None:
            n = db.scalar(
                select(func.count()).where(
                    Participant.study_id == study_id,
                    Participant.source == "link",
                    Participant.withdrawn_at.is_(None),
                )
            )
            if int(n or 0) >= cfg.max_participants:
                raise StudyFullError("this study is full")
        creds = insert_participant(
            db,
            study_id,
            token,
            actor="participant",
            source="link",
            external_id=external_id,
            recruitment=dict(params) or None,
        )
        return LinkVisit(study_id, creds.participant_id, creds.code, token, created=True)


# ----------------------------------------------------------------------------- withdrawal
@dataclass(frozen=True)
class Withdrawal:
    """What a withdrawal did (``already``: the participant had withdrawn so; nothing changed)."""

    study_id: int
    participant: str
    mode: WithdrawalMode
    session_id: int | None
    already: bool

    def as_dict(self) -> dict[str, object]:
        """The CLI's JSON."""
        return {
            "study_id": self.study_id,
            "participant": self.participant,
            "mode": self.mode,
            "session_id": self.session_id,
            "already_withdrawn": self.already,
        }


def find_participant(db: Session, study_id: int, who: str) -> Participant:
    """The participant of ``study_id`` with code ``who`` (else with platform id ``who``)."""
    get_study(db, study_id)
    for column in (Participant.code, Participant.external_id):
        p = db.scalar(select(Participant).where(Participant.study_id == study_id, column == who))
        if p is not None:
            return p
    raise NotFoundError(f"study {study_id} has no participant with code (or platform id) {who!r}")


def withdrawal_mode(engine: Engine, study_id: int) -> WithdrawalMode:
    """The study's ``[consent] withdrawal``."""
    with transaction(engine) as db:
        return study_config(get_study(db, study_id)).consent.withdrawal


def withdraw_participant(
    engine: Engine,
    study_id: int,
    who: str,
    mode: WithdrawalMode | None = None,
    actor: str = "admin",
) -> Withdrawal:
    """Withdraw participant ``who`` (code or platform id) of ``study_id``: ``mode`` ``keep``
    or ``delete`` (None: the study's ``[consent] withdrawal``); see the module docstring.

    A live trial in this process should be stopped first (the web layer ends the session
    through :meth:`app.live.LiveManager.end_session`); one running on another server is
    stopped there once it sees the trial aborted. Withdrawing again in the same mode changes
    nothing; ``delete`` after ``keep`` deletes.
    """
    from study.session.flow import Flow

    with transaction(engine) as db:
        p = find_participant(db, study_id, who)
        pid, code = p.id, p.code
        if mode is None:
            mode = study_config(get_study(db, study_id)).consent.withdrawal
        s = db.scalar(select(StudySession).where(StudySession.participant_id == pid))
        sid, state = (s.id, s.state) if s is not None else (None, None)
    if sid is not None and state != DONE:
        try:
            Flow(engine).end_session(sid, WITHDRAWN_REASON, actor=actor)
        except (StateError, NotFoundError):
            pass  # it ended meanwhile, or a withdrawal at the same moment deleted it
    with transaction(engine) as db:
        get_study(db, study_id, lock=True)  # one at a time with the link's cap count
        p = db.get(Participant, pid, populate_existing=True)
        if p is None:
            raise NotFoundError(f"participant {code!r} is gone")
        has_session = db.scalar(select(StudySession.id).where(StudySession.participant_id == pid))
        if p.withdrawn_at is not None and (mode == "keep" or has_session is None):
            return Withdrawal(study_id, code, mode, sid, already=True)
        if mode == "delete":
            db.execute(delete(StudySession).where(StudySession.participant_id == pid))
            if p.external_id is not None and not p.external_id.startswith("sha256:"):
                p.external_id = withdrawn_marker(p.external_id)
            p.recruitment = None
        p.withdrawn_at = p.withdrawn_at or utcnow()
        kind = "participant-deleted" if mode == "delete" else "participant-withdrawn"
        db.add(
            Event(
                study_id=study_id,
                actor=actor,
                kind=kind,
                detail={"participant": code, "mode": mode, "session_id": sid, "source": p.source},
            )
        )
        return Withdrawal(study_id, code, mode, sid, already=False)


def participant_status(engine: Engine, token: str) -> tuple[int, str, bool] | None:
    """``(study_id, code, withdrawn)`` of the participant with access ``token`` (None: none)."""
    if not token or len(token) > 128:
        return None
    with transaction(engine) as db:
        p = db.scalar(select(Participant).where(Participant.token_hash == hash_token(token)))
        if p is None:
            return None
        return p.study_id, p.code, p.withdrawn_at is not None
