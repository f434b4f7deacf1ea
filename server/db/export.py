"""Streamed exports of a study's runs, trials and samples as CSV or JSON (CONTRACTS.md §6).

Everything here is a generator: rows are read from the database in chunks (a server-side cursor
on PostgreSQL, SQLite's lazy cursor) and written out in pieces of about 64 KiB, so memory stays
flat however many samples a study has. Samples are read with Core selects, not ORM objects,
because building a million ORM objects would cost more than the rest of the export.

Value conventions, the same in CSV, JSON and Parquet: booleans are 0/1 (``null``/empty when
unknown), timestamps ISO 8601 in UTC. Sample values are rounded to the resolution of the sensor
or command they come from (``SAMPLE_DIGITS``): the float32 noise beyond it was never a
measurement, and it made files larger and harder to read.

Every row a sample export writes carries what analysts join on (participant, condition) and what
they look at (the grip-force and pad-pressure setpoints, the operator's and the robot's actions
a_H and a_R, the belief in the most likely target). CSV text cells that a spreadsheet would run
as a formula (starting with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return) are written
with a leading ``'`` (OWASP's advice on CSV injection), in every CSV export.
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

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.db.models import Participant, Run, RunGap, Sample, Trial
from server.db.packing import F32_LE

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
        # The run's git commit (or package version) at start, and its whole provenance as
        # compact JSON text (studies.provenance), so that a spreadsheet keeps it in one cell.
        "code_version",
        "provenance",
        # 0 when a storage fault lost ticks of the run: its metrics then come from part of it
        # (the results leave it out); the lost tick ranges, "first-last" separated by spaces.
        "data_complete",
        "missing_ticks",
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
        "started_unix_s",
        "participant",
        "condition",
        # ``force_n`` is the contract's name for the commanded grip force; this one says so.
        "force_setpoint_n",
        "a_h_x_mps",
        "a_h_y_mps",
        "a_h_z_mps",
        "a_r_x_mps",
        "a_r_y_mps",
        "a_r_z_mps",
        "belief_top_p",
        # The operator's commanded pad pressure (``pressure_psi`` is the measured one); empty
        # for samples stored before it was recorded (database revision 0004).
        "pressure_setpoint_psi",
    ),
}

#: The sample columns exported as stored (rounded), in export order; the rest are derived.
_SAMPLE_STORED = tuple(name for name in EXPORT_COLUMNS["samples"] if name in Sample.__table__.c)

#: Decimal places per sample column, ours from the devices' resolution: the Panda's pose
#: repeatability is ±0.1 mm (datasheet), so 10 µm; the pad regulator and the force readout show
#: 0.01; α and probabilities 0.001; times 0.1 ms (the loop's clock is far coarser than that).
SAMPLE_DIGITS: dict[str, int] = {
    "t_s": 4,
    "ee_x_m": 5,
    "ee_y_m": 5,
    "ee_z_m": 5,
    "force_n": 2,
    "pressure_psi": 2,
    "pressure_setpoint_psi": 2,
    "alpha": 3,
    "gripper_width_m": 5,
    "loop_dt_s": 5,
    "force_setpoint_n": 2,
    "a_h_x_mps": 4,
    "a_h_y_mps": 4,
    "a_h_z_mps": 4,
    "a_r_x_mps": 4,
    "a_r_y_mps": 4,
    "a_r_z_mps": 4,
    "belief_top_p": 3,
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
        runs = connection.execute(
            sa.select(Run.id, Participant.code, Run.condition)
            .join(Participant, Participant.id == Run.participant_id)
            .where(Participant.study_id == study_id)
            .order_by(Run.id)
        ).all()
        # One range scan of the (run_id, tick) key per run: already in order, so neither
        # database sorts (and buffers) a million rows, as `run_id IN (...) ORDER BY` made SQLite
        # do.
        for run_id, participant, condition in runs:
            for stored in _sample_parts(connection, run_id):
                yield _finish_samples(stored, (participant, condition))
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


_ROUND_STORED = tuple(SAMPLE_DIGITS.get(name) for name in _SAMPLE_STORED)


class _PlainText(str):
    """Text already safe in a CSV field as it is (no separator, quote, line break or formula
    start): the fast CSV path may print it unquoted, like a number."""

    __slots__ = ()


def _plain(value: Any) -> Any:
    # "None" is what the fast path blanks out of a batch with missing numbers.
    unsafe = (",", '"', "\n", "\r", "None")
    if (
        isinstance(value, str)
        and not any(c in value for c in unsafe)
        and value == formula_safe(value)
    ):
        return _PlainText(value)
    return value


def _finish_samples(part: Sequence[tuple[Any, ...]], run: tuple[Any, ...]) -> list[tuple[Any, ...]]:
    """Stored sample tuples (``_SAMPLE_STORED`` then a_h, a_r, belief blobs) → export rows:
    rounded, with the run's participant and condition and the derived columns, in
    ``EXPORT_COLUMNS["samples"]`` order.

    Column-wise with numpy (a million samples pass through here in an export).
    """
    n = len(part)
    k = len(_SAMPLE_STORED)
    if n == 0:
        return []
    columns: list[Any] = list(zip(*part, strict=True))
    out: dict[str, Any] = {}
    for name, values, digits in zip(_SAMPLE_STORED, columns[:k], _ROUND_STORED, strict=True):
        out[name] = values if digits is None else _rounded(values, digits)
    participant, condition = run
    out["participant"] = itertools.repeat(_plain(participant), n)
    out["condition"] = itertools.repeat(_plain(condition), n)
    out["force_setpoint_n"] = out["force_n"]
    a_h = np.frombuffer(b"".join(columns[k]), dtype=F32_LE).reshape(n, 3)
    a_r = np.frombuffer(b"".join(columns[k + 1]), dtype=F32_LE).reshape(n, 3)
    actions = np.round(np.hstack([a_h, a_r]).astype(np.float64), 4)
    for i, name in enumerate(_ACTION_COLUMNS):
        out[name] = actions[:, i].tolist()
    out["belief_top_p"] = _top_belief(columns[k + 2])
    return list(zip(*(out[name] for name in EXPORT_COLUMNS["samples"]), strict=False))


_ACTION_COLUMNS = tuple(f"{a}_{axis}_mps" for a in ("a_h", "a_r") for axis in "xyz")


def _rounded(values: Sequence[Any], digits: int) -> list[Any]:
    """A column rounded to ``digits`` places; a NULL (a value never recorded) stays ``None``."""
    out: list[Any] = np.round(np.array(values, dtype=np.float64), digits).tolist()
    if None in values:
        out = [None if v is None else r for v, r in zip(values, out, strict=True)]
    return out


def _top_belief(blobs: Sequence[bytes]) -> list[float | None]:
    """The largest probability of each packed belief, rounded; ``None`` for an empty one.

    Beliefs change size only when objects leave the table, so rows are grouped by size and
    each group is one numpy reduction.
    """
    lengths = np.fromiter(map(len, blobs), dtype=np.int64, count=len(blobs))
    top = np.full(len(blobs), np.nan)
    for size in np.unique(lengths):
        if size == 0:
            continue
        rows = np.flatnonzero(lengths == size)
        joined = b"".join(blobs[int(i)] for i in rows)
        values = np.frombuffer(joined, dtype=F32_LE).reshape(len(rows), int(size) // 4)
        top[rows] = values.max(axis=1)
    rounded = np.round(top, 3).tolist()
    return [None if v != v else v for v in rounded]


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
            Run.provenance,
            Run.data_complete,
            _missing_ticks(),
        )
        .join(Participant, Participant.id == Run.participant_id)
        .where(Participant.study_id == study_id)
        .order_by(Participant.position, Run.id)
    )


def _missing_ticks() -> sa.Label[Any]:
    """A run's lost tick ranges as one text cell ("1200-1349 1500-1520"), or NULL if none."""
    gap = RunGap.__table__
    cell = sa.cast(gap.c.first_tick, sa.Text) + "-" + sa.cast(gap.c.last_tick, sa.Text)
    ranges = (
        sa.select(cell.label("cell"))
        .where(gap.c.run_id == Run.id, gap.c.kind == "lost")
        .order_by(gap.c.first_tick)
        .correlate(Run)
        .subquery()
    )
    return (
        sa.select(sa.func.aggregate_strings(ranges.c.cell, " "))
        .scalar_subquery()
        .label("missing_ticks")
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
        for name in _SAMPLE_STORED
    ]
    selected += [Sample.a_h, Sample.a_r, Sample.belief]
    return sa.select(*selected).where(Sample.run_id == run_id).order_by(Sample.tick)


