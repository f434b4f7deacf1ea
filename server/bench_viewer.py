"""3D-view benchmarks behind `riso bench`: ``viser_fps`` and ``loop_p99_dev_viewer_ms``.

Both connect a real viser client (a websocket client speaking viser's subprotocol that receives
and discards every message, as a browser tab would) so that the server really serialises and
sends each update. Nothing is printed; the functions return their figures.
"""

from __future__ import annotations

import contextlib
import secrets
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import viser

from riso_control.catalog import by_name
from riso_control.controller import Controller, TickRecord
from riso_control.input_mapping import N_BUTTONS, GamepadSnapshot
from riso_control.records import ObjectView
from riso_control.sim.world import Simulator, random_layout
from riso_control.station import SimBackend, Station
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


@contextlib.contextmanager
def viser_client(port: int) -> Iterator[dict[str, int]]:
    """A connected viser websocket client that drains messages on its own thread.

    Yields a dict whose ``messages`` / ``bytes`` counters grow as updates arrive.
    """
    from websockets.sync.client import connect

    counters = {"messages": 0, "bytes": 0}
    ws = connect(
        f"ws://127.0.0.1:{port}",
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        max_size=None,
        open_timeout=10,
    )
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


@contextlib.contextmanager
def _connected(viewer: Any) -> Iterator[dict[str, int]]:
    port = viewer.server.get_port()
    with viser_client(port) as counters:
        deadline = time.monotonic() + 10.0
        while not viewer.server.get_clients() and time.monotonic() < deadline:
            time.sleep(0.05)
        yield counters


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
        from server.loop import LoopView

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
    """Scene update frames per second the writer thread completes, 15 objects, client connected.

    Every frame gets a different tick of a moving arm, so every frame really sends the arm,
    gripper, arrows, alignment, labels and GUI readouts. ``rate_hz`` is the writer's target.
    """
    from server.viewer import make_viewer

    records, views = scripted_ticks()
    catalog = by_name(load_protocol("riso-2023").catalog())
    viewer = make_viewer(_CyclingSource(records, views), port=_free_port(), catalog=catalog,
                         rate_hz=rate_hz, use_meshes=False)  # fmt: skip
    try:
        with _connected(viewer) as counters:
            time.sleep(1.0)  # the initial scene goes out first
            frames0, messages0 = viewer.frames, counters["messages"]
            t0 = time.monotonic()
            time.sleep(duration_s)
            frames = viewer.frames - frames0
            elapsed = time.monotonic() - t0
            if counters["messages"] == messages0:
                raise RuntimeError("the viser client received nothing: the view is not sending")
        return frames / elapsed
    finally:
        viewer.stop()


def loop_p99_dev_viewer_ms(duration_s: float = 10.0) -> float:
    """p99 of |tick start − scheduled| [ms] of the 100 Hz loop with the 3D view connected.

    A full server context (temporary SQLite database, sample writer, DB worker) runs a shared-
    control run with recording on, driven by a scripted operator at 60 Hz, while the viewer
    streams it to a connected viser client.
    """
    from server import models
    from server.config import Settings
    from server.context import build_context, layout_to_json
    from server.recording import RunRecorder
    from server.viewer import start_viewer, stop_viewer

    with tempfile.TemporaryDirectory(prefix="riso-bench-viewer-") as directory:
        settings = Settings(data_dir=Path(directory), viser_port=_free_port(),
                            admin_token=secrets.token_hex(8))  # fmt: skip
        ctx = build_context(settings)
        stop_feed = threading.Event()
        try:
            protocol = ctx.protocol("riso-2023")
            layout = random_layout(protocol.catalog(), 1)
            with ctx.sessions.begin() as session:
                study = models.Study(name="bench", protocol=protocol.name, protocol_spec={})
                participant = models.Participant(
                    study=study, code="B01", condition_order=["shared"], position=0
                )
                run = models.Run(
                    participant=participant, condition="shared", seed=1,
                    layout=layout_to_json(layout), operator_token_hash=secrets.token_hex(32),
                    n_objects=len(layout), status="running",
                )  # fmt: skip
                session.add(run)
                session.flush()
                run_id = run.id
            backend = ctx.make_backend(protocol, layout)
            config = protocol.controller_config("shared")

            station = Station(backend, Controller(config), trial_timeout_s=protocol.trial_timeout_s)

            def load() -> None:
                ctx.loop.load(run_id, station)
                ctx.loop.begin_recording(
                    lambda t0_s: RunRecorder(run_id, ctx.writer, ctx.db, t0_s=t0_s)
                )

            ctx.loop.call(load)
            ctx.loop.set_console(visible=True, gamepad=True, connected=True)

            def feed() -> None:
                k = 0
                while not stop_feed.wait(1.0 / 60.0):
                    snap = GamepadSnapshot(_stick(k), (0.0,) * N_BUTTONS)
                    ctx.loop.submit_input(run_id, snap, k)
                    k += 1

            feeder = threading.Thread(target=feed, name="bench-operator", daemon=True)
            feeder.start()
            start_viewer(ctx, settings)
            with _connected(ctx.viewer):
                time.sleep(1.0)
                ctx.loop.stats.reset(ctx.loop.clock())
                time.sleep(duration_s)
                deviations = np.abs(np.array(ctx.loop.stats.deviations_s))
            stop_feed.set()
            feeder.join(2.0)
            return float(np.percentile(deviations, 99) * 1e3)
        finally:
            stop_feed.set()
            stop_viewer(ctx)
            ctx.close()
