"""A running merge job has an owner and a lease: only the claimant writes it, and a job
whose owner stopped renewing the lease is retaken by whichever replica sees it first.

Jobs left `running` by a server of an older revision have no lease: they count as expired.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("merge_jobs") as batch:
        batch.add_column(sa.Column("owner", sa.String(length=64), nullable=True))
        batch.add_column(sa.Column("lease_expires_at", sa.DateTime(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("merge_jobs") as batch:
        batch.drop_column("lease_expires_at")
        batch.drop_column("owner")
