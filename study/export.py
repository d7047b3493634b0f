"""Exports: the long table (one row per trial), the trajectory frames, and the participants.

The long table starts with exactly :data:`LONG_COLUMNS` (the contract the analysis reads) and
continues with more columns (ids, flags, seeds, timestamps). Rows are the *run* trials —
``completed`` and ``aborted`` — of main trials; pending trials of an ended session and practice
trials are left out (practice with ``include_practice``). Pilot and bot sessions are left out
unless ``include_pilot``; a participant who withdrew is in no table, ever. ``trial_index`` is
the trial's position in its session (0-based, in the order run; re-runs included); ``round``
its round (its block, in the blocked scheme); questionnaire columns are empty where the item
was not asked. ``success`` / ``wrong`` are empty for aborted trials.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from sqlalchemy import Engine, select

from analysis.columns import LONG_TABLE_COLUMNS
from analysis.csvsafe import safe_frame
from study.db import transaction
from study.errors import StudyError
from study.models import (
    Condition,
    DemographicAnswer,
    Participant,
    Response,
    StudySession,
    Trajectory,
    Trial,
)
from study.questionnaires import ITEM_KEYS
from study.store import get_study, study_config
from study.trajectory import Frames

# The long-table contract is defined once, beside the analysis that reads it (stdlib only).
LONG_COLUMNS: tuple[str, ...] = LONG_TABLE_COLUMNS
EXTRA_COLUMNS: tuple[str, ...] = (
    "is_bot",
    "synthetic",
    "is_practice",
    "session_id",
    "trial_id",
    "planned_index",
    "attempt",
    "retry_of",
    "repetition",
    "seed",
    "abort_reason",
    "reached_goal",
    "n_frames",
    "stutters",
    "order_scheme",
    "participant_index",
    "started_at",
    "ended_at",
    "answered_at",
)
ExportFormat = Literal["csv", "parquet"]
FORMATS: tuple[str, ...] = ("csv", "parquet")

assert set(ITEM_KEYS) <= set(LONG_COLUMNS)


def _trial_rows(
    engine: Engine, study_id: int, include_pilot: bool, include_practice: bool
) -> tuple[Any, list[Any]]:
    with transaction(engine) as db:
        study = get_study(db, study_id)
        q = (
            select(Trial, StudySession, Participant, Condition)
            .join(StudySession, StudySession.id == Trial.session_id)
            .join(Participant, Participant.id == StudySession.participant_id)
            .join(Condition, Condition.id == Trial.condition_id)
            .where(StudySession.study_id == study_id, Trial.status.in_(("completed", "aborted")))
            .order_by(StudySession.id, Trial.is_practice.desc(), Trial.position, Trial.id)
        )
        q = q.where(Participant.withdrawn_at.is_(None))  # withdrawn: in no export, ever
        if not include_pilot:
            q = q.where(Participant.is_pilot.is_(False), Participant.is_bot.is_(False))
        if not include_practice:
            q = q.where(Trial.is_practice.is_(False))
        return study, list(db.execute(q).all())


def long_table(
    engine: Engine, study_id: int, include_pilot: bool = False, include_practice: bool = False
) -> pd.DataFrame:
    """One row per run trial (see the module docstring)."""
    study, rows = _trial_rows(engine, study_id, include_pilot, include_practice)
    cfg = study_config(study)
    answers: dict[int, dict[str, Any]] = {}
    with transaction(engine) as db:
        ids = [t.id for t, *_ in rows]
        for chunk in range(0, len(ids), 500):
            for r in db.scalars(
                select(Response).where(Response.trial_id.in_(ids[chunk : chunk + 500]))
            ):
                entry = answers.setdefault(r.trial_id, {"synthetic": False})
                entry[r.item] = r.value
                entry["synthetic"] = entry["synthetic"] or r.synthetic
    records = []
    for t, s, p, c in rows:
        a = answers.get(t.id, {})
        done = t.status == "completed"
        records.append(
            {
                "study_id": study.id,
                "participant": p.code,
                "is_pilot": bool(p.is_pilot),
                "task": t.task,
                "condition": c.label,
                "copilot": c.copilot,
                "gamma": c.gamma,
                "rho": c.rho,
                "beta": c.beta,
                "seeding": c.seeding,
                "round": t.round,
                "trial_index": t.position,
                "goal": t.goal,
                "status": t.status,
                "outcome": t.outcome,
                "success": (t.outcome == "success") if done else None,
                "wrong": (t.outcome == "wrong") if done else None,
                "time_s": t.time_s,
                "collisions": t.collisions,
                "correct_drawer": t.correct_drawer,
                "correct_object": t.correct_object,
                **{key: a.get(key) for key in ITEM_KEYS},
                "is_bot": bool(p.is_bot),
                "synthetic": bool(a.get("synthetic", False)) or bool(p.is_bot),
                "is_practice": bool(t.is_practice),
                "session_id": s.id,
                "trial_id": t.id,
                "planned_index": t.planned_index,
                "attempt": t.attempt,
                "retry_of": t.retry_of_id,
                "repetition": t.repetition,
                "seed": t.seed,
                "abort_reason": t.abort_reason,
                "reached_goal": t.reached_goal,
                "n_frames": t.n_frames,
                "stutters": t.stutters,
                "order_scheme": cfg.order_scheme,
                "participant_index": s.participant_index,
                "started_at": _iso(t.started_at),
                "ended_at": _iso(t.ended_at),
                "answered_at": _iso(t.answered_at),
            }
        )
    frame = pd.DataFrame.from_records(records, columns=[*LONG_COLUMNS, *EXTRA_COLUMNS])
    return _typed(frame)


def _iso(value: Any) -> str | None:
    return None if value is None else value.isoformat()


def _typed(frame: pd.DataFrame) -> pd.DataFrame:
    ints = ("study_id", "round", "trial_index", "collisions", *ITEM_KEYS, "session_id")
    ints += ("trial_id", "planned_index", "attempt", "retry_of", "repetition", "seed")
    ints += ("n_frames", "stutters", "participant_index")
    bools = ("is_pilot", "success", "wrong", "correct_drawer", "correct_object", "is_bot")
    bools += ("synthetic", "is_practice")
    out = frame.copy()
    for col in ints:
        if col in out:
            out[col] = pd.array(out[col].astype(object).where(out[col].notna(), None), "Int64")
    for col in bools:
        if col in out:
            out[col] = pd.array(out[col].astype(object).where(out[col].notna(), None), "boolean")
    for col in ("gamma", "rho", "beta", "time_s"):
        out[col] = pd.to_numeric(out[col], errors="coerce").astype("Float64")
    return out


def trajectory_table(
    engine: Engine, study_id: int, include_pilot: bool = False, include_practice: bool = False
) -> pd.DataFrame:
    """One row per frame of every stored trajectory (columns per action / observation field)."""
    study, rows = _trial_rows(engine, study_id, include_pilot, include_practice)
    facts = study.task_facts
    act = list(facts["action_fields"])
    obs = list(facts["obs_fields"])
    parts = []
    with transaction(engine) as db:
        for t, _s, p, c in rows:
            traj = db.get(Trajectory, t.id)
            if traj is None:
                continue
            f = Frames.decode(traj.data, traj.encoding)
            cols: dict[str, Any] = {
                "study_id": study.id,
                "participant": p.code,
                "is_pilot": bool(p.is_pilot),
                "is_bot": bool(p.is_bot),
                "trial_id": t.id,
                "trial_index": t.position,
                "is_practice": bool(t.is_practice),
                "condition": c.label,
                "goal": t.goal,
                "status": t.status,
                "frame": np.arange(f.n),
                "t": f.t,
                "input_seq": f.input_seq,
                "input_t": f.input_t,
                "keys": f.keys,
            }
            for prefix, arr in (
                ("raw", f.raw),
                ("corrupted", f.corrupted),
                ("executed", f.executed),
            ):
                for j, name in enumerate(act):
                    cols[f"{prefix}_{name}"] = arr[:, j] if f.n else np.zeros(0)
            for j, name in enumerate(obs):
                cols[f"obs_{name}"] = f.obs[:, j] if f.n else np.zeros(0)
            cols["latency_ms"] = f.latency_ms
            cols["stutter"] = f.stutter
            parts.append(pd.DataFrame(cols))
    if not parts:
        header = ["study_id", "participant", "is_pilot", "is_bot", "trial_id", "trial_index"]
        header += ["is_practice", "condition", "goal", "status", "frame", "t", "input_seq"]
        header += ["input_t", "keys"]
        header += [f"{p}_{n}" for p in ("raw", "corrupted", "executed") for n in act]
        header += [f"obs_{n}" for n in obs] + ["latency_ms", "stutter"]
        return pd.DataFrame(columns=header)
    return pd.concat(parts, ignore_index=True)


def participant_table(engine: Engine, study_id: int, include_pilot: bool = False) -> pd.DataFrame:
    """One row per participant with a session: flags, progress, and the demographics answers."""
    with transaction(engine) as db:
        study = get_study(db, study_id)
        form = [f.name for f in study_config(study).demographics]
        q = (
            select(Participant, StudySession)
            .join(StudySession, StudySession.participant_id == Participant.id, isouter=True)
            .where(Participant.study_id == study_id, Participant.withdrawn_at.is_(None))
            .order_by(Participant.id)
        )
        if not include_pilot:
            q = q.where(Participant.is_pilot.is_(False), Participant.is_bot.is_(False))
        records = []
        for p, s in db.execute(q).all():
            row: dict[str, Any] = {
                "study_id": study.id,
                "participant": p.code,
                "is_pilot": bool(p.is_pilot),
                "is_bot": bool(p.is_bot),
                "session_id": s.id if s else None,
                "state": s.state if s else None,
                "ended_early": bool(s.ended_early) if s else None,
                "end_reason": s.end_reason if s else None,
                "participant_index": s.participant_index if s else None,
                "order_seed": s.order_seed if s else None,
                "consent_version": s.consent_version if s else None,
                "consented_at": _iso(s.consented_at) if s else None,
                "created_at": _iso(p.created_at),
                "completed_at": _iso(s.completed_at) if s else None,
                "practice_s": s.practice_s if s else None,
            }
            counts = {"completed": 0, "aborted": 0}
            demo: dict[str, Any] = {}
            synthetic = False
            if s is not None:
                for status in db.scalars(
                    select(Trial.status).where(
                        Trial.session_id == s.id, Trial.is_practice.is_(False)
                    )
                ):
                    if status in counts:
                        counts[status] += 1
                for d in db.scalars(
                    select(DemographicAnswer).where(DemographicAnswer.session_id == s.id)
                ):
                    demo[d.item] = d.value
                    synthetic = synthetic or d.synthetic
            row["trials_completed"] = counts["completed"]
            row["trials_aborted"] = counts["aborted"]
            row["synthetic"] = synthetic or bool(p.is_bot)
            row["source"] = p.source
            row["external_id"] = p.external_id
            row["recruitment"] = (
                json.dumps(p.recruitment, sort_keys=True) if p.recruitment else None
            )
            for name in form:
                row[name] = demo.get(name)
            records.append(row)
    return pd.DataFrame.from_records(
        records,
        columns=[
            "study_id",
            "participant",
            "is_pilot",
            "is_bot",
            "session_id",
            "state",
            "ended_early",
            "end_reason",
            "participant_index",
            "order_seed",
            "consent_version",
            "consented_at",
            "created_at",
            "completed_at",
            "practice_s",
            "trials_completed",
            "trials_aborted",
            "synthetic",
            "source",
            "external_id",
            "recruitment",
            *form,
        ],
    )


def write_table(frame: pd.DataFrame, path: str | Path, fmt: str) -> Path:
    """Write ``frame`` as ``csv`` or ``parquet`` to ``path`` (atomically: temp file + rename)."""
    if fmt not in FORMATS:
        raise StudyError(f"format: unknown export format {fmt!r}; expected one of {list(FORMATS)}")
    out = Path(path)
    if out.is_dir():
        raise StudyError(f"out: {out} is a directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        if fmt == "csv":
            safe_frame(frame).to_csv(tmp, index=False)  # free text: no formula runs
        else:
            try:
                import pyarrow  # noqa: F401
            except ImportError:
                raise StudyError("parquet export needs pyarrow (pip install pyarrow)") from None
            frame.to_parquet(tmp, index=False)
        tmp.replace(out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def export(
    engine: Engine,
    study_id: int,
    fmt: str,
    out: str | Path,
    what: Literal["trials", "trajectories", "participants"] = "trials",
    include_pilot: bool = False,
    include_practice: bool = False,
) -> dict[str, Any]:
    """Build one of the three tables and write it; returns ``{"path", "rows", "table"}``."""
    if fmt not in FORMATS:
        raise StudyError(f"format: unknown export format {fmt!r}; expected one of {list(FORMATS)}")
    if what == "trials":
        frame = long_table(engine, study_id, include_pilot, include_practice)
    elif what == "trajectories":
        frame = trajectory_table(engine, study_id, include_pilot, include_practice)
    elif what == "participants":
        frame = participant_table(engine, study_id, include_pilot)
    else:
        raise StudyError(f"unknown table {what!r}")
    path = write_table(frame, out, fmt)
    return {"path": str(path), "rows": int(len(frame)), "table": what}


def database_loader(database_url: str, study_id: int | None = None) -> pd.DataFrame:
    """The long table for ``analysis.load.register_database_loader``: every study (or one),
    pilot and bot trials *included* so the analysis can count what it leaves out."""
    from study.db import open_database
    from study.models import Study

    engine = open_database(database_url, upgrade_schema=False)
    try:
        if study_id is None:
            with transaction(engine) as db:
                ids = list(db.scalars(select(Study.id).order_by(Study.id)))
        else:
            ids = [study_id]
        frames = [long_table(engine, i, include_pilot=True) for i in ids]
    finally:
        engine.dispose()
    if not frames:
        return long_table_empty()
    return pd.concat(frames, ignore_index=True)


def long_table_empty() -> pd.DataFrame:
    """A long table with the right columns and no rows."""
    return pd.DataFrame(columns=[*LONG_COLUMNS, *EXTRA_COLUMNS])
