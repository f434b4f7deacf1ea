"""Limits and hygiene (issue 13 §5) against a real ``riso serve`` process.

Bodies are sent over raw sockets, so that the test, not an HTTP client library, decides how much
is sent and when; the server's memory is read from ``/proc/<pid>/status``.
"""

from __future__ import annotations

import contextlib
import socket
import stat
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from server.bench.clients import CLIENT_KEEPALIVE_S, client_limits
from server.config import SQLITE_FILE_NAME
from server.http_protocol import HEADER_TIMEOUT_S, KEEP_ALIVE_S
from tests.server.processes import AUTH, Served, serve

pytestmark = pytest.mark.timeout(300)

BODY_BYTES = 100 * 1024 * 1024
#: Growth of the server's resident memory a refused 100 MB body may cause [MB] (ours: a few
#: MB of interpreter noise; reading the body whole would add 100 MB or more).
MAX_GROWTH_MB = 20.0


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    root = tmp_path_factory.mktemp("limits")
    proc = serve(root / "data", log_dir=root)
    try:
        yield proc
    finally:
        proc.stop()


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def _address(served: Served) -> tuple[str, int]:
    host, port = served.base_url.removeprefix("http://").split(":")
    return host, int(port)


def _post_raw(served: Served, headers: dict[str, str], *, chunked: bool) -> tuple[int, float]:
    """POSTs up to 100 MB to /api/studies; returns (status, seconds to the response)."""
    started_s = time.monotonic()
    with socket.create_connection(_address(served), timeout=30) as sock:
        head = "POST /api/studies HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        head += "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        head += "Transfer-Encoding: chunked\r\n" if chunked else f"Content-Length: {BODY_BYTES}\r\n"
        sock.sendall((head + "\r\n").encode())
        chunk = b"x" * 65536
        sent = 0
        sock.setblocking(False)
        response = b""
        while sent < BODY_BYTES and b"\r\n" not in response:
            with contextlib.suppress(BlockingIOError):
                response += sock.recv(4096)
            try:
                data = (b"%x\r\n" % len(chunk)) + chunk + b"\r\n" if chunked else chunk
                sock.send(data)
                sent += len(chunk)
            except BlockingIOError:
                time.sleep(0.001)
            except (BrokenPipeError, ConnectionResetError):
                break
        sock.setblocking(True)
        sock.settimeout(10)
        with contextlib.suppress(OSError):
            while b"\r\n" not in response:
                more = sock.recv(4096)
                if not more:
                    break
                response += more
    status = int(response.split(b" ", 2)[1])
    return status, time.monotonic() - started_s


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_100_mb_body_is_refused_unread(served: Served, chunked: bool) -> None:
    before_mb = _rss_mb(served.process.pid)
    no_token, no_token_s = _post_raw(served, {}, chunked=chunked)
    with_token, with_token_s = _post_raw(served, dict(AUTH), chunked=chunked)
    after_mb = _rss_mb(served.process.pid)
    print(
        f"100 MB body ({'chunked' if chunked else 'Content-Length'}): {no_token} without a token "
        f"in {no_token_s:.2f} s, {with_token} with one in {with_token_s:.2f} s; server RSS "
        f"{before_mb:.0f} -> {after_mb:.0f} MB"
    )
    assert no_token == 401, "the token is checked before the body is read"
    assert with_token == 413
    assert after_mb - before_mb < MAX_GROWTH_MB
    # The server still serves.
    assert served.api.get("/api/health").status_code == 200


def test_pages_carry_the_security_headers(served: Served) -> None:
    for path in ("/console?token=abc", "/dashboard", "/api/health", "/api/studies"):
        response = served.api.get(path)
        assert response.status_code == 200, (path, response.status_code)
        headers = response.headers
        assert headers["referrer-policy"] == "no-referrer", path
        assert headers["x-content-type-options"] == "nosniff", path
        assert headers["x-frame-options"] == "SAMEORIGIN", path
        assert "frame-ancestors 'self'" in headers["content-security-policy"], path


def test_participant_data_is_for_the_server_user_only(served: Served) -> None:
    data_dir = Path(served.log_path).parent / "data"
    assert stat.S_IMODE(data_dir.stat().st_mode) == 0o700
    for name in (SQLITE_FILE_NAME, f"{SQLITE_FILE_NAME}-wal", "station.lock"):
        path = data_dir / name
        if path.exists():
            assert stat.S_IMODE(path.stat().st_mode) & 0o077 == 0, (name, oct(path.stat().st_mode))
    assert (data_dir / SQLITE_FILE_NAME).exists()


def test_an_idle_connection_is_closed(served: Served) -> None:
    with socket.create_connection(_address(served), timeout=30) as sock:
        sock.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\n\r\n")
        response = b""
        last_data_s = time.monotonic()
        # Read the response (headers and body may come apart), then nothing until the close.
        while chunk := sock.recv(4096):
            response += chunk
            last_data_s = time.monotonic()
        idle_s = time.monotonic() - last_data_s
    assert response.startswith(b"HTTP/1.1 200") and response.endswith(b'{"status":"ok"}')
    print(f"idle keep-alive connection closed after {idle_s:.1f} s")
    assert KEEP_ALIVE_S - 0.5 < idle_s < KEEP_ALIVE_S + 10.0


def _client_port(response: httpx.Response) -> int:
    return int(response.extensions["network_stream"].get_extra_info("client_addr")[1])


def test_the_projects_clients_drop_an_idle_connection_before_the_server_does(
    served: Served,
) -> None:
    # A request on a connection the server is closing is lost ("Server disconnected without
    # sending a response"), so the project's clients must never hold one that long.
    assert CLIENT_KEEPALIVE_S <= KEEP_ALIVE_S / 2
    with httpx.Client(base_url=served.base_url, limits=client_limits(), timeout=30.0) as api:
        first = _client_port(api.get("/api/health").raise_for_status())
        reused = _client_port(api.get("/api/health").raise_for_status())
        time.sleep(CLIENT_KEEPALIVE_S + 0.5)
        after_idle = _client_port(api.get("/api/health").raise_for_status())
    assert reused == first, "a busy connection is reused"
    assert after_idle != first, "an idle connection is dropped by the client, not reused"


def test_a_client_that_sends_its_headers_slowly_is_closed(served: Served) -> None:
    with socket.create_connection(_address(served), timeout=30) as sock:
        started_s = time.monotonic()
        sock.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\n")
        closed = False
        # One header byte a second, never the blank line that ends them.
        while time.monotonic() - started_s < 25.0:
            try:
                sock.sendall(b"X")
            except OSError:
                closed = True
                break
            sock.settimeout(1.0)
            try:
                if sock.recv(4096) == b"":
                    closed = True
                    break
            except TimeoutError:
                pass
            except ConnectionResetError:
                # The server closed with our unread header bytes in its buffer, so the kernel
                # answers with a reset instead of a FIN: closed all the same.
                closed = True
                break
        held_s = time.monotonic() - started_s
    print(f"slow-header connection closed after {held_s:.1f} s")
    assert closed and held_s < HEADER_TIMEOUT_S + 3.0
