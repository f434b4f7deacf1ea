"""Stations and storage faults: runs.station, data completeness, loop timing, run_gaps.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14

Existing runs get station "" (from before stations); the first station that starts adopts them.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(
            sa.Column("station", sa.String(length=64), server_default="", nullable=False)
        )
        batch.add_column(
            sa.Column("data_complete", sa.Boolean(), server_default=sa.true(), nullable=False)
        )
        batch.add_column(sa.Column("loop_overruns", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("loop_dt_max_s", sa.Double(), nullable=True))
        batch.create_index(batch.f("ix_runs_station"), ["station"], unique=False)
    with op.batch_alter_table("samples") as batch:
        batch.add_column(sa.Column("started_unix_s", sa.Double(), nullable=True))
    op.create_table(
        "run_gaps",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("first_tick", sa.Integer(), nullable=True),
        sa.Column("last_tick", sa.Integer(), nullable=True),
        sa.Column("started_unix_s", sa.Double(), nullable=True),
        sa.Column("ended_unix_s", sa.Double(), nullable=True),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["run_id"], ["runs.id"], name=op.f("fk_run_gaps_run_id_runs"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_run_gaps")),
    )
    op.create_index(op.f("ix_run_gaps_run_id"), "run_gaps", ["run_id"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_run_gaps_run_id"), table_name="run_gaps")
    op.drop_table("run_gaps")
    with op.batch_alter_table("samples") as batch:
        batch.drop_column("started_unix_s")
    with op.batch_alter_table("runs") as batch:
        batch.drop_index(batch.f("ix_runs_station"))
        batch.drop_column("loop_dt_max_s")
        batch.drop_column("loop_overruns")
        batch.drop_column("data_complete")
        batch.drop_column("station")
