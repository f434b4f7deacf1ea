"""Results and exports of a study: the analysis JSON, its figures, streamed CSV/JSON exports."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Response, status
from fastapi.responses import StreamingResponse

from server import crud
from server.api.deps import Admin, Ctx, DbSession
from server.export import export_csv, export_json
from studies.analysis import analyze
from studies.figures import figure_svg

router = APIRouter(prefix="/studies/{study_id}", tags=["results"], dependencies=[Admin])


def _results(session: DbSession, study_id: int) -> dict[str, Any]:
    try:
        study = crud.get_study(session, study_id=study_id)
    except crud.NotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc
    spec = study.protocol_spec
    objects = [{"name": o["name"], "grasp": o["grasp"]} for o in spec["objects"]]
    summaries = crud.study_run_summaries(session, study_id=study_id)
    return analyze(summaries, objects=objects, conditions=tuple(spec["conditions"]))


@router.get("/results")
def results(study_id: int, session: DbSession) -> dict[str, Any]:
    """The results JSON (CONTRACTS.md §5) from the study's finished runs."""
    return _results(session, study_id)


@router.get("/figures/{kind}.svg", response_class=Response)
def figure(study_id: int, kind: Literal["metrics", "per_object"], session: DbSession) -> Response:
    svg = figure_svg(_results(session, study_id), kind)
    return Response(svg, media_type="image/svg+xml")


@router.get("/export/{kind}.{fmt}", response_class=StreamingResponse)
def export(
    study_id: int,
    kind: Literal["runs", "trials", "samples"],
    fmt: Literal["csv", "json"],
    session: DbSession,
    ctx: Ctx,
) -> StreamingResponse:
    """Streamed export (constant memory) with the columns of CONTRACTS.md §6."""
    try:
        crud.get_study(session, study_id=study_id)
    except crud.NotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc
    # The export reads on its own connection for as long as the client downloads.
    body = (export_csv if fmt == "csv" else export_json)(ctx.engine, study_id=study_id, kind=kind)
    media = "text/csv" if fmt == "csv" else "application/json"
    filename = f"study{study_id}_{kind}.{fmt}"
    return StreamingResponse(
        body,
        media_type=media,
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )
