"""Results and exports of a study: the analysis JSON, its figures, streamed CSV/JSON exports."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Response
from fastapi.responses import StreamingResponse

from server.api.deps import Admin, Ctx, DbSession
from server.db import crud
from server.db.export_process import export_in_child
from studies.analysis import RunSummary, analyze
from studies.figures import figure_svg

router = APIRouter(prefix="/studies/{study_id}", tags=["results"], dependencies=[Admin])


def _results(session: DbSession, study_id: int) -> dict[str, Any]:
    study = crud.get_study(session, study_id=study_id)
    spec = study.protocol_spec
    objects = [{"name": o["name"], "grasp": o["grasp"]} for o in spec["objects"]]
    summaries = crud.study_run_summaries(session, study_id=study_id)
    incomplete = [
        {
            "run": run.id,
            "participant": run.participant.code,
            "condition": run.condition,
            "missing_ticks": sorted(
                [g.first_tick, g.last_tick] for g in run.gaps if g.kind == "lost"
            ),
        }
        for run in crud.study_incomplete_runs(session, study_id=study_id)
    ]
    conditions = tuple(spec["conditions"])
    results = analyze(summaries, objects=objects, conditions=conditions)
    results["provenance"] = crud.study_results_provenance(session, study=study)
    results["partial"] = _partial_participants(summaries, conditions, incomplete)
    # Additions to the contract's JSON, as "partial" is: finished runs left out because a
    # storage fault lost some of their ticks (their metrics would come from part of the run).
    results["incomplete_runs"] = incomplete
    return results


def _partial_participants(
    summaries: list[RunSummary], conditions: tuple[str, ...], incomplete: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Participants with a complete finished run in some but not every condition (an addition
    to the contract's JSON): the paired tests leave them out, and the page says so with the
    reason."""
    done: dict[str, list[str]] = {}
    for s in summaries:
        done.setdefault(s.participant, []).append(s.condition)
    lost: dict[tuple[str, str], int] = {
        (r["participant"], r["condition"]): r["run"] for r in incomplete
    }
    for code, _condition in lost:
        done.setdefault(code, [])
    partial = []
    for code, have in done.items():
        missing = [c for c in conditions if c not in have]
        if missing:
            reasons = [
                f"run {lost[(code, c)]} ({c}) lost ticks to a storage fault"
                for c in missing
                if (code, c) in lost
            ]
            partial.append(
                {
                    "participant": code,
                    "finished": [c for c in conditions if c in have],
                    "missing": missing,
                    "reason": "; ".join(reasons)
                    + ("; " if reasons else "")
                    + f"no complete finished {' or '.join(missing)} run: a paired test needs both",
                }
            )
    return partial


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
    fmt: Literal["csv", "json", "parquet"],
    session: DbSession,
    ctx: Ctx,
) -> StreamingResponse:
    """Streamed export (constant memory) with the columns of CONTRACTS.md §6, as CSV, JSON
    or Parquet (for pandas and R)."""
    crud.get_study(session, study_id=study_id)
    # A child process reads on its own connection for as long as the client downloads, so
    # that the formatting never holds the control loop's interpreter (export_process).
    body = export_in_child(ctx.engine, study_id=study_id, kind=kind, fmt=fmt)
    media = {
        "csv": "text/csv",
        "json": "application/json",
        "parquet": "application/vnd.apache.parquet",
    }[fmt]
    filename = f"study{study_id}_{kind}.{fmt}"
    return StreamingResponse(
        body,
        media_type=media,
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )
