"""The 3D view in its own process, so that nothing it does can slow the control loop.

Building the scene, serialising viser's messages and serving its sockets all hold a Python
interpreter; in the loop's process they competed with the loop for it (p99 6.9 ms with a viewer
connected against 0.74 ms idle, issue 14). Here they run in a child process started with
``spawn`` (a fresh interpreter: no copied threads or locks from the server). The server's side
is a feeder thread copying the loop's latest view into shared memory at the viewer's rate
(:mod:`server.viewer.feed`) and a control pipe that only HTTP handlers and tests use; the loop
thread itself never touches either.

The child binds viser on loopback only and accepts only sockets that carry this process's
secret, which only the main server's proxy (:mod:`server.viewer.proxy`) knows.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import multiprocessing
import os
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any

from server.viewer.feed import FrameFeeder, FrameReader, FrameSlot

log = logging.getLogger(__name__)

#: How long the child may take to import viser, load the meshes and bind its port [s] (a
#: loaded two-core machine needed about 8 s; ours, with a wide margin).
START_TIMEOUT_S = 120.0
#: The viewer's process's nice value (ours: low enough that the loop's process wins every
#: contended wake-up, high enough that the view still gets its 40 frames/s on an idle core).
VIEWER_NICE = 10
#: Headers the main server's proxy sets on the upstream socket (the viewer's process checks them).
KEY_HEADER = "X-Riso-Viewer-Key"
ROLE_HEADER = "X-Riso-Viewer-Role"
SESSION_HEADER = "X-Riso-Viewer-Session"
ROLES = ("admin", "operator")
CLOSE_UNAUTHORISED = 4401


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ChildConfig:
    """What the viewer's process needs (picklable: it crosses the spawn boundary)."""

    host: str
    port: int
    secret: str
    database_url: str | None
    rate_hz: float
    use_meshes: bool
    parent_pid: int
    log_level: int


