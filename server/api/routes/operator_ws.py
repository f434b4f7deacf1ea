"""The operator WebSocket (CONTRACTS.md §4): gamepad snapshots in, state out at ≥ 30 Hz.

Only a run's own operator token opens it, and only while that run is ready or running. A frame
that is malformed gets an ``error`` reply and changes nothing; frames beyond the size and rate
limits are refused the same way.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from riso_control.input_mapping import GamepadSnapshot
from server import crud
from server.context import ServerContext
from server.schemas import ControlFrame, GamepadFrame
from server.security import hash_token
from server.state_message import state_message

log = logging.getLogger(__name__)
router = APIRouter()

STATE_HZ = 50.0
MAX_FRAME_BYTES = 4096
#: More than this many frames in one second is not a gamepad: the excess is refused.
MAX_FRAMES_PER_S = 240
CLOSE_UNAUTHORISED = 4401


def _run_for_token(ctx: ServerContext, token: str | None) -> int | None:
    if not token or len(token) > 200:
        return None
    with ctx.sessions() as session:
        run = crud.run_by_token_hash(session, token_hash=hash_token(token))
        if run is None or run.status not in ("ready", "running"):
            return None
        return run.id


def _error(detail: str) -> str:
    return json.dumps({"type": "error", "detail": detail})


@router.websocket("/ws/operator")
async def operator_socket(websocket: WebSocket) -> None:
    ctx: ServerContext = websocket.app.state.ctx
    run_id = await asyncio.to_thread(_run_for_token, ctx, websocket.query_params.get("token"))
    if run_id is None:
        await websocket.close(code=CLOSE_UNAUTHORISED, reason="invalid or expired operator token")
        return
    await websocket.accept()
    loop = ctx.loop
    loop.set_console(connected=True, visible=True, gamepad=True)
    sender = asyncio.create_task(_send_states(websocket, ctx, run_id))
    window_start = time.monotonic()
    frames_in_window = 0
    try:
        while True:
            # Not receive_text(): a binary frame made it raise KeyError('text'), which killed the
            # socket (and with it the operator's session) instead of getting an error reply.
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                raise WebSocketDisconnect(message.get("code", 1000), message.get("reason"))
            now = time.monotonic()
            if now - window_start >= 1.0:
                window_start, frames_in_window = now, 0
            frames_in_window += 1
            text = message.get("text")
            if not isinstance(text, str):
                await websocket.send_text(_error("binary frames are not accepted: send JSON text"))
                continue
            # The limit is in bytes: 4096 characters of non-ASCII text are up to 16 KiB.
            if len(text) > MAX_FRAME_BYTES or len(text.encode("utf-8")) > MAX_FRAME_BYTES:
                await websocket.send_text(_error(f"frame larger than {MAX_FRAME_BYTES} bytes"))
                continue
            if frames_in_window > MAX_FRAMES_PER_S:
                # An e-stop is honoured even beyond the rate limit: it can only make the arm
                # safer, and a console in trouble may well be flooding the socket.
                if _is_estop(text):
                    ctx.loop.estop("console")
                    continue
                await websocket.send_text(_error("rate limit: too many frames per second"))
                continue
            reply = _handle_frame(ctx, run_id, text)
            if reply is not None:
                await websocket.send_text(reply)
    except WebSocketDisconnect:
        pass
    finally:
        # The socket is gone: the watchdog stops the arm at once, not after the input timeout.
        loop.set_console(connected=False)
        # A console that reconnects within the input timeout must not replay its old stick.
        loop.clear_input()
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender


def _is_estop(text: str) -> bool:
    """Whether a frame (already within the size limit) is a valid ``estop`` frame."""
    try:
        data = json.loads(text)
        return isinstance(data, dict) and ControlFrame.model_validate(data).type == "estop"
    except (ValueError, RecursionError, ValidationError):
        return False


def _handle_frame(ctx: ServerContext, run_id: int, text: str) -> str | None:
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        return _error("not JSON")
    if not isinstance(data, dict):
        return _error("a frame must be a JSON object")
    kind = data.get("type")
    try:
        if kind == "gamepad":
            frame = GamepadFrame.model_validate(data)
            snapshot = GamepadSnapshot.parse(frame.axes, frame.buttons)
            ctx.loop.submit_input(run_id, snapshot, frame.seq)
            return None
        control = ControlFrame.model_validate(data)
    except (ValidationError, ValueError) as exc:
        return _error(_short(exc))
    if control.type == "estop":
        ctx.loop.estop("console")
    elif control.type == "status":
        ctx.loop.set_console(visible=control.visible, gamepad=control.gamepad_connected)
    elif control.type == "ping":
        return json.dumps({"type": "pong", "t_ms": control.t_ms})
    return None


def _short(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        return f"{where}: {first.get('msg', 'invalid')}" if where else str(first.get("msg"))
    return str(exc)


async def _send_states(websocket: WebSocket, ctx: ServerContext, run_id: int) -> None:
    period = 1.0 / STATE_HZ
    while True:
        view = ctx.loop.view
        if view.run_id == run_id or view.run_id is None:
            message = state_message(view).model_dump_json()
            await websocket.send_text(message)
        await asyncio.sleep(period)
