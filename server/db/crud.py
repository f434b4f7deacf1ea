"""Data access in small keyword-only functions, and the conversions to public schemas."""

from __future__ import annotations

import secrets
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session, selectinload

from riso_control.controller import ControllerConfig
from riso_control.scene import random_layout
from server.api import schemas
from server.context import layout_to_json
from server.db import models
from server.security import hash_token
from studies.analysis import RunSummary
from studies.protocol import Protocol
from studies.provenance import jsonable, study_provenance


class Conflict(Exception):
    """The request is well-formed but breaks the study's rules (HTTP 409)."""


class NotFound(Exception):
    """No such resource (HTTP 404)."""


#: Ids are 32-bit integer primary keys on PostgreSQL (and 64-bit on SQLite): a larger id in a URL
#: cannot exist, and sending it to the database fails with an overflow error (a 500) instead.
MAX_ID = 2**31 - 1


def _get(session: Session, model: type[Any], ident: int, what: str, **kwargs: Any) -> Any:
    found = session.get(model, ident, **kwargs) if 1 <= ident <= MAX_ID else None
    if found is None:
        raise NotFound(f"{what} {ident} not found")
    return found


def begin_write(session: Session) -> None:
    """Begin the session's transaction as a writer, before it reads anything.

    A request that reads and then writes on what it read (the next roster position, whether a
    participant has a run open) must not interleave with another such request: on SQLite the
    transaction begins IMMEDIATE (it takes the write lock first); on PostgreSQL the parent row is
    locked as well (``lock``).
    """
    if session.in_transaction():
        raise RuntimeError("begin_write must come before the transaction's first statement")
    session.connection(execution_options={"sqlite_begin": "IMMEDIATE"})


def lock(session: Session, row: Any, *relationships: str) -> None:
    """Lock ``row`` against other writers until the transaction ends (PostgreSQL's FOR UPDATE;
    SQLite has one writer at a time, see ``begin_write``) and read it and ``relationships``
    again: what another request committed before the lock was granted is seen."""
    session.refresh(row, with_for_update=True)
    if relationships:
        session.expire(row, list(relationships))


# --- studies ---------------------------------------------------------------------------------
def create_study(session: Session, *, name: str, protocol: Protocol) -> models.Study:
    study = models.Study(
        name=name,
        protocol=protocol.name,
        protocol_spec=protocol.as_dict(),
        provenance=study_provenance(protocol, protocol.conditions),
    )
    session.add(study)
    session.flush()
    return study


def get_study(session: Session, *, study_id: int) -> models.Study:
    study: models.Study = _get(session, models.Study, study_id, "study")
    return study


def list_studies(session: Session) -> list[models.Study]:
    return list(session.scalars(sa.select(models.Study).order_by(models.Study.id)))


def study_public(session: Session, study: models.Study) -> schemas.StudyPublic:
    spec = study.protocol_spec
    count = session.scalar(
        sa.select(sa.func.count()).where(models.Participant.study_id == study.id)
    )
    return schemas.StudyPublic(
        id=study.id,
        name=study.name,
        protocol=study.protocol,
        conditions=list(spec["conditions"]),
        objects=[{"name": o["name"], "grasp": o["grasp"]} for o in spec["objects"]],
        alpha=float(spec["alpha"]),
        beta=float(spec["beta"]),
        spec=spec,
        created_at=study.created_at,
        participants=int(count or 0),
    )


# --- participants ----------------------------------------------------------------------------
def create_participant(
    session: Session, *, study: models.Study, code: str, protocol: Protocol
) -> models.Participant:
    # The study's row is the roster's lock: two participants added at once (two dashboards,
    # two stations) must not both take the same position, or both pass the code check.
    lock(session, study, "participants")
    # Codes that differ only in case are one participant typed twice (p01 for P01), not two
    # people: refused as the same code. Codes are ASCII (the schema's pattern), so lower() is
    # the same on SQLite and PostgreSQL.
    existing = session.scalar(
        sa.select(models.Participant.code).where(
            models.Participant.study_id == study.id,
            sa.func.lower(models.Participant.code) == code.lower(),
        )
    )
    if existing is not None:
        same = "" if existing == code else f" as {existing!r}"
        raise Conflict(f"participant code {code!r} is already in this study{same}")
    position = int(
        session.scalar(sa.select(sa.func.count()).where(models.Participant.study_id == study.id))
        or 0
    )
    participant = models.Participant(
        study_id=study.id,
        code=code,
        position=position,
        condition_order=list(protocol.condition_order(position)),
    )
    session.add(participant)
    session.flush()
    return participant


