"""Initial schema: checkpoints, datasets, merge jobs, merged models, API tokens.

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Columns are spelled out here rather than imported from the ORM, so this revision stays
# what it was when later revisions change the models.
ID = sa.String(length=32)
SHA256 = sa.String(length=64)


def upgrade() -> None:
    op.create_table(
        "checkpoints",
        sa.Column("id", ID, primary_key=True),
        sa.Column("sha256", SHA256, nullable=False, unique=True),
        sa.Column("architecture", sa.String(length=64), nullable=False, index=True),
        sa.Column("component", sa.String(length=64), nullable=False),
        sa.Column("domain", sa.String(length=128), nullable=False, index=True),
        sa.Column("selection", sa.String(length=16), nullable=False, index=True),
        sa.Column("epoch", sa.Integer(), nullable=True),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("theta0_sha256", SHA256, nullable=False, index=True),
        sa.Column("size", sa.BigInteger(), nullable=False),
        sa.Column("blob_key", sa.String(length=128), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False, index=True),
    )
    op.create_table(
        "datasets",
        sa.Column("id", ID, primary_key=True),
        sa.Column("name", sa.String(length=128), nullable=False),
        sa.Column("fps", sa.Float(), nullable=False),
        sa.Column("sha256", SHA256, nullable=False, index=True),
        sa.Column("splits", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
    )
    op.create_table(
        "merge_jobs",
        sa.Column("id", ID, primary_key=True),
        sa.Column("status", sa.String(length=16), nullable=False, index=True),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("progress", sa.Float(), nullable=False),
        sa.Column("current_loss", sa.Float(), nullable=True),
        sa.Column("model_id", ID, nullable=True),
        sa.Column("metrics", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("log", sa.Text(), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False, index=True),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("finished_at", sa.DateTime(), nullable=True),
        sa.Column("heartbeat_at", sa.DateTime(), nullable=True),
    )
    op.create_table(
        "models",
        sa.Column("id", ID, primary_key=True),
        sa.Column(
            "checkpoint_id",
            ID,
            sa.ForeignKey("checkpoints.id", ondelete="RESTRICT"),
            nullable=False,
            index=True,
        ),
        sa.Column("job_id", ID, sa.ForeignKey("merge_jobs.id", ondelete="SET NULL"), nullable=True),
        sa.Column("lineage", sa.JSON(), nullable=False),
        sa.Column("weights", sa.JSON(), nullable=True),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
    )
    op.create_table(
        "tokens",
        sa.Column("id", ID, primary_key=True),
        sa.Column("name", sa.String(length=128), nullable=False),
        sa.Column("role", sa.String(length=8), nullable=False),
        sa.Column("secret_sha256", SHA256, nullable=False, unique=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("revoked", sa.Boolean(), nullable=False),
    )


def downgrade() -> None:
    for table in ("tokens", "models", "merge_jobs", "datasets", "checkpoints"):
        op.drop_table(table)