def _bool01(value: bool | None) -> int | None:
    return None if value is None else int(value)


def _iso(value: datetime | None) -> str | None:
    return None if value is None else value.isoformat()


def _convert_run(row: sa.RowMapping) -> tuple[Any, ...]:
    prov = row["provenance"]
    out = {name: row[name] for name in EXPORT_COLUMNS["runs"] if name != "code_version"}
    code = (prov or {}).get("code") or {}
    out["code_version"] = code.get("git_commit") or code.get("package_version")
    out["provenance"] = None if prov is None else json.dumps(prov, separators=(",", ":"))
    out = {name: out[name] for name in EXPORT_COLUMNS["runs"]}
    for name in ("started_at", "finished_at", "created_at"):
        out[name] = _iso(out[name])
    out["simulated"] = _bool01(out["simulated"])
    out["data_complete"] = _bool01(out["data_complete"])
    out["missing_ticks"] = _ranges_in_order(out["missing_ticks"])
    return tuple(out.values())


def _ranges_in_order(cell: str | None) -> str | None:
    """The ranges of a ``missing_ticks`` cell by first tick. SQL does not promise that an
    aggregate reads its ordered subquery in order (SQLite's does in practice, PostgreSQL's
    string_agg only with its own ORDER BY), so the order is made here."""
    if not cell:
        return cell
    return " ".join(sorted(cell.split(" "), key=lambda r: int(r.split("-", 1)[0])))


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
_PLAIN_TYPES = frozenset({int, float, type(None), _PlainText})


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
                writer.writerows(_formula_safe(row) for row in batch)
            if buffer.tell() >= CHUNK_BYTES:
                yield buffer.getvalue().encode("utf-8")
                buffer.seek(0)
                buffer.truncate()
    if buffer.tell():
        yield buffer.getvalue().encode("utf-8")


