"""3D-view benchmarks behind `riso bench`: ``viser_fps`` and ``loop_p99_dev_viewer_ms``.

Both connect a real viser client (a websocket client speaking viser's subprotocol that sends a
camera report, as a browser does on connecting, then receives and discards every message, as a
browser tab would) so that the viewer really serialises and sends each update. The loop figure
goes through the whole path a lab uses: the viewer's own process, the main server's proxy under
``/viewer/``, a session opened with the run's operator token, the client in a separate process.
Nothing is printed; the functions return their figures.
"""

from __future__ import annotations

import contextlib
import secrets
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import viser

from riso_control.backends.sim import SimBackend
from riso_control.controller import Controller, TickRecord
from riso_control.input_mapping import N_BUTTONS, GamepadSnapshot
from riso_control.records import ObjectView
from riso_control.scene import random_layout
from riso_control.sim.world import Simulator
from riso_control.station import Station
from studies.protocol import load_protocol

N_OBJECTS = 15


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _stick(k: int) -> tuple[float, ...]:
    """A scripted operator: slow circles with the left stick, a little up and down."""
    phase = 2.0 * np.pi * k / 300.0
    return (0.6 * float(np.cos(phase)), 0.6 * float(np.sin(phase)), 0.0,
            0.3 * float(np.sin(0.5 * phase)))  # fmt: skip


def camera_message(width_px: int = 1280, height_px: int = 800) -> bytes:
    """viser's ``ViewerCameraMessage`` as a browser sends it on connecting (msgpack).

    viser counts a socket as a client (and calls its connect callbacks) only once it has
    reported its camera.
    """
    import msgspec

    return msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [1.5, 0.9, 1.0],
        "fov": 0.9, "near": 0.01, "far": 100.0, "image_height": height_px,
        "image_width": width_px, "look_at": [0.45, -0.1, 0.15], "up_direction": [0.0, 0.0, 1.0],
    })  # fmt: skip


@contextlib.contextmanager
def viser_client(url: str, headers: dict[str, str] | None = None) -> Iterator[dict[str, int]]:
    """A connected viser websocket client that drains messages on its own thread.

    Args:
        url: ``ws://`` address (viser's own, or the proxy's ``/viewer/s/<id>``).
        headers: extra handshake headers (the proxy's key and role, or a session cookie).

    Yields a dict whose ``messages`` / ``bytes`` counters grow as updates arrive.
    """
    from websockets.sync.client import connect

    counters = {"messages": 0, "bytes": 0}
    ws = connect(
        url,
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        additional_headers=headers or {},
        max_size=None,
        open_timeout=10,
    )
    ws.send(camera_message())
    stop = threading.Event()

    def drain() -> None:
        while not stop.is_set():
            try:
                msg = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:
                return
            counters["messages"] += 1
            counters["bytes"] += len(msg)

    thread = threading.Thread(target=drain, name="viser-bench-client", daemon=True)
    thread.start()
    try:
        yield counters
    finally:
        stop.set()
        ws.close()
        thread.join(2.0)


def scripted_ticks(n_ticks: int = 600) -> tuple[list[TickRecord], list[tuple[ObjectView, ...]]]:
    """Records of the 15-object scene with the arm moving every tick (a scripted operator)."""
    protocol = load_protocol("riso-2023")
    specs = protocol.catalog()
    station = Station(
        SimBackend(Simulator(specs, random_layout(specs, 0))),
        Controller(protocol.controller_config("shared")),
    )
    records, views = [], []
    for k in range(n_ticks):
        tick = station.tick(GamepadSnapshot(_stick(k), (0.0,) * N_BUTTONS))
        records.append(tick.record)
        views.append(tuple(station.backend.objects()))
    return records, views


class _CyclingSource:
    """Stands in for ``ControlLoop.view``: a new recorded tick at every call, round and round."""

    def __init__(self, records: list[TickRecord], views: list[tuple[ObjectView, ...]]) -> None:
        self.records = records
        self.views = views
        self.i = 0

    def __call__(self) -> Any:
        from riso_control.input_mapping import OperatorCommand
        from riso_control.records import RobotCommand
        from riso_control.station import StationTick
        from server.loop.control_loop import LoopView

        k = self.i % len(self.records)
        self.i += 1
        tick = StationTick(
            self.records[k],
            RobotCommand(np.zeros(7), 0.0, 0.0),
            OperatorCommand.idle(),
            GamepadSnapshot.neutral(),
        )
        return LoopView(tick, None, "running", k, True, self.views[k])