def get_participant(session: Session, *, participant_id: int) -> models.Participant:
    p: models.Participant = _get(session, models.Participant, participant_id, "participant")
    return p


def next_condition(participant: models.Participant) -> str | None:
    """The first condition in the participant's order without a finished run."""
    done = {r.condition for r in participant.runs if r.status == "finished"}
    for condition in participant.condition_order:
        if condition not in done:
            return str(condition)
    return None


def participant_public(p: models.Participant) -> schemas.ParticipantPublic:
    return schemas.ParticipantPublic(
        id=p.id,
        study_id=p.study_id,
        code=p.code,
        position=p.position,
        condition_order=list(p.condition_order),
        next_condition=next_condition(p),
        runs=[r.id for r in p.runs],
    )


# --- runs ------------------------------------------------------------------------------------
def create_run(
    session: Session,
    *,
    participant: models.Participant,
    condition: str,
    protocol: Protocol,
    seed: int | None,
    station: str = "",
    replacing: models.Run | None = None,
) -> tuple[models.Run, str]:
    """A new run that keeps the counterbalanced order; returns it with its operator token.

    Args:
        replacing: the interrupted or aborted run this one restarts (``POST /runs/{id}/restart``);
            any other run of the participant that is not over refuses the new one.
    """
    # The participant's row is the lock of its runs: two requests at once must not both see no
    # open run and both create one.
    lock(session, participant, "runs")
    expected = next_condition(participant)
    if expected is None:
        raise Conflict("this participant has finished every condition")
    if condition != expected:
        raise Conflict(
            f"counterbalancing: participant {participant.code} does {expected!r} next "
            f"(order {list(participant.condition_order)}), not {condition!r}"
        )
    # An interrupted run is not over either: it resumes (start) or is restarted, never both;
    # a new run beside it would give the participant two runs of one condition.
    open_runs = [
        r
        for r in participant.runs
        if r is not replacing
        and (
            r.status in ("ready", "running")
            or (r.status == "interrupted" and restarted_as(session, r.id) is None)
        )
    ]
    if open_runs:
        run_open = open_runs[0]
        hint = "; start it to resume it, or restart it" if run_open.status == "interrupted" else ""
        raise Conflict(f"run {run_open.id} of this participant is {run_open.status}{hint}")
    run_seed = seed if seed is not None else secrets.randbelow(2**31)
    layout = random_layout(protocol.catalog(), run_seed)
    token = secrets.token_urlsafe(24)
    run = models.Run(
        participant_id=participant.id,
        condition=condition,
        status="ready",
        seed=run_seed,
        layout=layout_to_json(layout),
        operator_token_hash=hash_token(token),
        n_objects=len(protocol.objects),
        station=station,
    )
    session.add(run)
    session.flush()
    return run, token


def record_lost_ticks(session: Session, run: models.Run, ranges: Sequence[tuple[int, int]]) -> None:
    """Puts ticks that could be kept nowhere on record: a ``lost`` gap per inclusive range (one
    already on record is not doubled), and the run incomplete."""
    known = {(g.first_tick, g.last_tick) for g in run.gaps if g.kind == "lost"}
    for first, last in ranges:
        if (first, last) not in known:
            session.add(
                models.RunGap(
                    run_id=run.id,
                    kind="lost",
                    first_tick=first,
                    last_tick=last,
                    reason="samples could be stored neither in the database nor in the spool",
                )
            )
    if ranges:
        run.data_complete = False


