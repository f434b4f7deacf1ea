"""Provenance of studies and runs: what code, protocol and operator model produced them.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14

Both columns are nullable JSON: studies and runs recorded before this revision have no
provenance, and a run gets its own only when it starts.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        batch.add_column(sa.Column("provenance", sa.JSON(), nullable=True))
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("provenance", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("provenance")
    with op.batch_alter_table("studies") as batch:
        batch.drop_column("provenance")
