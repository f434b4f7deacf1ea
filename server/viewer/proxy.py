"""The 3D view through the main server's port, behind its tokens: ``/viewer/...``.

viser has no login of its own, so its process listens on loopback and accepts only sockets that
carry a secret this server holds. Browsers reach it here, on the server's own port (so it works
from another PC on the lab network):

1. **Entry.** ``POST /viewer/session`` with ``Authorization: Bearer <token>`` (what the console
   and the dashboard do), or ``GET /viewer/?token=<token>`` (a link typed by hand, answered with
   a redirect). The token is the admin token or a ready/running run's operator token. A session
   is made: a random id in the path (``/viewer/s/<id>/``) and a random secret in an HttpOnly,
   SameSite=Strict cookie scoped to that path. The token itself never appears in the viewer's
   URL, and every answer carries ``Referrer-Policy: no-referrer``.
2. **Page.** ``GET /viewer/s/<id>/`` serves viser's client (static files of the installed viser
   package) when the path and the cookie match a session.
3. **Socket.** ``ws /viewer/s/<id>`` (the address viser's client derives from its page) is checked
   the same way (and its Origin must be this server), operator sessions are re-checked against
   the run (a finished run or a re-issued link ends them), then proxied frame by frame to the
   viewer's process with the secret and the session's role in headers.

The console and the dashboard do not frame these pages: they frame the same session from the
view's own origin (:mod:`server.viewer.origin`, another port of this server), so that the
browser renders the view in another process than the page that polls the gamepad.

Sessions are held in memory (a restart ends them: the pages just open a new one).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import importlib.util
import logging
import re
import secrets
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlsplit

from fastapi import APIRouter, Header, HTTPException, Request, WebSocket, status
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from pydantic import BaseModel

from server.context import ServerContext
from server.db import crud
from server.security import (
    CLOSE_LINK_REPLACED,
    LINK_REPLACED_REASON,
    OpenLink,
    hash_token,
    tokens_equal,
)
from server.viewer.process import (
    CLOSE_UNAUTHORISED,
    KEY_HEADER,
    ROLE_HEADER,
    SESSION_HEADER,
    ViewerProcess,
)

log = logging.getLogger(__name__)
router = APIRouter(include_in_schema=False)

COOKIE_NAME = "riso_viewer"
#: The cookie of the view's own origin (:mod:`server.viewer.origin`), set by that origin itself.
VIEW_COOKIE_NAME = "riso_view"
#: How long a session's one-time entry to the view's origin stays usable [s] (ours: the page
#: that asked for it loads the frame at once; a minute covers a slow, loaded machine).
ENTRY_TTL_S = 60.0
#: A session lasts a lab day (ours); the pages open a new one whenever they load.
SESSION_TTL_S = 12 * 3600.0
#: Sessions kept at most; the oldest goes first (ours: a lab has a handful of screens).
MAX_SESSIONS = 256
#: Sockets open at once per session and in all (a browser tab holds one; ours, with margin
#: for reloads whose old socket has not closed yet).
MAX_SOCKETS_PER_SESSION = 4
MAX_SOCKETS = 32
CLOSE_TRY_AGAIN = 1013
#: Headers on everything under /viewer/: no Referer leaves these pages, only this server may
#: frame them, and nothing is cached (a page belongs to one session).
PAGE_HEADERS = {
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Content-Security-Policy": "frame-ancestors 'self'",
}
_MIME = {".html": "text/html; charset=utf-8", ".js": "application/javascript",
         ".css": "text/css; charset=utf-8", ".png": "image/png", ".jpg": "image/jpeg",
         ".svg": "image/svg+xml", ".wasm": "application/wasm", ".json": "application/json",
         ".hdr": "application/octet-stream"}  # fmt: skip


def viser_client_dir() -> Path:
    """The installed viser's built client (what viser itself serves over HTTP)."""
    spec = importlib.util.find_spec("viser")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("viser is not installed")
    return Path(next(iter(spec.submodule_search_locations))) / "client" / "build"


