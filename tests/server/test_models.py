"""Models: a full study round trip, the constraints users rely on, and Trial.success."""

from __future__ import annotations

import struct
from datetime import UTC, datetime, timedelta, timezone

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.db.models import Event, Participant, Run, Sample, Study, Trial
from server.db.packing import pack_f32, unpack_f32
from server.db.sample_writer import SAMPLE_COLUMNS
from tests.server.helpers import PROTOCOL_SPEC, add_study_tree, add_trial, sample_row


def test_study_participant_run_trials_samples_round_trip(session: Session) -> None:
    tree = add_study_tree(session, codes=("P01", "P02"))
    run = tree.runs[0]
    run.status = "finished"
    run.started_at = datetime(2024, 5, 1, 10, 0, tzinfo=UTC)
    # A non-UTC aware time is stored as the same instant.
    run.finished_at = datetime(2024, 5, 1, 12, 30, tzinfo=UTC).astimezone(
        timezone(timedelta(hours=2))
    )
    run.grasp_time_s = 12.5
    add_trial(session, run, 1, object="Egg", auto_success=True, duration_s=3.25)
    add_trial(session, run, 0, object="Chocolate Syrup", grasp="rigid", auto_success=False)
    rows = [sample_row(run.id, tick) for tick in range(3)]
    session.execute(
        sa.insert(Sample), [{name: getattr(r, name) for name in SAMPLE_COLUMNS} for r in rows]
    )
    session.add(Event(run_id=run.id, t_s=1.5, kind="estop", data={"source": "button"}))
    session.add(Event(run_id=None, kind="watchdog", data={}))
    session.commit()
    study_id, run_id = tree.study.id, run.id
    session.expunge_all()

    study = session.get_one(Study, study_id)
    assert study.protocol_spec == PROTOCOL_SPEC
    assert study.created_at.tzinfo is not None
    assert abs(study.created_at - datetime.now(UTC)) < timedelta(minutes=5)
    assert [p.code for p in study.participants] == ["P01", "P02"]
    loaded = session.get_one(Run, run_id)
    assert loaded.participant.study_id == study_id
    assert loaded.layout == [{"object": "Egg", "xyz_m": [0.5, 0.1, 0.02]}]
    assert loaded.started_at == datetime(2024, 5, 1, 10, 0, tzinfo=UTC)
    assert loaded.finished_at == datetime(2024, 5, 1, 12, 30, tzinfo=UTC)
    assert loaded.finished_at is not None and loaded.finished_at.utcoffset() == timedelta(0)
    assert loaded.next_object_index == 0 and loaded.simulated is False
    assert [t.object for t in loaded.trials] == ["Chocolate Syrup", "Egg"]  # by index
    assert loaded.trials[1].duration_s == 3.25

    samples = session.scalars(
        sa.select(Sample).where(Sample.run_id == run_id).order_by(Sample.tick)
    ).all()
    assert [s.tick for s in samples] == [0, 1, 2]
    assert samples[2].ee_z_m == pytest.approx(0.2 + 2 / 3.0, abs=0)
    assert samples[1].input_active is False and samples[2].input_active is True
    np.testing.assert_array_equal(
        unpack_f32(samples[2].q_rad), (np.linspace(-1.0, 1.0, 7) + 2).astype(np.float32)
    )
    belief = unpack_f32(samples[0].belief, (samples[0].belief_n, samples[0].belief_g))
    assert belief.shape == (2, 3)
    np.testing.assert_allclose(belief.sum(), 1.0, rtol=1e-6)
    kinds = session.scalars(sa.select(Event.kind).order_by(Event.id)).all()
    assert kinds == ["estop", "watchdog"]


def test_participant_code_is_unique_per_study(session: Session) -> None:
    first = add_study_tree(session, name="one", codes=("P01",))
    add_study_tree(session, name="two", codes=("P01",))  # the same code in another study is fine
    with pytest.raises(sa.exc.IntegrityError), session.begin_nested():
        session.add(
            Participant(study=first.study, code="P01", condition_order=["shared"], position=1)
        )
        session.flush()
    codes = session.scalars(
        sa.select(Participant.code).where(Participant.study_id == first.study.id)
    ).all()
    assert codes == ["P01"]


def test_trial_success_prefers_the_coded_outcome_and_keeps_the_automatic_one(
    session: Session,
) -> None:
    run = add_study_tree(session).runs[0]
    add_trial(session, run, 0, auto_success=False, auto_failure_reason="dropped")
    coded = add_trial(session, run, 1, auto_success=False, auto_failure_reason="timeout")
    coded.coded_success = True
    coded_failure = add_trial(session, run, 2, auto_success=True)
    coded_failure.coded_success = False
    coded_failure.coded_failure_reason = "crushed"
    session.commit()
    session.expunge_all()

    by_index = {t.index: t for t in session.scalars(sa.select(Trial))}
    assert by_index[0].success is False and by_index[0].failure_reason == "dropped"
    assert by_index[1].success is True and by_index[1].failure_reason is None
    assert by_index[1].auto_success is False and by_index[1].auto_failure_reason == "timeout"
    assert by_index[2].success is False and by_index[2].failure_reason == "crushed"
    assert by_index[2].auto_success is True


def test_deleting_a_study_removes_its_runs_trials_and_samples(session: Session) -> None:
    run = add_study_tree(session).runs[0]
    add_trial(session, run, 0)
    row = sample_row(run.id, 0)
    session.execute(sa.insert(Sample), [{name: getattr(row, name) for name in SAMPLE_COLUMNS}])
    session.delete(run.participant.study)
    session.flush()
    for model in (Run, Trial, Sample):
        assert session.scalar(sa.select(sa.func.count()).select_from(model)) == 0


def test_run_status_outside_the_lifecycle_is_refused(session: Session) -> None:
    run = add_study_tree(session).runs[0]
    with pytest.raises(sa.exc.IntegrityError), session.begin_nested():
        run.status = "paused"
        session.flush()


def test_naive_datetime_is_refused(session: Session) -> None:
    run = add_study_tree(session).runs[0]
    with pytest.raises(sa.exc.StatementError, match="naive datetime"), session.begin_nested():
        run.started_at = datetime(2024, 5, 1, 10, 0)
        session.flush()


def test_pack_f32_is_little_endian_float32_row_major() -> None:
    belief = np.array([[0.1, 0.2, 0.7], [0.0, 0.5, 0.5]])
    data = pack_f32(belief)
    # Readable by any tool that knows the documented layout, whatever this machine's byte order.
    assert struct.unpack("<6f", data) == pytest.approx([0.1, 0.2, 0.7, 0.0, 0.5, 0.5], rel=1e-7)
    np.testing.assert_array_equal(unpack_f32(data, (2, 3)), belief.astype(np.float32))
