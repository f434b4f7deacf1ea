"""Initial schema: studies, participants, runs, trials, samples, events.

Revision ID: 0001
Revises:
Create Date: 2026-12-12

Timestamps are plain ``DateTime(timezone=True)`` here; ``server.db.models.UTCDateTime`` only adds
Python-side conversion, so migrations do not import the models (they must stay frozen in time).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "studies",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("protocol", sa.String(length=64), nullable=False),
        sa.Column("protocol_spec", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_studies")),
    )
    op.create_table(
        "participants",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("code", sa.String(length=64), nullable=False),
        sa.Column("condition_order", sa.JSON(), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["study_id"],
            ["studies.id"],
            name=op.f("fk_participants_study_id_studies"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_participants")),
        sa.UniqueConstraint("study_id", "code", name=op.f("uq_participants_study_id_code")),
    )
    op.create_table(
        "runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("condition", sa.String(length=16), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("layout", sa.JSON(), nullable=False),
        sa.Column("operator_token_hash", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("success", sa.Double(), nullable=True),
        sa.Column("grasp_time_s", sa.Double(), nullable=True),
        sa.Column("grasp_distance_m", sa.Double(), nullable=True),
        sa.Column("input_time_s", sa.Double(), nullable=True),
        sa.Column("n_objects", sa.Integer(), nullable=False),
        sa.Column("next_object_index", sa.Integer(), nullable=False),
        sa.Column("simulated", sa.Boolean(), nullable=False),
        sa.CheckConstraint("condition IN ('human', 'shared')", name=op.f("ck_runs_condition")),
        sa.CheckConstraint(
            "status IN ('ready', 'running', 'finished', 'interrupted', 'aborted')",
            name=op.f("ck_runs_status"),
        ),
        sa.ForeignKeyConstraint(
            ["participant_id"],
            ["participants.id"],
            name=op.f("fk_runs_participant_id_participants"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_runs")),
        sa.UniqueConstraint("operator_token_hash", name=op.f("uq_runs_operator_token_hash")),
    )
    op.create_index(op.f("ix_runs_participant_id"), "runs", ["participant_id"], unique=False)
    op.create_table(
        "events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=True),
        sa.Column("t_s", sa.Double(), nullable=True),
        sa.Column("kind", sa.String(length=32), nullable=False),
        sa.Column("data", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["run_id"], ["runs.id"], name=op.f("fk_events_run_id_runs"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_events")),
    )
    op.create_index(op.f("ix_events_run_id"), "events", ["run_id"], unique=False)
    op.create_table(
        "samples",
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("tick", sa.Integer(), autoincrement=False, nullable=False),
        sa.Column("t_s", sa.Double(), nullable=False),
        sa.Column("ee_x_m", sa.Double(), nullable=False),
        sa.Column("ee_y_m", sa.Double(), nullable=False),
        sa.Column("ee_z_m", sa.Double(), nullable=False),
        sa.Column("force_n", sa.Double(), nullable=False),
        sa.Column("pressure_psi", sa.Double(), nullable=False),
        sa.Column("gripper_width_m", sa.Double(), nullable=False),
        sa.Column("alpha", sa.Double(), nullable=False),
        sa.Column("input_active", sa.Boolean(), nullable=False),
        sa.Column("over_table", sa.Boolean(), nullable=False),
        sa.Column("loop_dt_s", sa.Double(), nullable=False),
        sa.Column("trial_index", sa.Integer(), nullable=True),
        sa.Column("q_rad", sa.LargeBinary(), nullable=False),
        sa.Column("a_h", sa.LargeBinary(), nullable=False),
        sa.Column("a_r", sa.LargeBinary(), nullable=False),
        sa.Column("a", sa.LargeBinary(), nullable=False),
        sa.Column("belief", sa.LargeBinary(), nullable=False),
        sa.Column("belief_n", sa.SmallInteger(), nullable=False),
        sa.Column("belief_g", sa.SmallInteger(), nullable=False),
        sa.Column("axes", sa.LargeBinary(), nullable=False),
        sa.Column("buttons", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["run_id"], ["runs.id"], name=op.f("fk_samples_run_id_runs"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("run_id", "tick", name=op.f("pk_samples")),
    )
    op.create_table(
        "trials",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("object", sa.String(length=200), nullable=False),
        sa.Column("grasp", sa.String(length=32), nullable=False),
        sa.Column("inferred_grasp", sa.String(length=32), nullable=True),
        sa.Column("started_t_s", sa.Double(), nullable=False),
        sa.Column("ended_t_s", sa.Double(), nullable=True),
        sa.Column("auto_success", sa.Boolean(), nullable=True),
        sa.Column("auto_failure_reason", sa.Text(), nullable=True),
        sa.Column("coded_success", sa.Boolean(), nullable=True),
        sa.Column("coded_failure_reason", sa.Text(), nullable=True),
        sa.Column("note", sa.Text(), nullable=True),
        sa.Column("duration_s", sa.Double(), nullable=True),
        sa.Column("distance_m", sa.Double(), nullable=True),
        sa.Column("input_time_s", sa.Double(), nullable=True),
        sa.Column("items_delivered", sa.Integer(), nullable=True),
        sa.ForeignKeyConstraint(
            ["run_id"], ["runs.id"], name=op.f("fk_trials_run_id_runs"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_trials")),
        sa.UniqueConstraint("run_id", "index", name=op.f("uq_trials_run_id_index")),
    )


def downgrade() -> None:
    op.drop_table("trials")
    op.drop_table("samples")
    op.drop_index(op.f("ix_events_run_id"), table_name="events")
    op.drop_table("events")
    op.drop_index(op.f("ix_runs_participant_id"), table_name="runs")
    op.drop_table("runs")
    op.drop_table("participants")
    op.drop_table("studies")