# --- sessions -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ViewerSession:
    """One browser's way into the 3D view.

    Attributes:
        sid: the id in its path.
        cookie_hash: SHA-256 of the cookie's secret.
        role: ``admin`` or ``operator``.
        run_id: the operator's run (None for admins).
        token_hash: the operator token's hash, to notice a re-issued link.
        created_s: monotonic time it was made.
        parent_origin: the page's origin that asked for it (``http://host:port``): the only one
            that may frame the session's pages on the view's origin.
        entry_hash: SHA-256 of the one-time key that enters the view's origin (None once used).
        entry_deadline_s: monotonic time after which that key is refused.
        view_cookie_hash: SHA-256 of the view origin's cookie, once the entry was used.
    """

    sid: str
    cookie_hash: str
    role: str
    run_id: int | None
    token_hash: str | None
    created_s: float
    parent_origin: str = ""
    entry_hash: str | None = None
    entry_deadline_s: float = 0.0
    view_cookie_hash: str | None = None


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def _matches(secret: str | None, digest: str | None) -> bool:
    if secret is None or digest is None:
        return False
    return hmac.compare_digest(_digest(secret), digest)


class ViewerSessions:
    """The sessions in memory, bounded in number and age."""

    def __init__(self, ttl_s: float = SESSION_TTL_S, max_sessions: int = MAX_SESSIONS) -> None:
        self.ttl_s = ttl_s
        self.max_sessions = max_sessions
        self._by_sid: dict[str, ViewerSession] = {}
        self.sockets: dict[str, int] = {}

    def create(
        self,
        role: str,
        run_id: int | None = None,
        token_hash: str | None = None,
        *,
        parent_origin: str = "",
    ) -> tuple[ViewerSession, str]:
        """A new session and its cookie's secret."""
        self._expire()
        while len(self._by_sid) >= self.max_sessions:
            oldest = min(self._by_sid.values(), key=lambda s: s.created_s)
            del self._by_sid[oldest.sid]
        cookie = secrets.token_urlsafe(32)
        session = ViewerSession(
            sid=secrets.token_urlsafe(18),
            cookie_hash=_digest(cookie),
            role=role,
            run_id=run_id,
            token_hash=token_hash,
            created_s=time.monotonic(),
            parent_origin=parent_origin,
        )
        self._by_sid[session.sid] = session
        return session, cookie

    def _live(self, sid: str) -> ViewerSession | None:
        session = self._by_sid.get(sid)
        if session is not None and time.monotonic() - session.created_s > self.ttl_s:
            self._by_sid.pop(sid, None)
            return None
        return session

    def check(self, sid: str, cookie: str | None, *, view: bool = False) -> ViewerSession | None:
        """The session when the path's id and the cookie's secret both match, else None.

        Args:
            sid: the id in the path.
            cookie: the cookie's value.
            view: check the view origin's cookie (:data:`VIEW_COOKIE_NAME`) instead of this
                origin's; each origin accepts only the cookie it set itself.
        """
        session = self._live(sid)
        if session is None:
            return None
        digest = session.view_cookie_hash if view else session.cookie_hash
        return session if _matches(cookie, digest) else None

    def issue_entry(self, sid: str, ttl_s: float = ENTRY_TTL_S) -> str:
        """A one-time key that lets a browser into the session on the view's origin.

        Raises:
            KeyError: when the session does not exist (any more).
        """
        session = self._live(sid)
        if session is None:
            raise KeyError(sid)
        key = secrets.token_urlsafe(24)
        self._by_sid[sid] = replace(session, entry_hash=_digest(key),
                                    entry_deadline_s=time.monotonic() + ttl_s)  # fmt: skip
        return key

    def enter(self, sid: str, key: str | None) -> tuple[ViewerSession, str] | None:
        """Use a session's one-time entry key: the session and the view origin's new cookie.

        The key works once and only until its deadline: a copied or logged entry address is
        refused. The frame, once in, has the cookie (its reloads and reconnects need no key).
        """
        session = self._live(sid)
        if session is None or not _matches(key, session.entry_hash):
            return None
        if time.monotonic() > session.entry_deadline_s:
            return None
        cookie = secrets.token_urlsafe(32)
        session = replace(session, entry_hash=None, view_cookie_hash=_digest(cookie))
        self._by_sid[sid] = session
        return session, cookie

    def end(self, sid: str) -> None:
        self._by_sid.pop(sid, None)

    def _expire(self) -> None:
        now = time.monotonic()
        for sid in [s.sid for s in self._by_sid.values() if now - s.created_s > self.ttl_s]:
            del self._by_sid[sid]


