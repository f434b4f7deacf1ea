"""Participants: the roster of a study, each with a counterbalanced condition order."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.api.deps import Admin, Ctx, DbSession
from server.api.schemas import ParticipantCreate, ParticipantPublic
from server.db import crud

router = APIRouter(tags=["participants"], dependencies=[Admin])


@router.post("/studies/{study_id}/participants", status_code=status.HTTP_201_CREATED)
def create_participant(
    study_id: int, body: ParticipantCreate, session: DbSession, ctx: Ctx
) -> ParticipantPublic:
    crud.begin_write(session)
    study = crud.get_study(session, study_id=study_id)
    participant = crud.create_participant(
        session, study=study, code=body.code, protocol=ctx.protocol(study.protocol)
    )
    session.commit()
    session.refresh(participant)
    return crud.participant_public(participant)


@router.get("/studies/{study_id}/participants")
def list_participants(study_id: int, session: DbSession) -> list[ParticipantPublic]:
    study = crud.get_study(session, study_id=study_id)
    return [crud.participant_public(p) for p in study.participants]


@router.get("/participants/{participant_id}")
def get_participant(participant_id: int, session: DbSession) -> ParticipantPublic:
    return crud.participant_public(crud.get_participant(session, participant_id=participant_id))