def child_main(config: ChildConfig, buffer: Any, conn: Any) -> None:
    """Entry point of the viewer's process: viser, the viewer and the control pipe."""
    # The view yields the CPU to the loop: with two cores a busy viewer otherwise delays the
    # loop's wake-ups (its median lateness rose from 0.14 to 0.6 ms on the development VM).
    # Set first, so that every thread viser starts inherits it (Linux keeps nice per thread).
    with contextlib.suppress(OSError):
        os.nice(VIEWER_NICE)
    logging.basicConfig(
        level=config.log_level, format="%(asctime)s %(levelname)s %(name)s [viewer]: %(message)s"
    )
    for noisy in ("websockets", "trimesh", "yourdfpy", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    import viser

    from riso_control.catalog import by_name, load_catalog
    from server.viewer.app import Viewer

    sessions = None
    if config.database_url is not None:
        from server.db.engine import make_engine, make_session_factory

        # Reads only (run list, a replay's samples); its own connections, off the loop's.
        sessions = make_session_factory(make_engine(config.database_url))
    server = viser.ViserServer(host=config.host, port=config.port, label="RISO 3D view",
                               verbose=False)  # fmt: skip
    viewer = Viewer(
        server,
        FrameReader(FrameSlot(buffer)),
        by_name(load_catalog()),
        secret=config.secret,
        sessions=sessions,
        rate_hz=config.rate_hz,
        use_meshes=config.use_meshes,
    )
    viewer.start()
    conn.send({"event": "ready", "port": server.get_port(), "mesh_reason": viewer.mesh_reason})
    try:
        while True:
            if os.getppid() != config.parent_pid:
                break  # the server is gone: nobody to show anything to
            if not conn.poll(0.5):
                continue
            try:
                message = conn.recv()
            except EOFError:
                break
            op = message.get("op")
            if op == "stop":
                conn.send({"ok": True})
                break
            if op == "status":
                conn.send(viewer.status())
            elif op == "camera":
                viewer.request("camera", None, (str(message["session"]), bool(message["top"])))
                conn.send({"ok": True})
            else:
                conn.send({"error": f"unknown op {op!r}"})
    finally:
        viewer.stop()


class ViewerProcess:
    """The server's handle on the viewer's process.

    Args:
        source: returns the loop's current ``LoopView`` (``lambda: loop.view``).
        port: viser's port (the next free one from here is taken).
        host: viser's interface; loopback unless ``allow_lan``.
        database_url: for the replay's reads (None: no replay).
        rate_hz: the view's frame rate, and the rate the loop's state is copied at.
        use_meshes: try the Panda's real meshes.
        allow_lan: let ``host`` be a non-loopback interface (sockets still need the secret).

    Raises:
        ValueError: when ``host`` is not loopback and ``allow_lan`` is False.
    """

    def __init__(
        self,
        source: Any,
        *,
        port: int,
        host: str = "127.0.0.1",
        database_url: str | None = None,
        rate_hz: float = 40.0,
        use_meshes: bool = True,
        allow_lan: bool = False,
    ) -> None:
        if not is_loopback(host) and not allow_lan:
            raise ValueError(
                f"refusing to bind the 3D view to {host}: it is served through the main "
                "server's /viewer/ path; set RISO_VISER_HOST to a loopback address (or pass "
                "--allow-lan)"
            )
        self.source = source
        self.host = host
        self.requested_port = port
        self.database_url = database_url
        self.rate_hz = rate_hz
        self.use_meshes = use_meshes
        self.secret = secrets.token_urlsafe(32)
        self.port: int | None = None
        self.mesh_reason = ""
        self._ctx = multiprocessing.get_context("spawn")
        self._process: Any = None
        self._conn: Any = None
        self._lock = threading.Lock()
        self.slot = FrameSlot.create(self._ctx)
        self.feeder = FrameFeeder(source, self.slot, rate_hz=rate_hz)

    @property
    def url(self) -> str:
        """viser's own loopback address (reachable only with the secret: use the proxy)."""
        return f"http://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Spawn the child and wait until viser listens (the loop runs on meanwhile)."""
        parent_conn, child_conn = self._ctx.Pipe()
        config = ChildConfig(
            host=self.host,
            port=self.requested_port,
            secret=self.secret,
            database_url=self.database_url,
            rate_hz=self.rate_hz,
            use_meshes=self.use_meshes,
            parent_pid=os.getpid(),
            log_level=logging.getLogger().getEffectiveLevel(),
        )
        self._process = self._ctx.Process(
            target=child_main,
            args=(config, self.slot.buffer, child_conn),
            name="riso-viewer",
            daemon=True,
        )
        self._process.start()
        child_conn.close()
        self._conn = parent_conn
        # The loop's state goes out from now on, so the first frame is there when viser is.
        self.feeder.start()
        deadline = time.monotonic() + timeout_s
        while not parent_conn.poll(0.2):
            if not self._process.is_alive():
                raise RuntimeError(f"the 3D view's process exited ({self._process.exitcode})")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the 3D view did not start within {timeout_s:.0f} s")
        try:
            ready = parent_conn.recv()
        except EOFError as exc:
            self.stop()
            raise RuntimeError("the 3D view's process died while starting") from exc
        self.port = int(ready["port"])
        self.mesh_reason = str(ready.get("mesh_reason", ""))

    def command(self, message: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
        """One request to the child and its reply (HTTP handlers and tests; never the loop).

        Raises:
            RuntimeError: when the child is not running or does not answer in time.
        """
        with self._lock:
            if not self.alive or self._conn is None:
                raise RuntimeError("the 3D view's process is not running")
            try:
                self._conn.send(message)
                if not self._conn.poll(timeout_s):
                    raise RuntimeError("the 3D view's process did not answer")
                reply: dict[str, Any] = self._conn.recv()
            except (EOFError, OSError, BrokenPipeError) as exc:
                raise RuntimeError(f"the 3D view's process went away: {exc}") from exc
            return reply

    def status(self) -> dict[str, Any]:
        return self.command({"op": "status"})

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the feeder and the child (politely, then by force)."""
        self.feeder.stop()
        proc = self._process
        if proc is None:
            return
        if proc.is_alive():
            with contextlib.suppress(RuntimeError):
                self.command({"op": "stop"}, timeout_s=timeout_s)
            proc.join(timeout_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(2.0)
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
        self._process = None


def start_viewer(ctx: Any, settings: Any, *, allow_lan: bool = False) -> str:
    """Start the 3D view of ``ctx.loop`` in its own process; keep it on ``ctx.viewer``.

    Returns:
        The path the browsers use, under the main server (``/viewer/``).

    Raises:
        ValueError: for a non-loopback ``settings.viser_host`` without ``allow_lan``.
    """
    loop = ctx.loop
    viewer = ViewerProcess(
        lambda: loop.view,
        port=int(settings.viser_port),
        host=str(settings.viser_host),
        database_url=settings.resolved_database_url(),
        allow_lan=allow_lan,
    )
    viewer.start()
    ctx.viewer = viewer
    if viewer.port != int(settings.viser_port):
        log.warning("viser port %d was taken; the 3D view's process listens on %d",
                    settings.viser_port, viewer.port)  # fmt: skip
    log.info("3D view (process %s) on %s, served at /viewer/", viewer.pid, viewer.url)
    return "/viewer/"


def stop_viewer(ctx: Any) -> None:
    """Stop the viewer started by :func:`start_viewer`, if any."""
    viewer = getattr(ctx, "viewer", None)
    if isinstance(viewer, ViewerProcess):
        viewer.stop()
        ctx.viewer = None