def sessions_of(app: Any) -> ViewerSessions:
    """The app's session store, made on first use (the view's origin shares the main app's)."""
    store = getattr(app.state, "viewer_sessions", None)
    if not isinstance(store, ViewerSessions):
        store = ViewerSessions()
        app.state.viewer_sessions = store
    return store


# --- who a token is -----------------------------------------------------------------------------
def _identify(ctx: ServerContext, token: str | None) -> tuple[str, int | None, str | None] | None:
    """``(role, run_id, token_hash)`` for the admin token or a live run's operator token."""
    if not token or len(token) > 200:
        return None
    if tokens_equal(token, ctx.admin.token):
        return ("admin", None, None)
    digest = hash_token(token)
    with ctx.sessions() as session:
        run = crud.run_by_token_hash(session, token_hash=digest)
        if run is None or run.status not in ("ready", "running"):
            return None
        return ("operator", int(run.id), digest)


def operator_still_valid(ctx: ServerContext, session: ViewerSession) -> bool:
    """The operator's run is still ready or running and its link was not re-issued."""
    if session.role != "operator":
        return True
    with ctx.sessions() as db:
        run = crud.run_by_token_hash(db, token_hash=session.token_hash or "")
        return run is not None and run.id == session.run_id and run.status in ("ready", "running")


def running_viewer(ctx: ServerContext) -> ViewerProcess | None:
    viewer = getattr(ctx, "viewer", None)
    return viewer if isinstance(viewer, ViewerProcess) and viewer.alive else None


def set_session_cookie(request: Request, response: Response, name: str, sid: str,
                       cookie: str) -> None:  # fmt: skip
    """The session's cookie: HttpOnly, SameSite=Strict, sent only under the session's path."""
    response.set_cookie(
        name,
        cookie,
        max_age=int(SESSION_TTL_S),
        path=f"/viewer/s/{sid}",
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https",
    )


def _session_response(request: Request, response: Response, session: ViewerSession,
                      cookie: str) -> Response:  # fmt: skip
    set_session_cookie(request, response, COOKIE_NAME, session.sid, cookie)
    response.headers.update(PAGE_HEADERS)
    return response


def _bearer(authorization: str | None) -> str | None:
    if authorization is None:
        return None
    scheme, _, value = authorization.partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value.strip() else None


#: What a Host header may look like for it to be written into a URL or a CSP header: a host
#: name, an IPv4 address or a bracketed IPv6 address, and an optional port.
_HOST = re.compile(r"^(?:[A-Za-z0-9.-]+|\[[0-9A-Fa-f:.]+\])(?::[0-9]{1,5})?$")


def page_origin(request: Request) -> str | None:
    """The origin the browser reached this server at (``http://host:port``), from its Host
    header; None when the header is missing or not a plain host (nothing unchecked goes into
    a URL or a header)."""
    host = request.headers.get("host", "")
    if not _HOST.match(host):
        return None
    return f"{request.url.scheme}://{host}"


def view_origin_url(origin: str, view_port: int) -> str:
    """The view's origin for a page at ``origin``: the same scheme and host, the view's port."""
    parts = urlsplit(origin)
    host = parts.hostname or "127.0.0.1"
    if ":" in host:
        host = f"[{host}]"
    return f"{parts.scheme}://{host}:{view_port}"


class SessionPublic(BaseModel):
    """Where a browser opens its 3D view, and as whom.

    Attributes:
        url: the session's page on this origin (a tab of its own, or the camera route).
        role: ``admin`` or ``operator``.
        view_url: where a page of this server frames the view: the session's one-time entry
            on the view's own origin (another port, so another renderer process). None when
            the server has no view origin.
    """

    url: str
    role: str
    view_url: str | None = None


# --- routes -------------------------------------------------------------------------------------
@router.post("/viewer/session", status_code=201)
async def open_session(
    request: Request, authorization: Annotated[str | None, Header()] = None
) -> Response:
    """A 3D-view session for the admin token or a live run's operator token (Bearer)."""
    ctx: ServerContext = request.app.state.ctx
    who = await asyncio.to_thread(_identify, ctx, _bearer(authorization))
    if who is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "a valid admin or operator token is needed",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if running_viewer(ctx) is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the 3D view is not running")
    origin = page_origin(request)
    store = sessions_of(request.app)
    session, cookie = store.create(*who, parent_origin=origin or "")
    view_url = None
    view_port = getattr(request.app.state, "view_port", None)
    if isinstance(view_port, int) and origin is not None:
        key = store.issue_entry(session.sid)
        view_url = (f"{view_origin_url(origin, view_port)}/viewer/enter/{session.sid}"
                    f"?key={key}")  # fmt: skip
    body = SessionPublic(url=f"/viewer/s/{session.sid}/", role=session.role, view_url=view_url)
    return _session_response(request, JSONResponse(body.model_dump(), status_code=201),
                             session, cookie)  # fmt: skip


