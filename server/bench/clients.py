"""HTTP client settings for the project's own clients of a served app (benchmarks, tests).

httpx keeps an idle connection for reuse for 5 s by default, and uvicorn closes one after
:data:`server.http_protocol.KEEP_ALIVE_S` (also 5 s). With the two equal, a request sent on a
connection idle for about 5 s races the server's close: the server closes as the request
leaves, and httpx raises "Server disconnected without sending a response" (seen once in the web
suite's CI run, on a POST). httpx retries no request that may have reached the server, so the
clients here drop an idle connection well before the server would.
"""

from __future__ import annotations

import httpx

from server.http_protocol import KEEP_ALIVE_S

#: How long a client keeps an idle connection for reuse [s] (ours: a fifth of the server's
#: keep-alive, far from the race even on a loaded machine; a new connection on loopback costs
#: well under a millisecond).
CLIENT_KEEPALIVE_S = KEEP_ALIVE_S / 5.0


def client_limits() -> httpx.Limits:
    """httpx's default limits, with idle connections dropped before the server drops them."""
    return httpx.Limits(
        max_connections=100, max_keepalive_connections=20, keepalive_expiry=CLIENT_KEEPALIVE_S
    )
