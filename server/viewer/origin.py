"""The 3D view's own origin: a second port of this server that serves only the view.

Why: Chromium renders a frame of the page's own origin in the page's renderer process. With
WebGL in software (SwiftShader: lab PCs without a GPU, headless tests), the view's frames then
held the console's main thread, and its 4 ms gamepad poll ran 1-2 times a second: the server
got under 1 input frame/s instead of 60 (issue 14). A frame of *another origin* renders in
another process, provided the page's origin is origin-keyed: ports do not make another *site*
(site isolation is per scheme and registrable domain), so the console and the dashboard send
``Origin-Agent-Cluster: ?1``, which keys their process by origin. Measured in headless Chromium
156 with the real viewer and a held stick (README, *The 3D view's own origin*): view on the
console's origin 0.7-0.9 input frames/s; on another port without the header 0.8-1.0; on
another port with it 59-61, the console's timers 200-230/s
(``tests/web/test_console_viewer_input.py`` keeps the last case at the nominal rate).

The view's origin is the same host as the page, on :attr:`server.config.Settings.view_port`,
served by the same uvicorn server and process (:func:`with_view_origin` routes each request by
the port it arrived on). It serves nothing but the view, with the same checks as ``/viewer/``:

1. **Entry.** ``POST /viewer/session`` (main origin, Bearer admin or operator token) returns,
   besides the main origin's ``url``, a ``view_url``: ``/viewer/enter/<sid>?key=<key>`` on this
   origin, with a one-time key that expires within a minute. Loading it (the frame does) uses
   the key up and answers with a redirect to ``/viewer/s/<sid>/`` and this origin's own cookie
   (HttpOnly, SameSite=Strict, path ``/viewer/s/<sid>``). A session cookie set by the main
   origin is not accepted here: each origin checks only the cookie it set itself, so the view
   keeps working where a browser keeps cookies apart by port.
2. **Page.** ``GET /viewer/s/<sid>/...``: viser's client, for that cookie only. Framed only by
   the page that asked for the session (``Content-Security-Policy: frame-ancestors <origin>``).
3. **Socket.** ``ws /viewer/s/<sid>``: the cookie, an ``Origin`` of this origin, the operator's
   run still live, the socket limits; then proxied to the viewer's process with its secret
   (:func:`server.viewer.proxy.proxy_socket`).

Everything else on this port is 404. It listens on the server's own interface (loopback unless
``--allow-lan``).
"""

from __future__ import annotations

import asyncio
import re
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from server.context import ServerContext
from server.viewer.proxy import (
    EXPIRED_PAGE,
    VIEW_COOKIE_NAME,
    ViewerSession,
    client_file,
    operator_still_valid,
    proxy_socket,
    sessions_of,
    set_session_cookie,
)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: On every answer of the view's origin. Framing is allowed per session (below); an answer that
#: belongs to no session may be framed by nobody.
HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"referrer-policy", b"no-referrer"),
    (b"x-content-type-options", b"nosniff"),
    (b"cache-control", b"no-store"),
    (b"origin-agent-cluster", b"?1"),
    (b"content-security-policy", b"frame-ancestors 'none'"),
)
#: An origin as :func:`server.viewer.proxy.page_origin` writes it; checked again before it goes
#: into a header.
_ORIGIN = re.compile(r"^https?://(?:[A-Za-z0-9.-]+|\[[0-9A-Fa-f:.]+\])(?::[0-9]{1,5})?$")


def _framed_by(session: ViewerSession) -> dict[str, str]:
    parent = session.parent_origin
    ancestors = parent if _ORIGIN.match(parent) else "'none'"
    return {"Content-Security-Policy": f"frame-ancestors {ancestors}"}


def _refusal(status_code: int) -> HTMLResponse:
    return HTMLResponse(EXPIRED_PAGE, status_code=status_code)


def create_view_app(main: FastAPI) -> ASGIApp:
    """The view origin's app, sharing ``main``'s server context and 3D-view sessions."""
    app = FastAPI(docs_url=None, redoc_url=None, openapi_url=None)

    def ctx() -> ServerContext:
        context: ServerContext = main.state.ctx
        return context

    @app.get("/viewer/enter/{sid}")
    async def enter(sid: str, request: Request, key: str | None = None) -> Response:
        """Use a session's one-time key: this origin's cookie, and on to the session's page."""
        store = sessions_of(main)
        entered = store.enter(sid, key)
        if entered is None:
            return _refusal(401)
        session, cookie = entered
        if not await asyncio.to_thread(operator_still_valid, ctx(), session):
            store.end(sid)
            return _refusal(401)
        redirect = RedirectResponse(f"/viewer/s/{sid}/", status_code=303,
                                    headers=_framed_by(session))  # fmt: skip
        set_session_cookie(request, redirect, VIEW_COOKIE_NAME, sid, cookie)
        return redirect

    @app.get("/viewer/s/{sid}/{path:path}")
    async def page(sid: str, path: str, request: Request) -> Response:
        """viser's client files, for the browser that entered the session here."""
        session = sessions_of(main).check(sid, request.cookies.get(VIEW_COOKIE_NAME), view=True)
        if session is None:
            return _refusal(401)
        return await client_file(path, _framed_by(session))

    @app.websocket("/viewer/s/{sid}")
    async def socket(websocket: WebSocket, sid: str) -> None:
        """The frame's viser socket, checked as on the main origin, then proxied."""
        store = sessions_of(main)
        session = store.check(sid, websocket.cookies.get(VIEW_COOKIE_NAME), view=True)
        await proxy_socket(websocket, ctx(), store, session)

    return _Headers(app)


class _Headers:
    """Adds :data:`HEADERS` to every answer that does not set its own."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {k.lower() for k, _ in message.get("headers", [])}
                message["headers"] = list(message.get("headers", [])) + [
                    (k, v) for k, v in HEADERS if k not in present
                ]
            await send(message)

        await self.app(scope, receive, send_with_headers)


class PortDispatch:
    """One ASGI app for both listeners: what arrives on ``view_port`` goes to the view's app,
    everything else (and the lifespan) to the main app.

    The port is the listening socket's own (ASGI's ``scope["server"]``), never the client's
    Host header, so no request can pick its app.
    """

    def __init__(self, main: ASGIApp, view: ASGIApp, view_port: int) -> None:
        self.main = main
        self.view = view
        self.view_port = view_port

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        server = scope.get("server")
        if scope["type"] in ("http", "websocket") and server and server[1] == self.view_port:
            await self.view(scope, receive, send)
            return
        await self.main(scope, receive, send)


def with_view_origin(main: FastAPI, view_port: int) -> PortDispatch:
    """``main`` plus the view's origin on ``view_port`` (the port the second socket is bound
    to); ``POST /viewer/session`` then hands out entries to it.

    Args:
        main: the server's app (:func:`server.app.create_app`).
        view_port: the port the view's listener is bound to, as browsers reach it.
    """
    main.state.view_port = view_port
    return PortDispatch(main, create_view_app(main), view_port)