@router.get("/viewer")
@router.get("/viewer/")
async def enter(request: Request, token: str | None = None) -> Response:
    """A hand-typed entry: ``/viewer/?token=...`` redirects into a fresh session."""
    ctx: ServerContext = request.app.state.ctx
    who = await asyncio.to_thread(_identify, ctx, token)
    if who is None:
        page = HTMLResponse(
            "<!doctype html><title>3D view</title><p>The 3D view needs a token: open it from "
            "the dashboard or the console, or add <code>?token=</code>.</p>",
            status_code=401,
        )
        page.headers.update(PAGE_HEADERS)
        return page
    if running_viewer(ctx) is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the 3D view is not running")
    origin = page_origin(request) or ""
    session, cookie = sessions_of(request.app).create(*who, parent_origin=origin)
    redirect = RedirectResponse(f"/viewer/s/{session.sid}/", status_code=303)
    return _session_response(request, redirect, session, cookie)


class CameraRequest(BaseModel):
    top_down: bool


@router.post("/viewer/s/{sid}/camera")
async def set_camera(sid: str, body: CameraRequest, request: Request) -> Response:
    """Switch this session's operator camera between following and top-down."""
    ctx: ServerContext = request.app.state.ctx
    session = sessions_of(request.app).check(sid, request.cookies.get(COOKIE_NAME))
    if session is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "no such 3D-view session")
    viewer = running_viewer(ctx)
    if viewer is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the 3D view is not running")
    await asyncio.to_thread(viewer.command, {"op": "camera", "session": sid,
                                             "top": body.top_down})  # fmt: skip
    response = JSONResponse({"top_down": body.top_down})
    response.headers.update(PAGE_HEADERS)
    return response


EXPIRED_PAGE = (
    "<!doctype html><title>3D view</title><p>This 3D-view link has expired or belongs to "
    "another browser: reload the console or the dashboard.</p>"
)


async def client_file(path: str, headers: dict[str, str]) -> Response:
    """One file of viser's built client (``path`` relative to it; ``""`` is its page).

    Raises:
        HTTPException: 404 for a path outside the client or a file it does not have.
    """
    root = viser_client_dir()
    segments = [s for s in path.split("/") if s and s != "."]
    if any(s == ".." or "\\" in s for s in segments):
        raise HTTPException(status.HTTP_404_NOT_FOUND, "not found")
    file = root.joinpath(*segments) if segments else root / "index.html"
    if not file.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, "not found")
    media = _MIME.get(file.suffix.lower(), "application/octet-stream")
    content = await asyncio.to_thread(file.read_bytes)
    return Response(content, media_type=media, headers=headers)


@router.get("/viewer/s/{sid}/{path:path}")
async def page(sid: str, path: str, request: Request) -> Response:
    """viser's client files, for a session's browser only."""
    if sessions_of(request.app).check(sid, request.cookies.get(COOKIE_NAME)) is None:
        response = HTMLResponse(EXPIRED_PAGE, status_code=401)
        response.headers.update(PAGE_HEADERS)
        return response
    return await client_file(path, PAGE_HEADERS)


def _same_origin(websocket: WebSocket) -> bool:
    """A browser's socket comes from a page of this server (no Origin: not a browser)."""
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    host = websocket.headers.get("host", "")
    return urlsplit(origin).netloc.lower() == host.lower()


@router.websocket("/viewer/s/{sid}")
async def viewer_socket(websocket: WebSocket, sid: str) -> None:
    """The browser's viser socket, proxied to the viewer's process once the session checks."""
    ctx: ServerContext = websocket.app.state.ctx
    store = sessions_of(websocket.app)
    session = store.check(sid, websocket.cookies.get(COOKIE_NAME))
    await proxy_socket(websocket, ctx, store, session)


