"""Streamed exports of a study's runs, trials and samples as CSV or JSON (CONTRACTS.md §6).

Everything here is a generator: rows are read from the database in chunks (a server-side cursor
on PostgreSQL, SQLite's lazy cursor) and written out in pieces of about 64 KiB, so memory stays
flat however many samples a study has. Samples are read with Core selects, not ORM objects,
because building a million ORM objects would cost more than the rest of the export.

Value conventions, the same in CSV and JSON: booleans are 0/1 (``null``/empty when unknown),
timestamps ISO 8601 in UTC, floats in Python's shortest round-trip form (``repr``), so that an
export re-imported gives back the stored values exactly.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import operator
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from datetime import datetime
from typing import Any, Literal

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.models import Participant, Run, Sample, Trial

ExportKind = Literal["runs", "trials", "samples"]

# Column order of each export: the contract's columns first, then extras.
EXPORT_COLUMNS: dict[ExportKind, tuple[str, ...]] = {
    "runs": (
        "run_id",
        "participant",
        "condition",
        "status",
        "started_at",
        "finished_at",
        "success",
        "grasp_time_s",
        "grasp_distance_m",
        "input_time_s",
        "participant_id",
        "n_objects",
        "seed",
        "simulated",
        "created_at",
    ),
    "trials": (
        "trial_id",
        "run_id",
        "object",
        "grasp",
        "success",
        "failure_reason",
        "duration_s",
        "distance_m",
        "input_time_s",
        "participant",
        "condition",
        "index",
        "inferred_grasp",
        "items_delivered",
        "auto_success",
        "auto_failure_reason",
        "coded_success",
        "coded_failure_reason",
        "note",
        "started_t_s",
        "ended_t_s",
    ),
    "samples": (
        "run_id",
        "t_s",
        "ee_x_m",
        "ee_y_m",
        "ee_z_m",
        "force_n",
        "pressure_psi",
        "alpha",
        "input_active",
        "over_table",
        "tick",
        "trial_index",
        "gripper_width_m",
        "loop_dt_s",
    ),
}

CHUNK_BYTES = 64 * 1024
# Rows fetched per round trip; large enough to amortise the fetch, small enough to stay flat.
FETCH_ROWS = 5000
# Rows formatted between two size checks of the output buffer.
_FORMAT_BATCH_ROWS = 500

SessionOrEngine = Session | sa.Engine | sa.Connection


def export_rows(
    session_or_engine: SessionOrEngine, *, study_id: int, kind: ExportKind
) -> Iterator[dict[str, Any]]:
    """Yields a study's rows of one kind as dicts with the keys of ``EXPORT_COLUMNS[kind]``.

    Runs are ordered by the participant's roster position, then run id; trials by run, then
    trial index; samples by run, then tick. A study with no rows (or that does not exist)
    yields nothing; callers that need a 404 check the study first.

    Args:
        session_or_engine: A session (its transaction is used, so uncommitted rows of that
            session are included), a connection, or an engine (a connection is held until the
            generator finishes or is closed).
        study_id: The study.
        kind: ``"runs"``, ``"trials"`` or ``"samples"``.

    Yields:
        One dict per row, keys in column order.

    Raises:
        ValueError: If ``kind`` is unknown.
    """
    columns = _columns(kind)
    for part in export_tuples(session_or_engine, study_id=study_id, kind=kind):
        for values in part:
            yield dict(zip(columns, values, strict=True))


def export_tuples(
    session_or_engine: SessionOrEngine, *, study_id: int, kind: ExportKind
) -> Iterator[list[tuple[Any, ...]]]:
    """Like :func:`export_rows`, but yields lists of value tuples in ``EXPORT_COLUMNS[kind]``
    order, a few thousand rows at a time: the fast path under :func:`export_csv`.

    Args:
        session_or_engine: See :func:`export_rows`.
        study_id: The study.
        kind: ``"runs"``, ``"trials"`` or ``"samples"``.

    Yields:
        Lists of row tuples.

    Raises:
        ValueError: If ``kind`` is unknown.
    """
    _columns(kind)
    if isinstance(session_or_engine, sa.Engine):
        with session_or_engine.connect() as connection:
            yield from _export_tuples(connection, study_id=study_id, kind=kind)
    elif isinstance(session_or_engine, Session):
        yield from _export_tuples(session_or_engine.connection(), study_id=study_id, kind=kind)
    else:
        yield from _export_tuples(session_or_engine, study_id=study_id, kind=kind)


def export_csv(
    session_or_engine: SessionOrEngine, *, study_id: int, kind: ExportKind
) -> Iterator[bytes]:
    """Streams a study's export as CSV: the same bytes as ``iter_csv(export_rows(...))``, faster.

    Args:
        session_or_engine: See :func:`export_rows`.
        study_id: The study.
        kind: ``"runs"``, ``"trials"`` or ``"samples"``.

    Yields:
        Pieces of about 64 KiB; the first one starts with the header line.
    """
    parts = export_tuples(session_or_engine, study_id=study_id, kind=kind)
    return _csv_chunks(parts, _columns(kind))


def export_json(
    session_or_engine: SessionOrEngine, *, study_id: int, kind: ExportKind
) -> Iterator[bytes]:
    """Streams a study's export as a JSON array of objects (``iter_json(export_rows(...))``).

    Args:
        session_or_engine: See :func:`export_rows`.
        study_id: The study.
        kind: ``"runs"``, ``"trials"`` or ``"samples"``.

    Yields:
        Pieces of about 64 KiB.
    """
    return iter_json(export_rows(session_or_engine, study_id=study_id, kind=kind))


def _columns(kind: str) -> tuple[str, ...]:
    try:
        return EXPORT_COLUMNS[kind]  # type: ignore[index]
    except KeyError:
        raise ValueError(
            f"unknown export kind {kind!r}; expected one of {list(EXPORT_COLUMNS)}"
        ) from None


def _export_tuples(
    connection: sa.Connection, *, study_id: int, kind: ExportKind
) -> Iterator[list[tuple[Any, ...]]]:
    if kind == "samples":
        run_ids = connection.scalars(_study_runs(study_id).order_by(Run.id)).all()
        # One range scan of the (run_id, tick) key per run: already in order, so neither
        # database sorts (and buffers) a million rows, as `run_id IN (...) ORDER BY` made SQLite
        # do.
        for run_id in run_ids:
            yield from _sample_parts(connection, run_id)
        return
    statement, convert = (
        (_runs_select(study_id), _convert_run)
        if kind == "runs"
        else (_trials_select(study_id), _convert_trial)
    )
    result = connection.execute(statement.execution_options(yield_per=FETCH_ROWS))
    try:
        for part in result.partitions():
            yield [convert(row._mapping) for row in part]
    finally:
        result.close()


def _sample_parts(connection: sa.Connection, run_id: int) -> Iterator[list[tuple[Any, ...]]]:
    """Yields one run's samples in tick order, straight from the driver's cursor.

    The statement is a Core select, but it runs on the DBAPI cursor of the same connection (so
    in the same transaction): the drivers hand back plain tuples and the values need no
    processing (numbers only, booleans cast to integers in SQL), and skipping SQLAlchemy's
    result rows makes the fetch two to three times faster, the larger part of a big export.
    """
    statement = _samples_select(run_id)
    dialect_name = connection.dialect.name
    if dialect_name not in ("sqlite", "postgresql"):
        result = connection.execute(statement.execution_options(yield_per=FETCH_ROWS))
        try:
            for part in result.partitions():
                yield [tuple(row) for row in part]
        finally:
            result.close()
        return
    # run_id is an int from the database, so inlining it is safe and keeps one code path for
    # both parameter styles.
    sql = str(statement.compile(dialect=connection.dialect, compile_kwargs={"literal_binds": True}))
    # A statement on the SQLAlchemy connection first, so that its transaction has begun and
    # PostgreSQL's named (server-side) cursor lives inside it.
    connection.execute(sa.select(1))
    dbapi_connection: Any = connection.connection.dbapi_connection
    if dialect_name == "postgresql":
        # A named cursor streams from the server instead of fetching the whole result; binary
        # transfer halves the fetch time (no parsing of float text).
        cursor = dbapi_connection.cursor(
            name=f"riso_export_{run_id}_{next(_cursor_ids)}", binary=True
        )
    else:
        cursor = dbapi_connection.cursor()
    try:
        cursor.execute(sql)
        while part := cursor.fetchmany(FETCH_ROWS):
            yield part
    finally:
        # Releases the server-side cursor when the consumer stops early (client went away).
        cursor.close()


_cursor_ids = itertools.count()


def _study_runs(study_id: int) -> sa.Select[int]:
    return (
        sa.select(Run.id)
        .join(Participant, Participant.id == Run.participant_id)
        .where(Participant.study_id == study_id)
    )


def _runs_select(study_id: int) -> sa.Select[*tuple[Any, ...]]:
    return (
        sa.select(
            Run.id.label("run_id"),
            Participant.code.label("participant"),
            Run.condition,
            Run.status,
            Run.started_at,
            Run.finished_at,
            Run.success,
            Run.grasp_time_s,
            Run.grasp_distance_m,
            Run.input_time_s,
            Run.participant_id,
            Run.n_objects,
            Run.seed,
            Run.simulated,
            Run.created_at,
        )
        .join(Participant, Participant.id == Run.participant_id)
        .where(Participant.study_id == study_id)
        .order_by(Participant.position, Run.id)
    )


def _trials_select(study_id: int) -> sa.Select[*tuple[Any, ...]]:
    return (
        sa.select(
            Trial.id.label("trial_id"),
            Trial.run_id,
            Trial.object,
            Trial.grasp,
            Trial.auto_success,
            Trial.auto_failure_reason,
            Trial.coded_success,
            Trial.coded_failure_reason,
            Trial.duration_s,
            Trial.distance_m,
            Trial.input_time_s,
            Participant.code.label("participant"),
            Run.condition,
            Trial.index,
            Trial.inferred_grasp,
            Trial.items_delivered,
            Trial.note,
            Trial.started_t_s,
            Trial.ended_t_s,
        )
        .join(Run, Run.id == Trial.run_id)
        .join(Participant, Participant.id == Run.participant_id)
        .where(Participant.study_id == study_id)
        .order_by(Trial.run_id, Trial.index)
    )


def _samples_select(run_id: int) -> sa.Select[*tuple[Any, ...]]:
    as_int = {
        "input_active": sa.cast(Sample.input_active, sa.Integer),
        "over_table": sa.cast(Sample.over_table, sa.Integer),
    }
    selected = [
        as_int[name].label(name) if name in as_int else getattr(Sample, name)
        for name in EXPORT_COLUMNS["samples"]
    ]
    return sa.select(*selected).where(Sample.run_id == run_id).order_by(Sample.tick)


def _bool01(value: bool | None) -> int | None:
    return None if value is None else int(value)


def _iso(value: datetime | None) -> str | None:
    return None if value is None else value.isoformat()


def _convert_run(row: sa.RowMapping) -> tuple[Any, ...]:
    out = {name: row[name] for name in EXPORT_COLUMNS["runs"]}
    for name in ("started_at", "finished_at", "created_at"):
        out[name] = _iso(out[name])
    out["simulated"] = _bool01(out["simulated"])
    return tuple(out.values())


def _convert_trial(row: sa.RowMapping) -> tuple[Any, ...]:
    coded = row["coded_success"]
    # Same rule as Trial.success / Trial.failure_reason: the experimenter's coding wins.
    success = coded if coded is not None else row["auto_success"]
    reason = row["coded_failure_reason"] if coded is not None else row["auto_failure_reason"]
    out: dict[str, Any] = {}
    for name in EXPORT_COLUMNS["trials"]:
        if name == "success":
            out[name] = _bool01(success)
        elif name == "failure_reason":
            out[name] = reason
        elif name in ("auto_success", "coded_success"):
            out[name] = _bool01(row[name])
        else:
            out[name] = row[name]
    return tuple(out.values())


def iter_csv(rows: Iterable[Mapping[str, Any]], columns: Sequence[str]) -> Iterator[bytes]:
    """Formats rows as UTF-8 CSV with a header line, in chunks of about 64 KiB.

    Fields are written as the ``csv`` module writes them (``str`` of the value, so floats in
    their shortest round-trip form); ``None`` becomes an empty field. Lines end in ``\\n``.

    Args:
        rows: Dicts holding at least ``columns``.
        columns: Column names, in output order.

    Yields:
        Pieces of the CSV file; the first one starts with the header.

    Raises:
        KeyError: If a row lacks one of ``columns``.
    """
    get: Callable[[Mapping[str, Any]], tuple[Any, ...]]
    if len(columns) == 1:
        only = columns[0]

        def get(row: Mapping[str, Any]) -> tuple[Any, ...]:
            return (row[only],)

    else:
        get = operator.itemgetter(*columns)
    iterator = iter(rows)
    parts = iter(lambda: list(map(get, itertools.islice(iterator, FETCH_ROWS))), [])
    return _csv_chunks(parts, columns)


# Types whose str() is a valid CSV field as it is (no quoting needed).
_PLAIN_TYPES = frozenset({int, float, type(None)})


def _csv_chunks(
    parts: Iterable[Sequence[tuple[Any, ...]]], columns: Sequence[str]
) -> Iterator[bytes]:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    # Printf-style formatting of a whole row is one C call, about twice as fast as the csv
    # writer; it is used for batches of plain numbers, which is what samples are. "%s" of an
    # int or float is the same text the csv module writes.
    line_format = ",".join(["%s"] * len(columns)) + "\n"
    format_line = line_format.__mod__
    for part in parts:
        for start in range(0, len(part), _FORMAT_BATCH_ROWS):
            batch = part[start : start + _FORMAT_BATCH_ROWS]
            column_types = set(map(type, itertools.chain.from_iterable(batch)))
            if column_types <= _PLAIN_TYPES:
                text = "".join(map(format_line, batch))
                if type(None) in column_types:
                    # Only a None can print "None" in a batch of numbers.
                    text = text.replace("None", "")
                buffer.write(text)
            else:
                writer.writerows(batch)
            if buffer.tell() >= CHUNK_BYTES:
                yield buffer.getvalue().encode("utf-8")
                buffer.seek(0)
                buffer.truncate()
    if buffer.tell():
        yield buffer.getvalue().encode("utf-8")


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _encode_json_row(encoder: json.JSONEncoder, row: Mapping[str, Any]) -> str:
    try:
        return encoder.encode(row)
    except ValueError:
        # NaN or infinity, which JSON cannot represent (browsers refuse Python's NaN literal).
        return encoder.encode({key: _finite_or_none(value) for key, value in row.items()})


def iter_json(rows: Iterable[Mapping[str, Any]]) -> Iterator[bytes]:
    """Formats rows as one JSON array of objects, streamed in chunks of about 64 KiB.

    Non-finite floats become ``null``; values JSON does not know (e.g. datetimes) become
    strings.

    Args:
        rows: Dicts of JSON-compatible values.

    Yields:
        Pieces of the JSON document (``[`` ... ``]``, one object per line).
    """
    encoder = json.JSONEncoder(allow_nan=False, default=str, ensure_ascii=False)
    parts: list[str] = ["["]
    size = 1
    separator = "\n"
    for row in rows:
        text = _encode_json_row(encoder, row)
        parts.append(separator)
        parts.append(text)
        separator = ",\n"
        size += len(text) + 2
        if size >= CHUNK_BYTES:
            yield "".join(parts).encode("utf-8")
            parts.clear()
            size = 0
    parts.append("\n]\n")
    yield "".join(parts).encode("utf-8")
