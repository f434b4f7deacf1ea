"""The e-stop: latched from any source, cleared only by an explicit reset."""

from __future__ import annotations

from fastapi import APIRouter

from server.api.deps import Admin, Ctx
from server.api.schemas import EstopRequest

router = APIRouter(prefix="/estop", tags=["safety"], dependencies=[Admin])


@router.post("")
def estop(body: EstopRequest, ctx: Ctx) -> dict[str, bool]:
    # Any source latches (an e-stop is never refused for its label), but the label goes into the
    # server log: one with control characters (a newline forges log lines) is logged escaped.
    source = body.source if body.source.isprintable() else ascii(body.source)
    ctx.loop.estop(source)
    return {"estop": True}


@router.post("/reset")
def reset_estop(ctx: Ctx) -> dict[str, bool]:
    ctx.loop.reset_estop("dashboard")
    return {"estop": False}
