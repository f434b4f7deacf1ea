"""Runs: create (keeping the counterbalanced order), start, finish, simulate, live state."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, status

from server.api.deps import Admin, Ctx, DbSession
from server.api.schemas import RunCreate, RunCreated, RunPublic, StateMessage
from server.api.state_message import state_message
from server.db import crud
from server.loop import run_control

router = APIRouter(tags=["runs"], dependencies=[Admin])


@router.post("/participants/{participant_id}/runs", status_code=status.HTTP_201_CREATED)
def create_run(participant_id: int, body: RunCreate, session: DbSession, ctx: Ctx) -> RunCreated:
    crud.begin_write(session)
    participant = crud.get_participant(session, participant_id=participant_id)
    protocol = ctx.protocol(participant.study.protocol)
    run, token = crud.create_run(
        session, participant=participant, condition=body.condition, protocol=protocol,
        seed=body.seed, station=ctx.station,
    )  # fmt: skip
    session.commit()
    run = crud.get_run(session, run_id=run.id)
    return RunCreated(**crud.run_public(run).model_dump(), operator_token=token)


@router.get("/runs/{run_id}")
def get_run(run_id: int, session: DbSession) -> RunPublic:
    return crud.run_public(crud.get_run(session, run_id=run_id))


def _lifecycle(run_id: int, session: DbSession, ctx: Ctx, action: str) -> RunPublic:
    run = crud.get_run(session, run_id=run_id)
    if action == "start":
        run_control.start_run(ctx, session, run)
    elif action == "finish":
        run_control.finish_run(ctx, session, run)
    elif action == "abort":
        run_control.finish_run(ctx, session, run, abort=True)
    else:
        run_control.simulate_run(ctx, session, run)
    session.expire_all()
    return crud.run_public(crud.get_run(session, run_id=run_id))


@router.post("/runs/{run_id}/start")
def start_run(run_id: int, session: DbSession, ctx: Ctx) -> RunPublic:
    return _lifecycle(run_id, session, ctx, "start")


@router.post("/runs/{run_id}/finish")
def finish_run(run_id: int, session: DbSession, ctx: Ctx) -> RunPublic:
    """End the run and compute its metrics from the recorded samples."""
    return _lifecycle(run_id, session, ctx, "finish")


@router.post("/runs/{run_id}/abort")
def abort_run(run_id: int, session: DbSession, ctx: Ctx) -> RunPublic:
    return _lifecycle(run_id, session, ctx, "abort")


@router.post("/runs/{run_id}/restart", status_code=status.HTTP_201_CREATED)
def restart_run(run_id: int, session: DbSession, ctx: Ctx) -> RunCreated:
    """A new run of the same condition replacing an interrupted or aborted one (kept on record).

    To resume an interrupted run at its next object instead, ``POST /runs/{id}/start`` it.
    """
    run = crud.get_run(session, run_id=run_id)
    new_run, token = run_control.restart_run(ctx, session, run)
    fresh = crud.get_run(session, run_id=new_run.id)
    return RunCreated(**crud.run_public(fresh).model_dump(), operator_token=token)


@router.post("/runs/{run_id}/simulate")
def simulate_run(run_id: int, session: DbSession, ctx: Ctx) -> RunPublic:
    """Sim backend only: a simulated operator performs the whole run, as fast as possible."""
    return _lifecycle(run_id, session, ctx, "simulate")


@router.get("/runs/{run_id}/state")
def run_state(run_id: int, session: DbSession, ctx: Ctx) -> StateMessage:
    """The latest state message of the run's loop (the operator WebSocket's ``state``)."""
    crud.get_run(session, run_id=run_id)
    view = ctx.loop.view
    if view.run_id != run_id:
        raise HTTPException(status.HTTP_409_CONFLICT, f"run {run_id} is not loaded on the robot")
    return state_message(view)


@router.get("/loop")
def loop_status(ctx: Ctx) -> dict[str, Any]:
    """What the control loop is doing, and its timing so far."""
    loop = ctx.loop
    devs = sorted(loop.stats.deviations_s)
    p99 = devs[int(0.99 * (len(devs) - 1))] * 1e3 if devs else None
    return {
        "run_id": loop.active_run_id,
        "run_status": loop.active_status,
        "ticks": loop.stats.ticks,
        "overruns": loop.stats.overruns,
        "p99_deviation_ms": p99,
        "estop": loop.station.controller.estop,
        "console_connected": loop.console_connected,
        "station": ctx.station,
        "alerts": list(ctx.writer.alerts),
    }
