"""The operator WebSocket (CONTRACTS.md §4): gamepad snapshots in, state out at ≥ 30 Hz.

Only a run's own operator token opens it, only while that run is ready or running on this
station, only from this server's own pages (the ``Origin`` check) and only up to
``max_sockets_per_run`` sockets per run. A frame that is malformed gets an ``error`` reply and
changes nothing; frames beyond the size and rate limits are refused the same way.

Each socket has its own console state, and a run has one controlling socket: the first one
opened; later ones are viewers (state, never control) until they send ``{"type": "takeover"}``,
and the socket that lost control is told with a ``control`` message. When the controlling socket
closes, the run's oldest other socket takes control, so closing one tab never freezes another.

Re-issuing a run's console link (``POST /api/runs/{id}/operator-token``) ends every socket
still open on the old link: the request itself removes their consoles from the loop (so from
the next tick the old link's input is gone) and wakes each socket, which closes with
:data:`CLOSE_LINK_REPLACED` and ``this link was replaced``; the console shows that as final.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from urllib.parse import urlsplit

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from riso_control.input_mapping import GamepadSnapshot
from server.api.deps import Ctx
from server.api.schemas import ControlFrame, ControlMessage, GamepadFrame, SceneMessage
from server.api.state_message import state_message
from server.context import ServerContext
from server.db import crud
from server.security import (
    CLOSE_LINK_REPLACED,
    LINK_REPLACED_REASON,
    OpenLink,
    hash_token,
)

log = logging.getLogger(__name__)
router = APIRouter()

STATE_HZ = 50.0
MAX_FRAME_BYTES = 4096
#: More than this many frames in one second is not a gamepad: the excess is refused.
MAX_FRAMES_PER_S = 240
CLOSE_UNAUTHORISED = 4401
CLOSE_FORBIDDEN_ORIGIN = 4403
CLOSE_TOO_MANY = 4429


def _run_for_token(ctx: ServerContext, token: str | None) -> int | None:
    if not token or len(token) > 200:
        return None
    with ctx.sessions() as session:
        run = crud.run_by_token_hash(session, token_hash=hash_token(token))
        if run is None or run.status not in ("ready", "running"):
            return None
        # Another station's run is driven from that station's server, never from this one.
        if run.station not in ("", ctx.station):
            return None
        return run.id


def _origin_allowed(websocket: WebSocket, ctx: ServerContext) -> bool:
    """A browser always sends ``Origin``: it must be this server's own (or a configured one),
    so that no other web page a participant opens can drive the arm with a leaked token.
    A client that sends none is not a browser page and still needs the token."""
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    origin = origin.rstrip("/")
    if origin in ctx.settings.extra_origins():
        return True
    host = websocket.headers.get("host", "")
    return bool(host) and urlsplit(origin).netloc.lower() == host.lower()


def _control(role: str, reason: str) -> str:
    return ControlMessage(role=role, reason=reason).model_dump_json()


def _error(detail: str) -> str:
    return json.dumps({"type": "error", "detail": detail})


@router.websocket("/ws/operator")
async def operator_socket(websocket: WebSocket, ctx: Ctx) -> None:
    token = websocket.query_params.get("token")
    if not token or len(token) > 200:
        await websocket.close(code=CLOSE_UNAUTHORISED, reason="invalid or expired operator token")
        return
    # Registered before the token is checked (see server.security.OpenLinks).
    link = ctx.links.open(hash_token(token))
    try:
        await _operator_session(websocket, ctx, token, link)
    finally:
        ctx.links.close(link)


async def _operator_session(
    websocket: WebSocket, ctx: ServerContext, token: str, link: OpenLink
) -> None:
    run_id = await asyncio.to_thread(_run_for_token, ctx, token)
    if run_id is None:
        await websocket.close(code=CLOSE_UNAUTHORISED, reason="invalid or expired operator token")
        return
    if not _origin_allowed(websocket, ctx):
        await websocket.close(code=CLOSE_FORBIDDEN_ORIGIN, reason="origin not allowed")
        return
    loop = ctx.loop
    if loop.sockets_of_run(run_id) >= ctx.settings.max_sockets_per_run:
        await websocket.close(code=CLOSE_TOO_MANY, reason="too many consoles open for this run")
        return
    await websocket.accept()
    console_id = loop.open_console(run_id)
    replaced = asyncio.Event()
    event_loop = asyncio.get_running_loop()

    def wake() -> None:
        event_loop.call_soon_threadsafe(replaced.set)

    if not ctx.links.attach(link, console_id, wake):
        # The link was re-issued while this socket opened.
        loop.close_console(console_id)
        await websocket.close(code=CLOSE_LINK_REPLACED, reason=LINK_REPLACED_REASON)
        return
    sender = asyncio.create_task(_send_states(websocket, ctx, run_id, console_id))
    closer = asyncio.create_task(_close_when_replaced(websocket, replaced))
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
            if link.replaced:
                continue  # the old link applies nothing more; its socket is closing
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
            reply = _handle_frame(ctx, run_id, console_id, text)
            if reply is not None:
                await websocket.send_text(reply)
    except WebSocketDisconnect:
        pass
    finally:
        # The socket is gone: its input is forgotten at once (a console that reconnects within
        # the input timeout must not replay its old stick), and if it was in control the run's
        # next open tab takes over; with none left the watchdog holds the arm.
        loop.close_console(console_id)
        for task in (sender, closer):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task


async def _close_when_replaced(websocket: WebSocket, replaced: asyncio.Event) -> None:
    """Close the socket as soon as its link is re-issued (the console shows it as final)."""
    await replaced.wait()
    await websocket.close(code=CLOSE_LINK_REPLACED, reason=LINK_REPLACED_REASON)


def _is_estop(text: str) -> bool:
    """Whether a frame (already within the size limit) is a valid ``estop`` frame."""
    try:
        data = json.loads(text)
        return isinstance(data, dict) and ControlFrame.model_validate(data).type == "estop"
    except (ValueError, RecursionError, ValidationError):
        return False


def _handle_frame(ctx: ServerContext, run_id: int, console_id: int, text: str) -> str | None:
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
            totals = tuple(frame.presses) if frame.presses is not None else None
            ctx.loop.submit_input(run_id, snapshot, frame.seq, console_id, press_totals=totals)
            return None
        control = ControlFrame.model_validate(data)
    except (ValidationError, ValueError) as exc:
        return _error(_short(exc))
    if control.type == "estop":
        # Any console, viewer or not, may make the arm safer.
        ctx.loop.estop("console")
    elif control.type == "status":
        ctx.loop.set_socket_status(
            console_id, visible=control.visible, gamepad=control.gamepad_connected
        )
    elif control.type == "takeover":
        ctx.loop.takeover(console_id)
    elif control.type == "ping":
        return json.dumps({"type": "pong", "t_ms": control.t_ms})
    return None


def _short(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        return f"{where}: {first.get('msg', 'invalid')}" if where else str(first.get("msg"))
    return str(exc)


async def _send_states(
    websocket: WebSocket, ctx: ServerContext, run_id: int, console_id: int
) -> None:
    period = 1.0 / STATE_HZ
    told: tuple[str, bool] | None = None
    # First the scene the console's map draws (it comes from the station, not from the page).
    await websocket.send_text(SceneMessage.from_geometry(ctx.scene).model_dump_json())
    while True:
        role = ctx.loop.console_role(console_id)
        if role != told:
            if told is None:
                reason = "connected"
            elif role[0] == "controller":
                reason = "granted"
            else:
                reason = "taken_over"
            await websocket.send_text(_control(role[0], reason))
            told = role
        view = ctx.loop.view
        if view.run_id == run_id or view.run_id is None:
            message = state_message(view, console_id=console_id).model_dump_json()
            await websocket.send_text(message)
        await asyncio.sleep(period)