def restarted_as(session: Session, run_id: int) -> int | None:
    """The run that replaced ``run_id`` through ``POST /runs/{id}/restart``, if any.

    The old run keeps its status as a record, so the "restarted" event is what says it was
    replaced: resuming it as well would give the participant two runs of one condition.
    """
    data = session.scalar(
        sa.select(models.Event.data)
        .where(models.Event.run_id == run_id, models.Event.kind == "restarted")
        .limit(1)
    )
    return None if data is None else int(data["new_run"])


def get_run(session: Session, *, run_id: int) -> models.Run:
    run: models.Run = _get(
        session, models.Run, run_id, "run", options=[selectinload(models.Run.trials)]
    )
    return run


def run_by_token_hash(session: Session, *, token_hash: str) -> models.Run | None:
    return session.scalar(sa.select(models.Run).where(models.Run.operator_token_hash == token_hash))


def trial_public(t: models.Trial) -> schemas.TrialPublic:
    return schemas.TrialPublic(
        id=t.id,
        run_id=t.run_id,
        index=t.index,
        object=t.object,
        grasp=t.grasp,
        inferred_grasp=t.inferred_grasp,
        started_t_s=t.started_t_s,
        ended_t_s=t.ended_t_s,
        auto_success=t.auto_success,
        auto_failure_reason=t.auto_failure_reason,
        coded_success=t.coded_success,
        coded_failure_reason=t.coded_failure_reason,
        success=t.success,
        failure_reason=t.failure_reason,
        note=t.note,
        duration_s=t.duration_s,
        distance_m=t.distance_m,
        input_time_s=t.input_time_s,
        items_delivered=t.items_delivered,
    )


def run_public(run: models.Run) -> schemas.RunPublic:
    participant = run.participant
    return schemas.RunPublic(
        id=run.id,
        participant_id=run.participant_id,
        participant=participant.code,
        study_id=participant.study_id,
        condition=run.condition,
        status=run.status,
        seed=run.seed,
        layout=list(run.layout),
        simulated=run.simulated,
        created_at=run.created_at,
        started_at=run.started_at,
        finished_at=run.finished_at,
        n_objects=run.n_objects,
        next_object_index=run.next_object_index,
        metrics=schemas.Metrics(
            success=run.success,
            grasp_time_s=run.grasp_time_s,
            grasp_distance_m=run.grasp_distance_m,
            input_time_s=run.input_time_s,
        ),
        trials=[trial_public(t) for t in run.trials],
        station=run.station,
        data_complete=run.data_complete,
        loop_overruns=run.loop_overruns,
        loop_dt_max_s=run.loop_dt_max_s,
        gaps=[
            schemas.RunGapPublic(
                kind=g.kind,
                first_tick=g.first_tick,
                last_tick=g.last_tick,
                started_unix_s=g.started_unix_s,
                ended_unix_s=g.ended_unix_s,
                reason=g.reason,
            )
            for g in run.gaps
        ],
    )


def update_trial(
    session: Session, *, trial_id: int, success: bool | None, failure_reason: str | None,
    note: str | None
) -> models.Trial:  # fmt: skip
    trial: models.Trial = _get(session, models.Trial, trial_id, "trial")
    if success is None and failure_reason is not None:
        # A reason alone recodes why a failed trial failed; a trial that succeeded has none.
        if trial.success:
            raise Conflict(
                f'trial {trial_id} succeeded: a failure reason needs "success": false with it'
            )
        success = False
    if success is not None:
        trial.coded_success = success
        trial.coded_failure_reason = None if success else (failure_reason or "coded_failure")
    if note is not None:
        trial.note = note
    run = trial.run
    if success is not None and run.success is not None:
        # The run's own success (GET /runs/{id}, runs export) follows the coding, as the
        # results do: objects delivered, by the outcome that counts, over the objects.
        run.success = run_success(run.trials, run.n_objects)
    session.flush()
    return trial


