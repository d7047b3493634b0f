"""Runner leases: one row per process that runs trials (a server or a bot run), renewed while
it lives, so any other process can tell a dead runner's ``running`` trials and recover them;
an index on ``trial.status`` for that look-up (see :mod:`study.session.owners`).

Trials started before this revision keep their ``host:pid`` runner; recovery still reads it.

Revision ID: 0002
Revises: 0001
Create Date: 2027-01-05
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "runner_lease",
        sa.Column("id", sa.String(length=40), nullable=False),
        sa.Column("kind", sa.String(length=20), nullable=False),
        sa.Column("host", sa.String(length=255), nullable=False),
        sa.Column("machine", sa.String(length=120), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=False),
        sa.Column("pid_start", sa.BigInteger(), nullable=True),
        sa.Column("started_at", sa.DateTime(), nullable=False),
        sa.Column("renewed_at", sa.DateTime(), nullable=False),
        sa.Column("expires_at", sa.DateTime(), nullable=False),
        sa.Column("stopped_at", sa.DateTime(), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_runner_lease")),
    )
    op.create_index("ix_trial_status", "trial", ["status"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_trial_status", table_name="trial")
    op.drop_table("runner_lease")
