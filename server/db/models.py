"""Database models (SQLAlchemy 2.0 typed declarative), portable across SQLite and PostgreSQL.

The schema is owned by Alembic (``migrations/``); ``Base.metadata.create_all`` is only for
throwaway databases. Every change here needs a new revision, and the migration test checks that
autogenerate finds nothing left to migrate.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from server.db.packing import pack_f32, unpack_f32

__all__ = [
    "RUN_CONDITIONS",
    "RUN_STATUSES",
    "Base",
    "Event",
    "Participant",
    "Run",
    "RunGap",
    "Sample",
    "Study",
    "Trial",
    "UTCDateTime",
    "pack_f32",
    "unpack_f32",
    "utcnow",
]

RUN_CONDITIONS = ("human", "shared")
RUN_STATUSES = ("ready", "running", "finished", "interrupted", "aborted")

# Named constraints make Alembic's batch mode on SQLite (which rebuilds tables) able to find and
# alter them, and keep names identical on both dialects.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    """Returns the current time, timezone-aware in UTC."""
    return datetime.now(UTC)


class UTCDateTime(sa.types.TypeDecorator[datetime]):
    """A timestamp that is always timezone-aware UTC in Python.

    PostgreSQL stores ``timestamptz``; SQLite has no time zones and hands back naive values, so
    they are stored as UTC and tagged UTC on the way out. Naive input is refused rather than
    guessed at.
    """

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: sa.Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime; use an aware one such as server.db.models.utcnow()")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: sa.Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    """Declarative base; Python types map to portable column types."""

    metadata = sa.MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {  # noqa: RUF012 - SQLAlchemy reads this class attribute
        # Double, not Float: PostgreSQL's FLOAT without precision is ambiguous to autogenerate.
        float: sa.Double(),
        datetime: UTCDateTime(),
        dict[str, Any]: sa.JSON(),
        list[str]: sa.JSON(),
        bytes: sa.LargeBinary(),
    }


class Study(Base):
    """A user study following one protocol."""

    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(200))
    protocol: Mapped[str] = mapped_column(sa.String(64))
    # The whole protocol as it was when the study was created (conditions, objects, alpha,
    # beta...), so that a later edit of the protocol file cannot change a finished study.
    protocol_spec: Mapped[dict[str, Any]]
    # What produced the study (studies.provenance.study_provenance) when it was created: code
    # version, protocol hash, operator model, controller configuration, dependency versions.
    # Null for studies created before provenance was recorded.
    provenance: Mapped[dict[str, Any] | None] = mapped_column(sa.JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    participants: Mapped[list[Participant]] = relationship(
        back_populates="study",
        order_by="Participant.position",
        passive_deletes=True,
        cascade="all, delete-orphan",
    )


class Participant(Base):
    """A pseudonymous participant of a study."""

    __tablename__ = "participants"
    __table_args__ = (sa.UniqueConstraint("study_id", "code"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(sa.ForeignKey("studies.id", ondelete="CASCADE"))
    code: Mapped[str] = mapped_column(sa.String(64))
    condition_order: Mapped[list[str]]
    position: Mapped[int]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    study: Mapped[Study] = relationship(back_populates="participants")
    runs: Mapped[list[Run]] = relationship(
        back_populates="participant",
        order_by="Run.id",
        passive_deletes=True,
        cascade="all, delete-orphan",
    )


class Run(Base):
    """One participant's run of one condition; metrics are filled in when it finishes."""

    __tablename__ = "runs"
    __table_args__ = (
        sa.CheckConstraint(sa.column("condition").in_(RUN_CONDITIONS), name="condition"),
        sa.CheckConstraint(sa.column("status").in_(RUN_STATUSES), name="status"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        sa.ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    condition: Mapped[str] = mapped_column(sa.String(16))
    status: Mapped[str] = mapped_column(sa.String(16), default="ready")
    seed: Mapped[int] = mapped_column(sa.BigInteger)
    # Object placements of this run, as the controller produced them (shape owned by riso_control).
    layout: Mapped[Any] = mapped_column(sa.JSON, nullable=False)
    # sha256 hex of the operator token; the raw token is only returned when the run is created.
    operator_token_hash: Mapped[str] = mapped_column(sa.String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    success: Mapped[float | None]
    grasp_time_s: Mapped[float | None]
    grasp_distance_m: Mapped[float | None]
    input_time_s: Mapped[float | None]
    n_objects: Mapped[int]
    next_object_index: Mapped[int] = mapped_column(default=0)
    simulated: Mapped[bool] = mapped_column(default=False)
    # The station (rig or simulator) that records this run: only that station's server starts,
    # resumes, drives or marks it interrupted. "" is a run from before stations existed; the
    # first station to start on such a database adopts them.
    station: Mapped[str] = mapped_column(sa.String(64), server_default="", index=True)
    # False once any tick of the run could be kept nowhere (see ``gaps``): its metrics are then
    # from part of the run, and the export says which ticks are missing.
    data_complete: Mapped[bool] = mapped_column(server_default=sa.true())
    # Control-loop ticks of this run that started a whole period late, and the longest measured
    # period [s], from the samples' loop_dt_s when the run ends.
    loop_overruns: Mapped[int | None]
    loop_dt_max_s: Mapped[float | None]
    # The provenance of the code that ran this run, recorded when it started: the code can
    # change between the runs of one study. Null until the run starts.
    provenance: Mapped[dict[str, Any] | None] = mapped_column(sa.JSON, nullable=True)

    participant: Mapped[Participant] = relationship(back_populates="runs")
    trials: Mapped[list[Trial]] = relationship(
        back_populates="run",
        order_by="Trial.index",
        passive_deletes=True,
        cascade="all, delete-orphan",
    )
    gaps: Mapped[list[RunGap]] = relationship(
        order_by="RunGap.id", passive_deletes=True, cascade="all, delete-orphan"
    )


class Trial(Base):
    """One object of a run: the automatic outcome and the experimenter's coding, both kept."""

    __tablename__ = "trials"
    __table_args__ = (sa.UniqueConstraint("run_id", "index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(sa.ForeignKey("runs.id", ondelete="CASCADE"))
    index: Mapped[int]
    object: Mapped[str] = mapped_column(sa.String(200))
    grasp: Mapped[str] = mapped_column(sa.String(32))
    inferred_grasp: Mapped[str | None] = mapped_column(sa.String(32))
    started_t_s: Mapped[float]
    ended_t_s: Mapped[float | None]
    auto_success: Mapped[bool | None]
    auto_failure_reason: Mapped[str | None] = mapped_column(sa.Text)
    coded_success: Mapped[bool | None]
    coded_failure_reason: Mapped[str | None] = mapped_column(sa.Text)
    note: Mapped[str | None] = mapped_column(sa.Text)
    duration_s: Mapped[float | None]
    distance_m: Mapped[float | None]
    input_time_s: Mapped[float | None]
    items_delivered: Mapped[int | None]

    run: Mapped[Run] = relationship(back_populates="trials")

    @property
    def success(self) -> bool | None:
        """The outcome that counts: the experimenter's coding when given, else the automatic."""
        return self.coded_success if self.coded_success is not None else self.auto_success

    @property
    def failure_reason(self) -> str | None:
        """The failure reason matching :attr:`success` (the coded one once the trial is coded)."""
        if self.coded_success is not None:
            return self.coded_failure_reason
        return self.auto_failure_reason


class Sample(Base):
    """One control tick of a run: the table of ``server.db.sample_writer.SampleRow`` (one
    column per field, same names; a test holds the two together).

    The primary key is ``(run_id, tick)`` with no surrogate id: rewriting a tick after a retry is
    idempotent (the sample writer inserts with ON CONFLICT DO NOTHING) and the key doubles as
    the index for reading a run in tick order. Vectors are little-endian float32 bytes
    (:func:`server.db.packing.pack_f32`).
    """

    __tablename__ = "samples"

    run_id: Mapped[int] = mapped_column(
        sa.ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True
    )
    tick: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    t_s: Mapped[float]
    ee_x_m: Mapped[float]
    ee_y_m: Mapped[float]
    ee_z_m: Mapped[float]
    force_n: Mapped[float]
    pressure_psi: Mapped[float]  # measured
    # The operator's commanded pressure [psi]; NULL in samples stored before revision 0004.
    pressure_setpoint_psi: Mapped[float | None]
    gripper_width_m: Mapped[float]
    alpha: Mapped[float]
    input_active: Mapped[bool]
    over_table: Mapped[bool]
    loop_dt_s: Mapped[float]
    # Unix time [s] at which the tick started (the wall clock beside the loop's monotonic one).
    started_unix_s: Mapped[float | None]
    trial_index: Mapped[int | None]
    q_rad: Mapped[bytes]  # (7,) joint angles
    a_h: Mapped[bytes]  # (3,) operator action, base frame
    a_r: Mapped[bytes]  # (3,) assistance action, base frame
    a: Mapped[bytes]  # (3,) blended action, base frame
    belief: Mapped[bytes]  # (belief_n, belief_g) row-major
    belief_n: Mapped[int] = mapped_column(sa.SmallInteger)
    belief_g: Mapped[int] = mapped_column(sa.SmallInteger)
    axes: Mapped[bytes]  # (4,) gamepad axes
    buttons: Mapped[bytes]  # (17,) gamepad buttons


class RunGap(Base):
    """A stretch of a run that is missing from its samples, and why.

    ``kind`` is ``"lost"`` for ticks that ran but could be stored nowhere (``first_tick`` to
    ``last_tick`` inclusive, exact), or ``"restart"`` for the downtime between an interrupted
    run's last stored tick and its resumption (``first_tick`` is the first tick after it; the
    Unix times bound the downtime).
    """

    __tablename__ = "run_gaps"

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(sa.ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(sa.String(16))
    first_tick: Mapped[int | None]
    last_tick: Mapped[int | None]
    started_unix_s: Mapped[float | None]
    ended_unix_s: Mapped[float | None]
    reason: Mapped[str | None] = mapped_column(sa.Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Event(Base):
    """Something that happened: a button, an e-stop, a mode change, an annotation..."""

    __tablename__ = "events"

    id: Mapped[int] = mapped_column(primary_key=True)
    # Nullable: some events (an e-stop with no run going) belong to no run.
    run_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("runs.id", ondelete="CASCADE"), index=True
    )
    t_s: Mapped[float | None]
    kind: Mapped[str] = mapped_column(sa.String(32))
    data: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