def run_success(trials: Sequence[models.Trial], n_objects: int) -> float:
    """A run's success rate: the objects some trial delivered (the coding counts), over all."""
    delivered = {t.object for t in trials if t.success and t.object}
    return min(len(delivered), n_objects) / max(n_objects, 1)


def _finished_runs(study_id: int, *, complete: bool) -> sa.Select[models.Run]:
    """A study's finished runs with all their samples stored, or (``complete=False``) those a
    storage fault lost ticks of, in roster order."""
    whole = (
        models.Run.data_complete.is_not(False) if complete else models.Run.data_complete.is_(False)
    )
    return (
        sa.select(models.Run)
        .join(models.Participant)
        .where(models.Participant.study_id == study_id, models.Run.status == "finished", whole)
        .options(selectinload(models.Run.participant))
        .order_by(models.Participant.position, models.Run.id)
    )


def study_incomplete_runs(session: Session, *, study_id: int) -> list[models.Run]:
    """Finished runs of a study whose samples are not all stored (``data_complete`` false: a
    storage fault lost ticks): the results leave them out rather than count part of a run."""
    query = _finished_runs(study_id, complete=False).options(selectinload(models.Run.gaps))
    return list(session.scalars(query))


def study_run_summaries(session: Session, *, study_id: int) -> list[RunSummary]:
    """Finished runs of a study with all their samples, as the analysis wants them (the
    experimenter's coding counts)."""
    query = _finished_runs(study_id, complete=True).options(selectinload(models.Run.trials))
    runs = session.scalars(query).all()
    summaries: dict[tuple[str, str], RunSummary] = {}
    for run in runs:
        per_object: dict[str, bool] = {}
        for t in run.trials:
            if t.object:
                per_object[t.object] = per_object.get(t.object, False) or bool(t.success)
        n_success = sum(per_object.values())
        # Keep the latest finished run per participant and condition (a restarted run replaces).
        summaries[(run.participant.code, run.condition)] = RunSummary(
            participant=run.participant.code,
            condition=run.condition,
            success=n_success / max(run.n_objects, 1),
            grasp_time_s=float(run.grasp_time_s or 0.0),
            grasp_distance_m=float(run.grasp_distance_m or 0.0),
            input_time_s=float(run.input_time_s or 0.0),
            per_object=per_object,
        )
    return list(summaries.values())


def record_run_provenance(
    run: models.Run, protocol: Protocol, *, controller: ControllerConfig | None = None
) -> None:
    """Stores on the run what is about to run it (the code may have changed since creation).

    Args:
        controller: The configuration the run really uses, when it is not the protocol's own
            (a rig's limits bound it on the hardware backend).
    """
    provenance = study_provenance(protocol, (run.condition,))
    if controller is not None:
        provenance["controller"] = {run.condition: jsonable(controller)}
    run.provenance = provenance


def study_results_provenance(session: Session, *, study: models.Study) -> dict[str, Any] | None:
    """The results JSON's ``provenance``: the study's, plus the code each finished run used.

    ``None`` for a study created before provenance was recorded.
    """
    if study.provenance is None:
        return None
    runs = session.execute(
        sa.select(models.Run.id, models.Run.condition, models.Run.provenance)
        .join(models.Participant)
        .where(models.Participant.study_id == study.id, models.Run.status == "finished")
        .order_by(models.Participant.position, models.Run.id)
    ).all()
    per_run: list[dict[str, Any]] = []
    for run_id, condition, prov in runs:
        prov = prov or {}
        per_run.append(
            {
                "run_id": run_id,
                "condition": condition,
                "code": prov.get("code"),
                "protocol_sha256": (prov.get("protocol") or {}).get("sha256"),
                "operator_model_sha256": (prov.get("operator_model") or {}).get("sha256"),
            }
        )
    return {**study.provenance, "runs": per_run}


def record_event(
    session: Session, *, run_id: int | None, kind: str, data: dict[str, Any], t_s: float | None
) -> None:
    session.add(models.Event(run_id=run_id, kind=kind, data=data, t_s=t_s))
