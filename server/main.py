"""``riso serve``: the whole system in one process."""

from __future__ import annotations

import contextlib
import gc
import ipaddress
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Generator
from pathlib import Path
from types import FrameType

import uvicorn

from server.app import create_app
from server.config import Settings
from server.context import ServerContext, build_context
from server.http_protocol import KEEP_ALIVE_S, H11WithHeaderTimeout
from server.station_lock import StationBusy
from server.viewer.origin import with_view_origin

log = logging.getLogger(__name__)

#: How long uvicorn waits for open requests and sockets after SIGTERM before closing them [s]
#: (ours: the console's socket is told at once; a request still running gets this long).
GRACEFUL_HTTP_S = 2
#: Longest the stop may spend draining the sample and event queues to the database [s] (ours:
#: what the database can take in that time is far more than a run can queue; the rest spools).
DRAIN_TIMEOUT_S = 5.0


class _Server(uvicorn.Server):
    """uvicorn's server, minus the re-raise of SIGTERM/SIGINT after its shutdown.

    uvicorn re-raises the signal it caught once it has stopped serving, so that the default
    handler ends the process; that kills it before ``serve`` can end the run and drain the
    writers. Here the signal only asks uvicorn to stop, and ``serve`` then stops the station
    itself and returns 0.
    """

    received: list[int]
    #: Called at the first signal, before uvicorn's graceful wait for open requests.
    on_stop: Callable[[], None] | None = None

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        self.received = []
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def on_signal(sig: int, frame: FrameType | None) -> None:
            self.received.append(sig)
            if self.on_stop is not None:
                self.on_stop()
            self.handle_exit(sig, frame)

        handled = (signal.SIGINT, signal.SIGTERM)
        original = {sig: signal.signal(sig, on_signal) for sig in handled}
        try:
            yield
        finally:
            for sig, handler in original.items():
                signal.signal(sig, handler)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def serve(
    *,
    host: str | None = None,
    port: int | None = None,
    view_port: int | None = None,
    viser_port: int | None = None,
    backend: str | None = None,
    rig: Path | None = None,
    allow_lan: bool = False,
) -> int:
    overrides: dict[str, object] = {}
    for key, value in (("host", host), ("port", port), ("view_port", view_port),
                       ("viser_port", viser_port), ("backend", backend),
                       ("rig", rig)):  # fmt: skip
        if value is not None:
            overrides[key] = value
    settings = Settings(**overrides)  # type: ignore[arg-type]
    if not _is_loopback(settings.host) and not allow_lan:
        print(
            f"riso: refusing to listen on {settings.host}: pass --allow-lan to serve the lab "
            "network (the API, the console and the 3D view are token-protected)",
            file=sys.stderr,
        )
        return 2
    from server.viewer.process import is_loopback as viser_on_loopback

    if not viser_on_loopback(settings.viser_host) and not allow_lan:
        # Said before anything is built: the 3D view is served through /viewer/ on our port.
        print(
            f"riso: refusing to bind the 3D view to {settings.viser_host}: it is served "
            "through this server's /viewer/ path; set RISO_VISER_HOST to a loopback address "
            "(or pass --allow-lan)",
            file=sys.stderr,
        )
        return 2
    if settings.backend == "hardware" and settings.rig is None:
        print("riso: --backend hardware needs --rig rig.toml", file=sys.stderr)
        return 2
    if settings.view_port == settings.port:
        print(f"riso: the 3D view's port ({settings.view_port}) must differ from the server's "
              "port: set --view-port (RISO_VIEW_PORT)", file=sys.stderr)  # fmt: skip
        return 2
    # Both listeners are bound before anything is built, so a port in use is said at once.
    listeners: list[socket.socket] = []
    for option, bind_port in (("--port", settings.port), ("--view-port", settings.view_port)):
        try:
            listeners.append(bind_listener(settings.host, bind_port))
        except OSError as exc:
            for listener in listeners:
                listener.close()
            print(f"riso: cannot listen on {settings.host}:{bind_port} ({option}): "
                  f"{exc.strerror or exc}", file=sys.stderr)  # fmt: skip
            return 2
    # A short GIL switch interval lets the control loop thread preempt request handling quickly.
    sys.setswitchinterval(0.001)
    # Participant data is for this user only: the database, its WAL and the spool files are
    # created 0600 (the data directory itself is made 0700 by the station lock).
    os.umask(0o077)
    try:
        ctx = build_context(settings)
    except StationBusy as exc:
        for listener in listeners:
            listener.close()
        print(f"riso: {exc}", file=sys.stderr)
        return 3
    viewer_url = _start_viewer(ctx, settings, allow_lan=allow_lan)
    base = f"http://{settings.host}:{settings.port}"
    print(f"RISO console running ({settings.backend} backend, {_db_name(settings)})", flush=True)
    print(f"  dashboard: {base}/dashboard", flush=True)
    print(f"  console:   {base}/console?token=<operator token of a run>", flush=True)
    print(f"  3D view:   {base}{viewer_url}?token=<admin or operator token>", flush=True)
    print(f"             (framed in the console from port {settings.view_port})", flush=True)
    print(f"  API docs:  {base}/docs", flush=True)
    print(f"  {ctx.admin.describe_source()}", flush=True)
    # The 3D view's own origin, a second listener of this server (server.viewer.origin).
    app = with_view_origin(create_app(settings, context=ctx), settings.view_port)
    # Everything built at start-up lives for the whole session: move it out of the collector's
    # reach, so that no full collection pauses the control loop in the middle of a run.
    gc.collect()
    gc.freeze()
    # A frame larger than this is refused by the protocol layer before it is read whole
    # (the operator socket's own limit is 4 KiB; uvicorn's default would be 16 MiB). Headers
    # larger than 16 KiB are refused by h11, a connection idle for 5 s is closed, and one whose
    # request headers take longer than 10 s (a slow client holding a socket) too.
    config = uvicorn.Config(
        app,
        http=H11WithHeaderTimeout,
        host=settings.host,
        port=settings.port,
        log_level="warning",
        ws_max_size=65_536,
        h11_max_incomplete_event_size=16_384,
        timeout_keep_alive=KEEP_ALIVE_S,
        timeout_graceful_shutdown=GRACEFUL_HTTP_S,
    )
    server = _Server(config)
    # A simulated run in progress must give up within uvicorn's graceful wait (its request
    # would hold the stop for as long as the run takes, then find the writers closed).
    server.on_stop = ctx.stopping.set
    try:
        server.run(sockets=listeners)
    finally:
        for listener in listeners:
            listener.close()
        signals = getattr(server, "received", [])
        stop_started_s = time.monotonic()
        reason = f"signal {signal.Signals(signals[0]).name}" if signals else "server stopped"
        ctx.shutdown(reason, drain_timeout_s=DRAIN_TIMEOUT_S)
        log.warning("stopped (%s) in %.2f s", reason, time.monotonic() - stop_started_s)
    return 0


def bind_listener(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` (IPv6 for an address with a colon), as uvicorn
    would bind it; handed to uvicorn, which then serves both of the server's ports.

    Raises:
        OSError: when the address cannot be bound (in use, not this machine's).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(2048)
        sock.set_inheritable(True)
    except OSError:
        sock.close()
        raise
    return sock


def _db_name(settings: Settings) -> str:
    url = settings.resolved_database_url()
    return "SQLite " + url.removeprefix("sqlite:///") if url.startswith("sqlite") else "PostgreSQL"


def _start_viewer(ctx: ServerContext, settings: Settings, *, allow_lan: bool) -> str:
    """The 3D view in its own process (server.viewer.process); its path under this server."""
    from server.viewer.process import start_viewer

    try:
        return start_viewer(ctx, settings, allow_lan=allow_lan)
    except RuntimeError as exc:
        # The console falls back to its top-down map; the loop and the API are unaffected.
        log.error("the 3D view did not start: %s", exc)
        return "/viewer/ (not running)"
