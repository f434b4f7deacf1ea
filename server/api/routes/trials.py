"""Trials: the experimenter's coding of an outcome (the automatic one is kept beside it)."""

from __future__ import annotations

from fastapi import APIRouter

from server.api.deps import Admin, DbSession
from server.api.schemas import TrialPublic, TrialUpdate
from server.db import crud

router = APIRouter(prefix="/trials", tags=["trials"], dependencies=[Admin])


@router.patch("/{trial_id}")
def update_trial(trial_id: int, body: TrialUpdate, session: DbSession) -> TrialPublic:
    trial = crud.update_trial(
        session,
        trial_id=trial_id,
        success=body.success,
        failure_reason=body.failure_reason,
        note=body.note,
    )
    crud.record_event(
        session,
        run_id=trial.run_id,
        kind="annotation",
        data={"trial": trial.index, **body.model_dump(exclude_none=True)},
        t_s=None,
    )
    session.commit()
    return crud.trial_public(trial)