def viser_fps(duration_s: float = 5.0, rate_hz: float = 40.0) -> float:
    """Frames per second the viewer's writer completes, 15 objects, one operator client.

    The viewer runs in its own process as in ``riso serve`` (with the Panda's meshes when they
    are installed); every frame gets a different tick of a moving arm, so every frame really
    sends the arm, gripper, arrows, alignment, labels and the client's following camera.
    ``rate_hz`` is the writer's target.
    """
    from server.viewer.process import KEY_HEADER, ROLE_HEADER, SESSION_HEADER, ViewerProcess

    records, views = scripted_ticks()
    viewer = ViewerProcess(_CyclingSource(records, views), port=_free_port(), rate_hz=rate_hz)
    viewer.start()
    headers = {KEY_HEADER: viewer.secret, ROLE_HEADER: "operator", SESSION_HEADER: "bench"}
    try:
        with viser_client(f"ws://127.0.0.1:{viewer.port}", headers) as counters:
            deadline = time.monotonic() + 20.0
            while not viewer.status()["clients"] and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(1.0)  # the initial scene goes out first
            frames0, messages0 = viewer.status()["frames"], counters["messages"]
            t0 = time.monotonic()
            time.sleep(duration_s)
            frames = viewer.status()["frames"] - frames0
            elapsed = time.monotonic() - t0
            if counters["messages"] == messages0:
                raise RuntimeError("the viser client received nothing: the view is not sending")
        return float(frames / elapsed)
    finally:
        viewer.stop()


# --- the loop with a viewer connected ---------------------------------------------------------
async def _proxied_viewer(base_url: str, token: str, stop: Any, counts: dict[str, int]) -> None:
    """A browser's 3D view through the proxy: a session with ``token``, then viser's socket."""
    import httpx
    from websockets.asyncio.client import connect

    from server.bench.clients import client_limits

    async with httpx.AsyncClient(limits=client_limits(), base_url=base_url, timeout=30.0) as http:
        resp = await http.post("/viewer/session", headers={"Authorization": f"Bearer {token}"})
        resp.raise_for_status()
        cookie = "; ".join(f"{k}={v}" for k, v in resp.cookies.items())
        path = resp.json()["url"].rstrip("/")
    ws_url = base_url.replace("http", "ws") + path
    async with connect(ws_url, subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
                       additional_headers={"Cookie": cookie, "Origin": base_url},
                       max_size=None) as ws:  # fmt: skip
        await ws.send(camera_message())
        counts["connected"] = 1
        while not stop.is_set():
            try:
                import asyncio

                message = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            counts["states"] += 1
            counts["sent"] += len(message)


async def _clients_with_viewer(spec: dict[str, Any]) -> None:
    """The loop benchmark's clients, plus (``spec["viewer"]``) a 3D view through the proxy."""
    import asyncio

    from server.bench.loop import _clients

    stop = asyncio.Event()
    counts = {"states": 0, "other": 0, "sent": 0, "connected": 0}
    task = None
    if spec.get("viewer"):
        task = asyncio.create_task(_proxied_viewer(spec["base_url"], spec["viewer_token"], stop,
                                                   counts))  # fmt: skip
        while not counts["connected"] and not task.done():
            await asyncio.sleep(0.05)
        if task.done():
            task.result()  # raises what went wrong
        # The initial scene (meshes: a few MB) is through once nothing has arrived for a
        # second; an idle arm sends nothing more until the operator moves it.
        quiet_since, last_bytes = time.monotonic(), -1
        deadline = time.monotonic() + 60.0
        while time.monotonic() - quiet_since < 1.0 and time.monotonic() < deadline:
            if counts["sent"] != last_bytes:
                quiet_since, last_bytes = time.monotonic(), counts["sent"]
            if task.done():
                task.result()
            await asyncio.sleep(0.05)
    try:
        await _clients(spec)
    finally:
        stop.set()
        if task is not None:
            await asyncio.wait([task], timeout=5.0)


def viewer_clients_main() -> None:
    """Entry point of the clients' process (the spec is the first line of stdin)."""
    import asyncio
    import json
    import sys

    asyncio.run(_clients_with_viewer(json.loads(sys.stdin.readline())))


