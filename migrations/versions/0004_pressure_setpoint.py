"""Samples store the operator's commanded pad pressure: samples.pressure_setpoint_psi.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15

The column is nullable: samples stored before it existed never recorded the setpoint, and NULL
says "not recorded" where any number would be made up.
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
    with op.batch_alter_table("samples") as batch:
        batch.add_column(sa.Column("pressure_setpoint_psi", sa.Double(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("samples") as batch:
        batch.drop_column("pressure_setpoint_psi")
