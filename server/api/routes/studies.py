"""Studies: create from a protocol, list, one."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.api.deps import Admin, Ctx, DbSession
from server.api.schemas import StudyCreate, StudyPublic
from server.db import crud

router = APIRouter(prefix="/studies", tags=["studies"], dependencies=[Admin])


@router.post("", status_code=status.HTTP_201_CREATED)
def create_study(body: StudyCreate, session: DbSession, ctx: Ctx) -> StudyPublic:
    study = crud.create_study(session, name=body.name, protocol=ctx.protocol(body.protocol))
    session.commit()
    return crud.study_public(session, study)


@router.get("")
def list_studies(session: DbSession) -> list[StudyPublic]:
    return [crud.study_public(session, s) for s in crud.list_studies(session)]


@router.get("/{study_id}")
def get_study(study_id: int, session: DbSession) -> StudyPublic:
    return crud.study_public(session, crud.get_study(session, study_id=study_id))
