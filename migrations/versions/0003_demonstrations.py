"""Demonstrations, training jobs and the checkpoint registry: ``demo_set``, ``demonstrator``,
``demo_episode``, ``demo_frames``, ``policy_checkpoint``, ``training_job`` (see
:mod:`study.models`). Nothing existing changes.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-25
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "demo_set",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=120), nullable=False),
        sa.Column("task", sa.String(length=40), nullable=False),
        sa.Column("source", sa.String(length=20), nullable=False),
        sa.Column("episodes_per_goal", sa.Integer(), nullable=False),
        sa.Column("time_limit_s", sa.Float(), nullable=False),
        sa.Column("noise", sa.Float(), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("next_seed", sa.Integer(), nullable=False),
        sa.Column("meta", sa.JSON(), nullable=False),
        sa.Column("code_version", sa.String(length=80), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.CheckConstraint(
            "source IN ('browser', 'expert', 'import')", name=op.f("ck_demo_set_source")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_demo_set")),
        sa.UniqueConstraint("name", name=op.f("uq_demo_set_name")),
    )
    op.create_table(
        "demonstrator",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("set_id", sa.Integer(), nullable=False),
        sa.Column("code", sa.String(length=40), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["set_id"],
            ["demo_set.id"],
            name=op.f("fk_demonstrator_set_id_demo_set"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_demonstrator")),
        sa.UniqueConstraint("set_id", "code", name=op.f("uq_demonstrator_set_id_code")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_demonstrator_token_hash")),
    )
    op.create_index(op.f("ix_demonstrator_set_id"), "demonstrator", ["set_id"], unique=False)
    op.create_table(
        "demo_episode",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("set_id", sa.Integer(), nullable=False),
        sa.Column("demonstrator_id", sa.Integer(), nullable=True),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("goal", sa.String(length=40), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("outcome", sa.String(length=20), nullable=True),
        sa.Column("time_s", sa.Float(), nullable=True),
        sa.Column("n_frames", sa.Integer(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("ended_at", sa.DateTime(), nullable=False),
        sa.CheckConstraint("status IN ('kept', 'discarded')", name=op.f("ck_demo_episode_status")),
        sa.ForeignKeyConstraint(
            ["demonstrator_id"],
            ["demonstrator.id"],
            name=op.f("fk_demo_episode_demonstrator_id_demonstrator"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["set_id"],
            ["demo_set.id"],
            name=op.f("fk_demo_episode_set_id_demo_set"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_demo_episode")),
        sa.UniqueConstraint("set_id", "index", name=op.f("uq_demo_episode_set_id_index")),
    )
    op.create_index(op.f("ix_demo_episode_set_id"), "demo_episode", ["set_id"], unique=False)
    op.create_table(
        "demo_frames",
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("encoding", sa.String(length=20), nullable=False),
        sa.Column("n_frames", sa.Integer(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["episode_id"],
            ["demo_episode.id"],
            name=op.f("fk_demo_frames_episode_id_demo_episode"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("episode_id", name=op.f("pk_demo_frames")),
    )
    op.create_table(
        "policy_checkpoint",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=120), nullable=False),
        sa.Column("task", sa.String(length=40), nullable=False),
        sa.Column("kind", sa.String(length=20), nullable=False),
        sa.Column("path", sa.Text(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("source", sa.String(length=20), nullable=False),
        sa.Column("dataset", sa.Text(), nullable=True),
        sa.Column("dataset_sha256", sa.String(length=64), nullable=True),
        sa.Column("recipe", sa.JSON(), nullable=False),
        sa.Column("final_loss", sa.Float(), nullable=True),
        sa.Column("code_version", sa.String(length=80), nullable=True),
        sa.Column("libraries", sa.JSON(), nullable=False),
        sa.Column("evaluation_status", sa.String(length=20), nullable=False),
        sa.Column("evaluation", sa.JSON(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.CheckConstraint(
            "evaluation_status IN ('pending', 'running', 'done', 'failed', 'skipped')",
            name=op.f("ck_policy_checkpoint_evaluation_status"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_policy_checkpoint")),
        sa.UniqueConstraint("name", name=op.f("uq_policy_checkpoint_name")),
    )
    op.create_index(
        op.f("ix_policy_checkpoint_sha256"), "policy_checkpoint", ["sha256"], unique=False
    )
    op.create_table(
        "training_job",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=20), nullable=False),
        sa.Column("task", sa.String(length=40), nullable=False),
        sa.Column("set_id", sa.Integer(), nullable=True),
        sa.Column("dataset", sa.Text(), nullable=False),
        sa.Column("recipe", sa.JSON(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("step", sa.Integer(), nullable=False),
        sa.Column("total_steps", sa.Integer(), nullable=False),
        sa.Column("loss_log", sa.JSON(), nullable=False),
        sa.Column("paused_s", sa.Float(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("state_path", sa.Text(), nullable=True),
        sa.Column("checkpoint_id", sa.Integer(), nullable=True),
        sa.Column("runner", sa.String(length=120), nullable=True),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.Column("ended_at", sa.DateTime(), nullable=True),
        sa.CheckConstraint(
            "status IN ('queued', 'running', 'completed', 'failed', 'cancelled')",
            name=op.f("ck_training_job_status"),
        ),
        sa.CheckConstraint("kind IN ('train', 'evaluate')", name=op.f("ck_training_job_kind")),
        sa.ForeignKeyConstraint(
            ["checkpoint_id"],
            ["policy_checkpoint.id"],
            name=op.f("fk_training_job_checkpoint_id_policy_checkpoint"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["set_id"],
            ["demo_set.id"],
            name=op.f("fk_training_job_set_id_demo_set"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_training_job")),
    )


def downgrade() -> None:
    op.drop_table("training_job")
    op.drop_index(op.f("ix_policy_checkpoint_sha256"), table_name="policy_checkpoint")
    op.drop_table("policy_checkpoint")
    op.drop_table("demo_frames")
    op.drop_index(op.f("ix_demo_episode_set_id"), table_name="demo_episode")
    op.drop_table("demo_episode")
    op.drop_index(op.f("ix_demonstrator_set_id"), table_name="demonstrator")
    op.drop_table("demonstrator")
    op.drop_table("demo_set")
