"""Exports: the contract's columns, the right values, valid JSON, streamed in chunks."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from datetime import UTC, datetime

import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.db.export import (
    CHUNK_BYTES,
    EXPORT_COLUMNS,
    export_csv,
    export_json,
    export_parquet,
    export_rows,
    formula_safe,
    iter_csv,
    iter_json,
)
from server.db.models import Participant, Sample, Trial
from server.db.sample_writer import SAMPLE_COLUMNS
from tests.server.helpers import add_study_tree, add_trial, sample_row

CONTRACT_COLUMNS = {
    "runs": [
        "run_id", "participant", "condition", "status", "started_at", "finished_at", "success",
        "grasp_time_s", "grasp_distance_m", "input_time_s",
    ],
    "trials": [
        "trial_id", "run_id", "object", "grasp", "success", "failure_reason", "duration_s",
        "distance_m", "input_time_s",
    ],
    "samples": [
        "run_id", "t_s", "ee_x_m", "ee_y_m", "ee_z_m", "force_n", "pressure_psi", "alpha",
        "input_active", "over_table",
    ],
}  # fmt: skip


def _insert_samples(session: Session, run_id: int, n: int) -> None:
    rows = [sample_row(run_id, tick) for tick in range(n)]
    session.execute(
        sa.insert(Sample), [{name: getattr(row, name) for name in SAMPLE_COLUMNS} for row in rows]
    )


def _csv_records(chunks: list[bytes]) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(b"".join(chunks).decode("utf-8"))))


@pytest.fixture
def study(session: Session) -> dict[str, int]:
    """Two participants with a finished run each, trials, samples, and an unrelated study."""
    tree = add_study_tree(session, codes=("P01", "P02"))
    first, second = tree.runs
    first.status = "finished"
    first.started_at = datetime(2024, 5, 1, 10, 0, tzinfo=UTC)
    first.finished_at = datetime(2024, 5, 1, 10, 5, 30, tzinfo=UTC)
    first.success = 0.5
    first.grasp_time_s = 21.25
    first.grasp_distance_m = 0.875
    first.input_time_s = 9.5
    # A run started from a git checkout: its code version is a commit, its provenance JSON.
    first.provenance = {
        "code": {"git_commit": "0123456789" * 4, "git_dirty": False, "package_version": "0.1.0"}
    }
    add_trial(session, first, 0, object="Egg", auto_success=True, duration_s=20.5)
    coded = add_trial(
        session, first, 1, object="Chocolate Syrup", grasp="rigid", auto_success=False,
        auto_failure_reason="slipped", duration_s=22.0, distance_m=0.9, input_time_s=10.0,
    )  # fmt: skip
    coded.coded_success = True
    coded.note = "slipped after the bell"
    _insert_samples(session, first.id, 30)
    _insert_samples(session, second.id, 5)
    other = add_study_tree(session, name="other", codes=("X01",))
    _insert_samples(session, other.runs[0].id, 7)
    session.flush()
    return {"study_id": tree.study.id, "first_run": first.id, "second_run": second.id}


def test_runs_csv_has_the_contract_columns_and_the_run_metrics(
    session: Session, study: dict[str, int]
) -> None:
    chunks = list(export_csv(session, study_id=study["study_id"], kind="runs"))
    records = _csv_records(chunks)
    assert list(records[0])[: len(CONTRACT_COLUMNS["runs"])] == CONTRACT_COLUMNS["runs"]
    assert [r["participant"] for r in records] == ["P01", "P02"]
    first = records[0]
    assert first["run_id"] == str(study["first_run"])
    assert first["condition"] == "human" and first["status"] == "finished"
    assert datetime.fromisoformat(first["started_at"]) == datetime(2024, 5, 1, 10, 0, tzinfo=UTC)
    assert float(first["success"]) == 0.5 and float(first["grasp_time_s"]) == 21.25
    assert float(first["grasp_distance_m"]) == 0.875 and float(first["input_time_s"]) == 9.5
    assert records[1]["finished_at"] == "" and records[1]["success"] == ""


def test_trials_export_uses_the_coded_outcome_and_keeps_the_automatic_one(
    session: Session, study: dict[str, int]
) -> None:
    records = _csv_records(list(export_csv(session, study_id=study["study_id"], kind="trials")))
    assert list(records[0])[: len(CONTRACT_COLUMNS["trials"])] == CONTRACT_COLUMNS["trials"]
    assert [r["object"] for r in records] == ["Egg", "Chocolate Syrup"]
    coded = records[1]
    assert coded["success"] == "1" and coded["failure_reason"] == ""
    assert coded["auto_success"] == "0" and coded["auto_failure_reason"] == "slipped"
    assert coded["coded_success"] == "1" and coded["note"] == "slipped after the bell"
    assert float(coded["duration_s"]) == 22.0 and float(coded["distance_m"]) == 0.9
    assert records[0]["success"] == "1" and records[0]["coded_success"] == ""


def test_samples_csv_has_rounded_values_in_tick_order_and_only_this_study(
    session: Session, study: dict[str, int]
) -> None:
    records = _csv_records(list(export_csv(session, study_id=study["study_id"], kind="samples")))
    assert list(records[0])[: len(CONTRACT_COLUMNS["samples"])] == CONTRACT_COLUMNS["samples"]
    # Added columns go at the end: the pressure setpoint came last, after the derived ones.
    assert list(records[0])[-2:] == ["belief_top_p", "pressure_setpoint_psi"]
    assert len(records) == 35
    first_run = [r for r in records if r["run_id"] == str(study["first_run"])]
    assert [int(r["tick"]) for r in first_run] == list(range(30))
    for record in first_run:
        expected = sample_row(study["first_run"], int(record["tick"]))
        # Floats are rounded to the sensors' resolution (export.SAMPLE_DIGITS), no further.
        assert float(record["t_s"]) == round(expected.t_s, 4)
        assert float(record["ee_z_m"]) == round(expected.ee_z_m, 5)
        assert float(record["force_n"]) == round(expected.force_n, 2)
        assert record["force_setpoint_n"] == record["force_n"]
        # The commanded pad pressure beside the measured one, at the same 0.01 psi.
        assert expected.pressure_setpoint_psi is not None
        assert float(record["pressure_setpoint_psi"]) == round(expected.pressure_setpoint_psi, 2)
        assert float(record["pressure_psi"]) == round(expected.pressure_psi, 2)
        assert record["participant"] and record["condition"] in ("human", "shared")
        assert float(record["belief_top_p"]) <= 1.0
        assert record["input_active"] == ("1" if expected.input_active else "0")
        assert record["over_table"] == ("1" if expected.over_table else "0")
        expected_trial = "" if expected.trial_index is None else str(expected.trial_index)
        assert record["trial_index"] == expected_trial


@pytest.mark.parametrize("kind", ["runs", "trials", "samples"])
def test_json_export_parses_and_matches_the_rows(
    session: Session, study: dict[str, int], kind: str
) -> None:
    chunks = export_json(session, study_id=study["study_id"], kind=kind)  # type: ignore[arg-type]
    document = json.loads(b"".join(chunks))
    rows = list(export_rows(session, study_id=study["study_id"], kind=kind))  # type: ignore[arg-type]
    assert document == rows and len(rows) > 0
    assert list(document[0]) == list(EXPORT_COLUMNS[kind])  # type: ignore[index]
    if kind == "samples":
        assert {row["input_active"] for row in document} == {0, 1}


@pytest.mark.parametrize("kind", ["runs", "trials", "samples"])
def test_fast_csv_path_writes_the_same_bytes_as_iter_csv(
    session: Session, study: dict[str, int], kind: str
) -> None:
    columns = EXPORT_COLUMNS[kind]  # type: ignore[index]
    generic = iter_csv(export_rows(session, study_id=study["study_id"], kind=kind), columns)  # type: ignore[arg-type]
    fast = export_csv(session, study_id=study["study_id"], kind=kind)  # type: ignore[arg-type]
    assert b"".join(fast) == b"".join(generic)


def test_an_empty_study_exports_a_header_and_an_empty_array(session: Session) -> None:
    tree = add_study_tree(session, codes=())
    csv_bytes = b"".join(export_csv(session, study_id=tree.study.id, kind="samples"))
    assert csv_bytes.decode().splitlines() == [",".join(EXPORT_COLUMNS["samples"])]
    assert json.loads(b"".join(export_json(session, study_id=tree.study.id, kind="samples"))) == []


def test_many_samples_stream_in_bounded_chunks(session: Session) -> None:
    tree = add_study_tree(session)
    _insert_samples(session, tree.runs[0].id, 12_000)
    csv_chunks = list(export_csv(session, study_id=tree.study.id, kind="samples"))
    json_chunks = list(export_json(session, study_id=tree.study.id, kind="samples"))
    for chunks in (csv_chunks, json_chunks):
        assert len(chunks) >= 10
        assert max(len(chunk) for chunk in chunks) < 2 * CHUNK_BYTES
    assert sum(chunk.count(b"\n") for chunk in csv_chunks) == 12_001
    assert len(json.loads(b"".join(json_chunks))) == 12_000


def test_iter_csv_quotes_text_and_iter_json_nulls_non_finite_floats() -> None:
    rows = [{"note": 'said "stop", then left', "force_n": float("nan"), "n": None}]
    text = b"".join(iter_csv(rows, ["note", "force_n", "n"])).decode()
    assert list(csv.reader(io.StringIO(text))) == [
        ["note", "force_n", "n"],
        ['said "stop", then left', "nan", ""],
    ]
    assert json.loads(b"".join(iter_json(rows))) == [
        {"note": 'said "stop", then left', "force_n": None, "n": None}
    ]


def test_unknown_kind_is_refused(session: Session) -> None:
    with pytest.raises(ValueError, match="unknown export kind"):
        list(export_rows(session, study_id=1, kind="events"))  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["runs", "trials", "samples"])
def test_parquet_export_holds_the_same_rows_as_json(
    session: Session, study: dict[str, int], kind: str
) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    chunks = list(export_parquet(session, study_id=study["study_id"], kind=kind))  # type: ignore[arg-type]
    table = pq.read_table(io.BytesIO(b"".join(chunks)))
    rows = list(export_rows(session, study_id=study["study_id"], kind=kind))  # type: ignore[arg-type]
    assert table.column_names == list(EXPORT_COLUMNS[kind])  # type: ignore[index]
    assert table.to_pylist() == rows
    if kind == "runs":  # text columns, not a float column that refuses a commit hash
        assert {r["code_version"] for r in rows} == {"0123456789" * 4, None}


def test_csv_cells_that_a_spreadsheet_would_run_are_neutralised(
    session: Session, study: dict[str, int]
) -> None:
    trial = session.scalars(sa.select(Trial).limit(1)).one()
    trial.note = '=HYPERLINK("http://evil","x")'
    trial.coded_success = False
    trial.coded_failure_reason = "@SUM(A1)"
    session.flush()
    for kind, column, text in (
        ("trials", "note", "=HYPERLINK"),
        ("trials", "failure_reason", "@SUM"),
    ):
        records = _csv_records(list(export_csv(session, study_id=study["study_id"], kind=kind)))
        row = next(r for r in records if r["trial_id"] == str(trial.id))
        assert row[column].startswith("'" + text), row[column]
    for bad in ("=1+1", "+1", "-1", "@x", "\tx", "\rx"):
        assert formula_safe(bad) == "'" + bad
    assert formula_safe(-1.5) == -1.5 and formula_safe("P01") == "P01"


@pytest.mark.parametrize("code", ['=cmd|"/c calc"!A1', "P,01", "NoneP01", "P\n01"])
def test_a_samples_label_that_is_not_plain_text_is_written_as_the_generic_writer_writes_it(
    session: Session, study: dict[str, int], code: str
) -> None:
    """The samples' fast path trusts only labels it checked: anything else is quoted,
    neutralised or kept as it is, byte for byte as ``iter_csv`` writes it."""
    participant = session.scalars(sa.select(Participant).limit(1)).one()
    participant.code = code
    session.flush()
    columns = EXPORT_COLUMNS["samples"]
    generic = iter_csv(export_rows(session, study_id=study["study_id"], kind="samples"), columns)
    fast = b"".join(export_csv(session, study_id=study["study_id"], kind="samples"))
    assert fast == b"".join(generic)
    records = _csv_records([fast])
    assert formula_safe(code) in {r["participant"] for r in records}


def test_the_export_and_its_benchmark_child_load_no_compiler() -> None:
    """The export runs on the database layer alone: neither it nor the benchmark's child pulls in
    the control core, whose numba kernels would add their compiler (about 125 MB) to
    ``export_1m_samples_peak_mb``."""
    code = (
        "import sys, server.db.export, server.bench.export_child; "
        "print(sorted(m for m in sys.modules if m.startswith(('numba', 'riso_control'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_missing_tick_ranges_are_written_by_first_tick_whatever_order_sql_gave() -> None:
    """An aggregate need not read its subquery in order; the cell is ordered in Python, by number
    (a text sort would put 1200 before 900)."""
    from server.db.export import _ranges_in_order

    assert _ranges_in_order("1500-1520 1200-1349 900-950") == "900-950 1200-1349 1500-1520"
    assert _ranges_in_order("7-7") == "7-7"
    assert _ranges_in_order(None) is None