def bench_loop_viewer(seconds: float = 10.0, rounds: int = 3) -> dict[str, Any]:
    """The 100 Hz loop of a served run with and without a 3D view connected, back to back.

    One server as ``riso serve`` builds it (the viewer in its own process), a run started
    through the API and recorded, three operator sockets (one sending at 60 Hz) as in
    ``loop_p99_dev_ms``; each round measures ``seconds`` without and then with a 3D view
    opened through the proxy with the run's operator token. On a machine whose vCPUs are
    descheduled (a bare sleep loop misses by several ms) only the back-to-back comparison means
    anything, so both medians are returned.

    Returns:
        ``loop_p99_dev_viewer_ms`` and ``loop_p99_dev_viewer_idle_ms`` (medians over the
        rounds), the per-round figures, and the viewer's frames per second while connected.
    """
    import statistics

    import httpx

    from server.app import create_app
    from server.bench.clients import client_limits
    from server.bench.loop import _measure, serve_in_thread
    from server.config import Settings
    from server.context import build_context
    from server.viewer.process import start_viewer, stop_viewer

    sys.setswitchinterval(0.001)
    token = secrets.token_urlsafe(16)
    with_viewer: list[float] = []
    without: list[float] = []
    fps: list[float] = []
    with tempfile.TemporaryDirectory(prefix="riso-bench-viewer-") as directory:
        settings = Settings(data_dir=Path(directory), admin_token=token, database_url=None,
                            viser_port=_free_port())  # fmt: skip
        ctx = build_context(settings)
        try:
            start_viewer(ctx, settings)
            app = create_app(settings, context=ctx)
            with (
                serve_in_thread(app) as base_url,
                httpx.Client(
                    limits=client_limits(),
                    base_url=base_url,
                    headers={"Authorization": f"Bearer {token}"},
                    timeout=30.0,
                ) as api,  # fmt: skip
            ):
                study = api.post("/api/studies", json={"name": "bench"}).raise_for_status()
                participant = api.post(f"/api/studies/{study.json()['id']}/participants",
                                       json={"code": "B01"}).raise_for_status().json()  # fmt: skip
                run = api.post(f"/api/participants/{participant['id']}/runs",
                               json={"condition": participant["condition_order"][0], "seed": 1},
                               ).raise_for_status().json()  # fmt: skip
                api.post(f"/api/runs/{run['id']}/start").raise_for_status()
                ws_url = (
                    base_url.replace("http", "ws") + f"/ws/operator?token={run['operator_token']}"
                )
                spec = {"base_url": base_url, "ws_url": ws_url, "token": token,
                        "state_path": f"/api/runs/{run['id']}/state", "n_ws": 3,
                        "n_pollers": 0, "viewer_token": run["operator_token"]}  # fmt: skip
                entry = "server.bench.viewer:viewer_clients_main"
                viewer = ctx.viewer
                assert viewer is not None
                for _ in range(rounds):
                    without.append(_measure(ctx, {**spec, "viewer": False}, seconds,
                                            entry=entry)["p99_dev_ms"])  # fmt: skip
                    frames0 = viewer.status()["frames"]
                    t0 = time.monotonic()
                    with_viewer.append(_measure(ctx, {**spec, "viewer": True}, seconds,
                                                entry=entry)["p99_dev_ms"])  # fmt: skip
                    fps.append((viewer.status()["frames"] - frames0)
                               / (time.monotonic() - t0))  # fmt: skip
                api.post(f"/api/runs/{run['id']}/finish").raise_for_status()
        finally:
            stop_viewer(ctx)
            ctx.close()
    return {
        "loop_p99_dev_viewer_ms": statistics.median(with_viewer),
        "loop_p99_dev_viewer_idle_ms": statistics.median(without),
        "rounds_viewer_ms": with_viewer,
        "rounds_idle_ms": without,
        "viewer_fps_connected": statistics.median(fps),
    }


def loop_p99_dev_viewer_ms(duration_s: float = 10.0) -> float:
    """p99 of |tick start − scheduled| [ms] of the 100 Hz loop with the 3D view connected."""
    return float(bench_loop_viewer(duration_s, rounds=1)["loop_p99_dev_viewer_ms"])
