"""The pre-study check and per-trial network quality: the session step ``check`` (the state
CHECK constraint), ``study_session.check_result`` (every attempt of the check) and four
``trial`` columns (input round trip p50 / p95, input messages per second, late input frames).
Existing rows get nulls.

Downgrading moves sessions at the check on to the instructions (the step every study has).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-25
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

_OLD_STATES = ("consent", "demographics", "practice", "instructions", "trial", "questionnaire")
_OLD_STATES += ("done",)
_NEW_STATES = ("consent", "demographics", "check", "practice", "instructions", "trial")
_NEW_STATES += ("questionnaire", "done")
_TRIAL_COLUMNS = (
    ("input_rtt_p50_ms", sa.Float()),
    ("input_rtt_p95_ms", sa.Float()),
    ("input_msgs_per_s", sa.Float()),
    ("input_late_frames", sa.Integer()),
)


def _states(states: tuple[str, ...]) -> str:
    return "state IN (" + ", ".join(f"'{s}'" for s in states) + ")"


def upgrade() -> None:
    with op.batch_alter_table("study_session") as batch:
        batch.add_column(sa.Column("check_result", sa.JSON(), nullable=True))
        batch.drop_constraint(op.f("ck_study_session_state"), type_="check")
        batch.create_check_constraint(op.f("ck_study_session_state"), _states(_NEW_STATES))
    with op.batch_alter_table("trial") as batch:
        for name, kind in _TRIAL_COLUMNS:
            batch.add_column(sa.Column(name, kind, nullable=True))


def downgrade() -> None:
    op.execute("UPDATE study_session SET state = 'instructions' WHERE state = 'check'")
    with op.batch_alter_table("trial") as batch:
        for name, _ in reversed(_TRIAL_COLUMNS):
            batch.drop_column(name)
    with op.batch_alter_table("study_session") as batch:
        batch.drop_constraint(op.f("ck_study_session_state"), type_="check")
        batch.create_check_constraint(op.f("ck_study_session_state"), _states(_OLD_STATES))
        batch.drop_column("check_result")
