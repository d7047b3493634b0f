"""Studies stored before the ``[view]`` section existed keep the view their sessions had: no depth
cue and one pose per control frame (``depth_cues = false``, ``update_hz = 10``). Without this
their stored config, read with today's defaults, would turn the cue on (and the view's rate up)
for the sessions that start after the upgrade — the cue changes the task, so a study's sessions
must all see the same. Studies that have a ``[view]`` are not touched; nothing else changes.

Downgrading leaves the configs as they are, like those of the studies stored with a ``[view]``.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-25
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

BEFORE_VIEW = {"depth_cues": False, "update_hz": 10.0}
"""The view of a study stored before ``[view]``: what its sessions were shown."""

_study = sa.table("study", sa.column("id", sa.Integer()), sa.column("config", sa.JSON()))


def upgrade() -> None:
    conn = op.get_bind()
    for study_id, config in conn.execute(sa.select(_study.c.id, _study.c.config)).all():
        if isinstance(config, dict) and "view" not in config:
            new = {**config, "view": dict(BEFORE_VIEW)}
            conn.execute(sa.update(_study).where(_study.c.id == study_id).values(config=new))


def downgrade() -> None:
    pass