#: First characters with which a spreadsheet reads a cell as a formula (or splits it).
_FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def formula_safe(value: Any) -> Any:
    """A text cell a spreadsheet would run as a formula gets a leading ``'``; other values pass.

    Numbers are never text here, so a negative number stays a number.
    """
    if isinstance(value, str) and value.startswith(_FORMULA_STARTS):
        return "'" + value
    return value


def _formula_safe(row: tuple[Any, ...]) -> tuple[Any, ...]:
    return tuple(formula_safe(v) for v in row)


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


# --- Parquet ----------------------------------------------------------------------------------
_INT_COLUMNS = frozenset(
    {
        "run_id", "trial_id", "participant_id", "n_objects", "seed", "simulated", "index",
        "data_complete",
        "items_delivered", "tick", "trial_index", "input_active", "over_table", "auto_success",
        "coded_success",
    }
)  # fmt: skip
_TEXT_COLUMNS = frozenset(
    {
        "participant", "condition", "status", "started_at", "finished_at", "created_at",
        "object", "grasp", "failure_reason", "inferred_grasp", "auto_failure_reason",
        "coded_failure_reason", "note", "code_version", "provenance", "missing_ticks",
    }
)  # fmt: skip


def _parquet_schema(kind: ExportKind) -> Any:
    import pyarrow as pa

    def arrow_type(name: str) -> Any:
        # A trial's success is 0/1; a run's is the fraction of objects grasped.
        if name in _INT_COLUMNS or (kind == "trials" and name == "success"):
            return pa.int64()
        return pa.string() if name in _TEXT_COLUMNS else pa.float64()

    return pa.schema([(name, arrow_type(name)) for name in _columns(kind)])


class _ByteSink(io.RawIOBase):
    """A write-only file that hands over what was written since the last ``take()``."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._position = 0

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        chunk = bytes(data)
        self._parts.append(chunk)
        self._position += len(chunk)
        return len(chunk)

    def tell(self) -> int:
        return self._position

    def take(self) -> bytes:
        out = b"".join(self._parts)
        self._parts.clear()
        return out


def export_parquet(
    session_or_engine: SessionOrEngine, *, study_id: int, kind: ExportKind
) -> Iterator[bytes]:
    """Streams a study's export as one Parquet file, one row group per database fetch.

    pandas (``read_parquet``) and R (``arrow::read_parquet``) read it with its column types;
    the values are those of the CSV and JSON exports. Memory holds one fetch at a time.

    Args:
        session_or_engine: See :func:`export_rows`.
        study_id: The study.
        kind: ``"runs"``, ``"trials"`` or ``"samples"``.

    Yields:
        Pieces of the Parquet file, in order.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = _parquet_schema(kind)
    sink = _ByteSink()
    with pq.ParquetWriter(sink, schema, compression="zstd") as writer:
        for part in export_tuples(session_or_engine, study_id=study_id, kind=kind):
            if not part:
                continue
            columns = [list(values) for values in zip(*part, strict=True)]
            writer.write_table(pa.Table.from_arrays(columns, schema=schema))
            if chunk := sink.take():
                yield chunk
    yield sink.take()
