"""Console links: re-issue a run's operator token, and tell a refused console why.

A run's console link carries its operator token, shown once when the run is created. When the
dashboard tab that showed it is gone, the experimenter re-issues the link: a fresh token whose
hash replaces the old one, so the old link is refused from then on, and every socket still open
on it is closed before the request returns (``server.api.routes.operator_ws``).

The operator socket refuses a bad token before its handshake, which a browser cannot tell from a
server that is down; ``link-status`` lets the console say "this run has finished" and stop
retrying instead of retrying forever. It needs the operator token itself, not the admin token, and
tells its holder only the status of the run that token opens.
"""

from __future__ import annotations

import contextlib
import secrets

from fastapi import APIRouter, HTTPException, status

from server.api.deps import Admin, Ctx, DbSession
from server.api.schemas import LinkStatus, LinkStatusQuery, RunCreated
from server.db import crud
from server.loop import run_control
from server.security import hash_token

router = APIRouter(tags=["console links"])
#: Outside ``/api`` (where every route needs the admin token), beside the ``/console`` page that
#: asks it: the operator token is its credential.
page_router = APIRouter(tags=["console links"])


@router.post("/runs/{run_id}/operator-token", dependencies=[Admin])
def reissue_operator_token(run_id: int, session: DbSession, ctx: Ctx) -> RunCreated:
    """A fresh console link for a ready or running run; the previous link stops working, and
    its open sockets with it."""
    run = crud.get_run(session, run_id=run_id)
    # Only the run's station holds its open consoles: a link re-issued elsewhere would leave the
    # old one driving the arm there.
    run_control.own_station(ctx, run, "re-issue its console link")
    if run.status not in ("ready", "running"):
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"run {run_id} is {run.status}: only a ready or running run has a console link",
        )
    token = secrets.token_urlsafe(24)
    old_hash = run.operator_token_hash
    run.operator_token_hash = hash_token(token)
    session.commit()
    for link in ctx.links.replace(old_hash):
        # Out of the loop now (its input is gone from the next tick), closed right after.
        if link.console_id is not None:
            ctx.loop.close_console(link.console_id)
        if link.wake is not None:
            with contextlib.suppress(RuntimeError):  # the server's event loop is stopping
                link.wake()
    fresh = crud.get_run(session, run_id=run_id)
    return RunCreated(**crud.run_public(fresh).model_dump(), operator_token=token)


@page_router.post("/console/link-status")
def link_status(body: LinkStatusQuery, ctx: Ctx) -> LinkStatus:
    """The status of the run a console link opens (the operator token is the credential)."""
    with ctx.sessions() as session:
        run = crud.run_by_token_hash(session, token_hash=hash_token(body.token))
        if run is None:
            return LinkStatus(status="invalid")
        return LinkStatus.model_validate({"status": run.status})
