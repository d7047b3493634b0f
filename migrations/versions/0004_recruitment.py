"""Recruitment and withdrawal: a study's open link (``study.open_slug``, ``study.open_secret``)
and, per participant, where they came from (``source``: admin / link / bot), the platform's id
(``external_id``, unique per study), the URL parameters stored (``recruitment``) and when they
withdrew (``withdrawn_at``). Existing participants become ``admin`` (or ``bot``) ones.

Downgrading refuses while a withdrawn participant's session is still stored (withdrawn with
``[consent] withdrawal = "keep"``): the older schema cannot mark it, so its data would be back in
every export and analysis. ``disco participant delete`` deletes it first.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-25
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from alembic.util import CommandError

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("study") as batch:
        batch.add_column(sa.Column("open_slug", sa.String(length=40), nullable=True))
        batch.add_column(sa.Column("open_secret", sa.String(length=64), nullable=True))
        batch.create_unique_constraint(op.f("uq_study_open_slug"), ["open_slug"])
    with op.batch_alter_table("participant") as batch:
        batch.add_column(
            sa.Column("source", sa.String(length=20), server_default="admin", nullable=False)
        )
        batch.add_column(sa.Column("external_id", sa.String(length=200), nullable=True))
        batch.add_column(sa.Column("recruitment", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("withdrawn_at", sa.DateTime(), nullable=True))
        batch.create_unique_constraint(
            op.f("uq_participant_study_id_external_id"), ["study_id", "external_id"]
        )
        batch.create_check_constraint(
            op.f("ck_participant_source"), "source IN ('admin', 'link', 'bot')"
        )
    op.execute("UPDATE participant SET source = 'bot' WHERE is_bot")


def downgrade() -> None:
    kept = op.get_bind().execute(
        sa.text(
            "SELECT p.study_id, p.code FROM participant p JOIN study_session s "
            "ON s.participant_id = p.id WHERE p.withdrawn_at IS NOT NULL ORDER BY p.id"
        )
    )
    rows = [f"study {study_id} {code}" for study_id, code in kept]
    if rows:
        raise CommandError(
            f"{len(rows)} withdrawn participant(s) still have their data ({', '.join(rows[:5])}"
            f"{', ...' if len(rows) > 5 else ''}), which the schema before 0004 would put back "
            "into exports and analyses; delete it first: disco participant delete --study ID CODE"
        )
    with op.batch_alter_table("participant") as batch:
        batch.drop_constraint(op.f("ck_participant_source"), type_="check")
        batch.drop_constraint(op.f("uq_participant_study_id_external_id"), type_="unique")
        batch.drop_column("withdrawn_at")
        batch.drop_column("recruitment")
        batch.drop_column("external_id")
        batch.drop_column("source")
    with op.batch_alter_table("study") as batch:
        batch.drop_constraint(op.f("uq_study_open_slug"), type_="unique")
        batch.drop_column("open_secret")
        batch.drop_column("open_slug")
