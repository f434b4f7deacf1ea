"""GET /api/scene: the station's table and bin, for the dashboard's setup sheet.

The same shape the console gets as its socket's first message (``SceneMessage``), so that every
page draws the scene the station's runs really use (``riso_control.scene``), never a copy.
"""

from __future__ import annotations

from fastapi import APIRouter

from server.api.deps import Admin, Ctx
from server.api.schemas import SceneMessage

router = APIRouter(tags=["scene"], dependencies=[Admin])


@router.get("/scene")
def scene(ctx: Ctx) -> SceneMessage:
    return SceneMessage.from_geometry(ctx.scene)
