"""Ownership and token lifecycle: datasets and merge jobs have an owner, tokens an expiry.

Rows that exist before this revision keep working: their `owner_id` stays NULL, which
means "no user owns it" (only admins read or cancel it), and existing tokens never
expire. `tokens.role` widens to hold `contributor`.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OWNED_TABLES = ("datasets", "merge_jobs")


def upgrade() -> None:
    with op.batch_alter_table("tokens") as batch:
        batch.alter_column("role", existing_type=sa.String(length=8), type_=sa.String(length=16))
        batch.add_column(sa.Column("expires_at", sa.DateTime(), nullable=True))
    for table in OWNED_TABLES:
        with op.batch_alter_table(table) as batch:
            batch.add_column(sa.Column("owner_id", sa.String(length=32), nullable=True))
            batch.create_index(f"ix_{table}_owner_id", ["owner_id"])


def downgrade() -> None:
    for table in OWNED_TABLES:
        with op.batch_alter_table(table) as batch:
            batch.drop_index(f"ix_{table}_owner_id")
            batch.drop_column("owner_id")
    # A contributor token would not fit the old column: it becomes a plain user token.
    op.execute("UPDATE tokens SET role = 'user' WHERE role = 'contributor'")
    with op.batch_alter_table("tokens") as batch:
        batch.drop_column("expires_at")
        batch.alter_column("role", existing_type=sa.String(length=16), type_=sa.String(length=8))
