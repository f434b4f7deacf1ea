"""The door of every HTTP request, before any route: token, body size, security headers.

A plain ASGI middleware, because FastAPI reads a request's body before it resolves the route's
dependencies: the admin token must be checked, and an oversized body refused with 413, before a
byte of the body is read. A body without ``Content-Length`` (chunked) is read here up to the
limit and no further, so no request can make the server hold more than the limit.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from server.security import tokens_equal

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: Paths under /api that need no admin token (CONTRACTS.md §3).
OPEN_API_PATHS = frozenset({"/api/health"})

#: On every response. The console's URL carries the operator token: no Referer may leak it,
#: and no other site may frame the pages (clickjacking the e-stop or the run controls).
SECURITY_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"referrer-policy", b"no-referrer"),
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"SAMEORIGIN"),
    (b"content-security-policy", b"frame-ancestors 'self'"),
)


async def _reply(send: Send, status: int, detail: str, extra: list[tuple[bytes, bytes]]) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
        *extra,
        *SECURITY_HEADERS,
    ]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class RequestGuard:
    """Checks the admin token and the body size before the app sees the request.

    Args:
        app: The application.
        max_body_bytes: Largest body accepted; larger gets 413 unread.
        admin_token: Returns the admin token (read when a request arrives: the token is known
            only once the server context is built).
    """

    def __init__(
        self, app: ASGIApp, *, max_body_bytes: int, admin_token: Callable[[Scope], str | None]
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.admin_token = admin_token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        path: str = scope.get("path", "")
        if path.startswith("/api/") and path not in OPEN_API_PATHS and scope["method"] != "OPTIONS":
            expected = self.admin_token(scope)
            scheme, _, given = headers.get(b"authorization", b"").decode("latin-1").partition(" ")
            if expected is None or scheme.lower() != "bearer" or not tokens_equal(given, expected):
                await _reply(
                    send, 401, "missing or wrong admin token", [(b"www-authenticate", b"Bearer")]
                )
                return
        if any(ch.isspace() or not ch.isprintable() for ch in path):
            # No route has whitespace or control characters, but a path parameter typed as an
            # int would accept one ("1\n" parses as 1): refuse the path before a route sees it.
            await _reply(send, 404, "no such path (whitespace or control characters)", [])
            return
        length = headers.get(b"content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                await _reply(send, 400, "bad Content-Length", [])
                return
            if declared > self.max_body_bytes:
                await _reply(send, 413, f"body larger than {self.max_body_bytes} bytes", [])
                return
        elif b"chunked" in headers.get(b"transfer-encoding", b"").lower():
            capped = await self._capped(receive, send)
            if capped is None:
                return
            receive = capped

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {k.lower() for k, _ in message.get("headers", [])}
                message["headers"] = list(message.get("headers", [])) + [
                    (k, v) for k, v in SECURITY_HEADERS if k not in present
                ]
            await send(message)

        await self.app(scope, receive, send_with_headers)

    async def _capped(self, receive: Receive, send: Send) -> Receive | None:
        """Reads a chunked body up to the limit; ``None`` when it was refused with 413."""
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return None
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > self.max_body_bytes:
                await _reply(send, 413, f"body larger than {self.max_body_bytes} bytes", [])
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return replay