async def proxy_socket(websocket: WebSocket, ctx: ServerContext, store: ViewerSessions,
                       session: ViewerSession | None) -> None:  # fmt: skip
    """Check a browser's viser socket and proxy it to the viewer's process.

    Refused (closed before it is accepted) without a session (``session`` None: no cookie or
    the wrong one), from a page of another origin, for an operator whose run is over or whose
    link was re-issued, or past the socket limits. An operator's socket is one of its link's
    open sockets (``ctx.links``): re-issuing the link closes it at once with
    ``CLOSE_LINK_REPLACED``, as it closes the console's own socket.
    """
    if session is None or not _same_origin(websocket):
        await websocket.close(code=CLOSE_UNAUTHORISED, reason="no valid 3D-view session")
        return
    # Registered before the check below, as the operator socket does (server.security.OpenLinks).
    link = (
        ctx.links.open(session.token_hash)
        if session.role == "operator" and session.token_hash
        else None
    )
    try:
        await _proxy_checked(websocket, ctx, store, session, link)
    finally:
        if link is not None:
            ctx.links.close(link)


async def _proxy_checked(websocket: WebSocket, ctx: ServerContext, store: ViewerSessions,
                         session: ViewerSession, link: OpenLink | None) -> None:  # fmt: skip
    sid = session.sid
    if not await asyncio.to_thread(operator_still_valid, ctx, session):
        store.end(sid)
        await websocket.close(code=CLOSE_UNAUTHORISED, reason="the run is over")
        return
    viewer = running_viewer(ctx)
    if viewer is None or viewer.port is None:
        await websocket.close(code=CLOSE_TRY_AGAIN, reason="the 3D view is not running")
        return
    if (store.sockets.get(sid, 0) >= MAX_SOCKETS_PER_SESSION
            or sum(store.sockets.values()) >= MAX_SOCKETS):  # fmt: skip
        await websocket.close(code=CLOSE_TRY_AGAIN, reason="too many 3D-view sockets")
        return
    from websockets.asyncio.client import connect

    offered = [p for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
    replaced = asyncio.Event()
    event_loop = asyncio.get_running_loop()

    def wake() -> None:
        event_loop.call_soon_threadsafe(replaced.set)

    if link is not None and not ctx.links.attach(link, None, wake):
        store.end(sid)
        await websocket.close(code=CLOSE_LINK_REPLACED, reason=LINK_REPLACED_REASON)
        return
    store.sockets[sid] = store.sockets.get(sid, 0) + 1
    try:
        async with connect(
            f"ws://127.0.0.1:{viewer.port}",
            subprotocols=offered,
            additional_headers={
                KEY_HEADER: viewer.secret,
                ROLE_HEADER: session.role,
                SESSION_HEADER: sid,
            },
            max_size=None,
            compression=None,
            open_timeout=10,
        ) as upstream:
            await websocket.accept(subprotocol=upstream.subprotocol)
            if await _pump(websocket, upstream, replaced):
                store.end(sid)
    except OSError as exc:
        log.warning("3D view socket: the viewer's process is unreachable: %s", exc)
        with contextlib.suppress(Exception):
            await websocket.close(code=CLOSE_TRY_AGAIN, reason="the 3D view is not reachable")
    finally:
        store.sockets[sid] = store.sockets.get(sid, 1) - 1
        if store.sockets[sid] <= 0:
            store.sockets.pop(sid, None)


async def _pump(websocket: WebSocket, upstream: Any, replaced: asyncio.Event) -> bool:
    """Copy frames both ways until either side closes, or the link is replaced; then close
    both. True when the link was replaced (the browser's socket is closed with
    ``CLOSE_LINK_REPLACED``)."""

    async def down() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)

    async def up() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            if data is not None:
                await upstream.send(data)
            elif message.get("text") is not None:
                await upstream.send(message["text"])

    ended = asyncio.create_task(replaced.wait())
    tasks = [asyncio.create_task(down()), asyncio.create_task(up()), ended]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        with contextlib.suppress(Exception):
            await upstream.close()
        with contextlib.suppress(Exception):
            if replaced.is_set():
                await websocket.close(code=CLOSE_LINK_REPLACED, reason=LINK_REPLACED_REASON)
            else:
                await websocket.close()
    return replaced.is_set()
