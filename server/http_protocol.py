"""uvicorn's h11 protocol with a deadline for a request's headers (slow clients are closed).

uvicorn closes a keep-alive connection that stays idle after a response, but it sets no time
limit on a request's headers: a client that opens a connection and sends its headers a byte at a
time holds it open for ever (a few hundred such clients exhaust the server's sockets). Here a
connection whose next request's headers are not complete within :data:`HEADER_TIMEOUT_S` is
closed. A connection upgraded to a WebSocket is no longer this protocol's and is left alone.
"""

from __future__ import annotations

import asyncio
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

#: Longest a client may take to send a request's headers [s] (ours: a browser on the lab
#: network sends them in milliseconds; a slow link in well under a second).
HEADER_TIMEOUT_S = 10.0
#: How long the server keeps an idle keep-alive connection open [s] (uvicorn's default, set
#: explicitly because the project's own clients must drop idle connections sooner:
#: :data:`server.bench.clients.CLIENT_KEEPALIVE_S`).
KEEP_ALIVE_S = 5


class H11WithHeaderTimeout(H11Protocol):
    """:class:`H11Protocol` that closes a connection whose headers do not arrive in time."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        super().connection_lost(exc)

    def _arm_header_timer(self) -> None:
        cycle = self.cycle

        def expire() -> None:
            self._header_timer = None
            transport = self.transport
            if transport.is_closing() or transport.get_protocol() is not self:
                return
            if self.cycle is cycle:
                # No new request's headers since the timer was set: too slow, or never sent.
                transport.close()
            elif self.cycle is not None and self.cycle.response_complete:
                # A request came and was answered; watch the next one's headers.
                self._arm_header_timer()
            else:
                self._header_timer = None

        self._header_timer = self.loop.call_later(HEADER_TIMEOUT_S, expire)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if self._header_timer is None and not self.transport.is_closing():
            self._arm_header_timer()
