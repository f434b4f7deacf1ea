"""Control-loop benchmarks behind `riso bench`: ``loop_p99_dev_ms``, ``loop_overruns_per_min``,
``input_latency_p99_ms`` and ``loop_p99_dev_load_ms``.

The server is set up as ``riso serve`` sets it up: ``build_context`` on a temporary SQLite file,
the app served by uvicorn on a thread on a free 127.0.0.1 port, a run started through the API
(so every tick is recorded), and the GIL switch interval of ``server.main``. The clients (browser
tabs in real use) run in a separate process, so that their own work does not compete with the
server for the GIL as no browser would. Nothing is printed; the functions return their figures.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import secrets
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

N_BUTTONS = 17
REPO_ROOT = Path(__file__).resolve().parents[2]
OPERATOR_HZ = 60.0
POLL_HZ = 5.0


def _percentile_ms(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    ordered = sorted(values)
    rank = q / 100.0 * (len(ordered) - 1)
    low = math.floor(rank)
    high = min(low + 1, len(ordered) - 1)
    return (ordered[low] + (ordered[high] - ordered[low]) * (rank - low)) * 1e3


@contextlib.contextmanager
def serve_in_thread(
    app: Any, host: str = "127.0.0.1", *, view_origin: bool = False
) -> Iterator[str]:
    """Serves ``app`` with uvicorn on a thread on a free port; yields the base URL.

    The listening socket is bound here (port 0) and handed to uvicorn, so there is no race for
    the port. With ``view_origin`` a second socket serves the 3D view's own origin
    (:func:`server.viewer.origin.with_view_origin`), as ``riso serve`` does; its port is then
    ``app.state.view_port``.
    """
    import uvicorn

    from server.http_protocol import KEEP_ALIVE_S
    from server.main import bind_listener

    sockets = [bind_listener(host, 0)]
    port = sockets[0].getsockname()[1]
    served = app
    if view_origin:
        from server.viewer.origin import with_view_origin

        sockets.append(bind_listener(host, 0))
        served = with_view_origin(app, sockets[1].getsockname()[1])
    config = uvicorn.Config(
        served,
        log_level="warning",
        lifespan="on",
        ws_max_size=65536,
        timeout_keep_alive=KEEP_ALIVE_S,
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(
        target=server.run, kwargs={"sockets": sockets}, name="uvicorn", daemon=True
    )
    thread.start()
    deadline = time.monotonic() + 10.0
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(10.0)
        for sock in sockets:
            sock.close()


def stick(k: int) -> list[float]:
    """A scripted operator: slow circles with the left stick, a little up and down."""
    phase = 2.0 * math.pi * k / 300.0
    return [0.6 * math.cos(phase), 0.6 * math.sin(phase), 0.0, 0.3 * math.sin(0.5 * phase)]


def gamepad_frame(seq: int, axes: list[float]) -> str:
    return json.dumps(
        {"type": "gamepad", "seq": seq, "t_ms": time.monotonic() * 1e3, "axes": axes,
         "buttons": [0.0] * N_BUTTONS}
    )  # fmt: skip


# --- the clients' process ------------------------------------------------------------------------
async def _ws_client(url: str, operator: bool, stop: asyncio.Event, counts: dict[str, int]) -> None:
    from websockets.asyncio.client import connect

    async with connect(url, max_size=2**20) as ws:

        async def read() -> None:
            async for message in ws:
                if '"type":"state"' in str(message)[:20]:
                    counts["states"] += 1
                else:
                    counts["other"] += 1

        reader = asyncio.create_task(read())
        counts["connected"] = 1
        period = 1.0 / OPERATOR_HZ
        next_s = time.monotonic()
        k = 0
        while not stop.is_set():
            if operator:
                await ws.send(gamepad_frame(k, stick(k)))
                counts["sent"] += 1
                k += 1
            next_s += period
            await asyncio.sleep(max(0.0, next_s - time.monotonic()))
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await reader


async def _poller(base_url: str, path: str, token: str, stop: asyncio.Event,
                  counts: dict[str, int]) -> None:  # fmt: skip
    import httpx

    from server.bench.clients import client_limits

    async with httpx.AsyncClient(
        limits=client_limits(),
        base_url=base_url,
        headers={"Authorization": f"Bearer {token}"},
        timeout=5.0,
    ) as client:
        counts["connected"] = 1
        next_s = time.monotonic()
        while not stop.is_set():
            resp = await client.get(path)
            counts["states" if resp.status_code == 200 else "other"] += 1
            next_s += 1.0 / POLL_HZ
            await asyncio.sleep(max(0.0, next_s - time.monotonic()))


async def _exporter(base_url: str, path: str, token: str, stop: asyncio.Event,
                    counts: dict[str, int]) -> None:  # fmt: skip
    """Downloads an export again and again, as fast as the server sends it."""
    import httpx

    async with httpx.AsyncClient(
        base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=120.0
    ) as client:
        counts["connected"] = 1
        while not stop.is_set():
            async with client.stream("GET", path) as resp:
                async for _ in resp.aiter_raw():
                    if stop.is_set():
                        break
                else:
                    counts["states" if resp.status_code == 200 else "other"] += 1


async def _clients(spec: dict[str, Any]) -> None:
    """Runs the clients; talks to the parent through stdin (commands) and stdout (JSON lines)."""
    stop = asyncio.Event()
    counts: list[dict[str, int]] = []
    tasks = []
    for i in range(spec["n_ws"]):
        c = {"states": 0, "other": 0, "sent": 0, "connected": 0}
        counts.append(c)
        tasks.append(asyncio.create_task(_ws_client(spec["ws_url"], i == 0, stop, c)))
    for _ in range(spec["n_pollers"]):
        c = {"states": 0, "other": 0, "sent": 0, "connected": 0}
        counts.append(c)
        tasks.append(asyncio.create_task(
            _poller(spec["base_url"], spec["state_path"], spec["token"], stop, c)
        ))  # fmt: skip
    for _ in range(spec.get("n_exporters", 0)):
        c = {"states": 0, "other": 0, "sent": 0, "connected": 0}
        counts.append(c)
        tasks.append(asyncio.create_task(
            _exporter(spec["base_url"], spec["export_path"], spec["token"], stop, c)
        ))  # fmt: skip
    while not all(c["connected"] for c in counts):
        if any(t.done() for t in tasks):
            break
        await asyncio.sleep(0.01)
    _reply({"event": "ready"})
    while True:
        command = (await asyncio.to_thread(sys.stdin.readline)).strip()
        if command == "mark":
            # Counters restart when the parent starts measuring: rates cover the measured window.
            for c in counts:
                c.update(states=0, other=0, sent=0)
            _reply({"event": "marked"})
        else:
            break
    stop.set()
    await asyncio.wait(tasks, timeout=5.0)
    errors = [repr(t.exception()) for t in tasks if t.done() and t.exception() is not None]
    _reply({"event": "done", "counts": counts, "errors": errors})


def _reply(message: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(message) + "\n")
    sys.stdout.flush()


def clients_main() -> None:
    """Entry point of the clients' process: the spec is the first line of stdin."""
    asyncio.run(_clients(json.loads(sys.stdin.readline())))


# --- the measurement -----------------------------------------------------------------------------
def _measure(
    ctx: Any, spec: dict[str, Any], seconds: float, entry: str = "server.bench.loop:clients_main"
) -> dict[str, Any]:
    """Connects the clients in a child process, measures the loop for ``seconds``.

    ``entry`` (``module:function``) is the clients' process entry point.
    """
    module, _, function = entry.partition(":")
    child = subprocess.Popen(
        [sys.executable, "-c", f"from {module} import {function}; {function}()"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO_ROOT,
    )
    assert child.stdin is not None and child.stdout is not None

    def ask(command: str) -> dict[str, Any]:
        assert child.stdin is not None and child.stdout is not None
        child.stdin.write(command + "\n")
        child.stdin.flush()
        line = child.stdout.readline()
        if not line:
            raise RuntimeError("the benchmark's clients process died")
        reply: dict[str, Any] = json.loads(line)
        return reply

    try:
        ask(json.dumps(spec))  # -> ready, once every client is connected
        time.sleep(1.0)  # everyone connected and streaming
        ask("mark")
        loop = ctx.loop
        loop.call(lambda: loop.stats.reset(loop.clock()))
        written0 = ctx.writer.stats().written
        t0 = time.monotonic()
        time.sleep(seconds)
        stats = loop.call(
            lambda: (list(loop.stats.deviations_s), list(loop.stats.latencies_s),
                     loop.stats.overruns, loop.stats.ticks)
        )  # fmt: skip
        elapsed = time.monotonic() - t0
        report = ask("stop")
        ctx.writer.flush(30.0)
        written = ctx.writer.stats().written - written0
    finally:
        try:
            child.wait(10.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
    deviations, latencies, overruns, ticks = stats
    deviations = [abs(d) for d in deviations]
    return {
        "elapsed_s": elapsed,
        "ticks": ticks,
        "p99_dev_ms": _percentile_ms(deviations, 99),
        "median_dev_ms": _percentile_ms(deviations, 50),
        "max_dev_ms": max(deviations) * 1e3 if deviations else math.nan,
        "overruns_per_min": overruns / (elapsed / 60.0),
        "latency_p99_ms": _percentile_ms(latencies, 99),
        "latency_median_ms": _percentile_ms(latencies, 50),
        "n_inputs_applied": len(latencies),
        "samples_written_per_s": written / elapsed,
        "client_counts": report["counts"],
        "client_errors": report["errors"],
    }


def bench_loop(seconds: float = 20.0, export_samples: int = 200_000) -> dict[str, Any]:
    """The 100 Hz loop of a served run, logging on, under three client loads.

    First three operator WebSocket clients read states and one of them sends gamepad snapshots
    at 60 Hz; then one operator plus ten dashboard viewers polling the run's state at 5 Hz each;
    then one operator while an experimenter downloads the study's samples export (another
    participant's ``export_samples`` samples and the run's own) again and again.

    Args:
        seconds: Measured duration of each of the two phases.

    Returns:
        ``loop_p99_dev_ms`` / ``loop_median_dev_ms`` (|tick start − scheduled|, ms),
        ``loop_overruns_per_min``, ``input_latency_p99_ms`` / ``input_latency_median_ms``
        (snapshot arrival → the tick that applied it, ms), ``loop_p99_dev_load_ms`` and
        ``loop_overruns_per_min_load`` for the second load, ``loop_p99_dev_export_ms`` and
        ``loop_max_dev_export_ms`` for the third, the slowest client's state rate
        ``ws_state_hz_min`` and ``poll_state_hz_min``, and the raw details of each phase under
        ``phases``.
    """
    import httpx

    from server.app import create_app
    from server.bench.clients import client_limits
    from server.bench.db import fill_samples
    from server.config import Settings
    from server.context import build_context

    sys.setswitchinterval(0.001)
    token = secrets.token_urlsafe(16)
    with tempfile.TemporaryDirectory(prefix="riso-bench-loop-") as directory:
        settings = Settings(data_dir=Path(directory), admin_token=token, database_url=None)
        ctx = build_context(settings)
        try:
            app = create_app(settings, context=ctx)
            with (
                serve_in_thread(app) as base_url,
                httpx.Client(
                    limits=client_limits(),
                    base_url=base_url,
                    headers={"Authorization": f"Bearer {token}"},
                    timeout=30.0,
                ) as api,
            ):
                study = api.post("/api/studies", json={"name": "bench"}).raise_for_status()
                participant = (
                    api.post(
                        f"/api/studies/{study.json()['id']}/participants", json={"code": "B01"}
                    )
                    .raise_for_status()
                    .json()
                )
                run = (
                    api.post(
                        f"/api/participants/{participant['id']}/runs",
                        json={"condition": participant["condition_order"][0], "seed": 1},
                    )
                    .raise_for_status()
                    .json()
                )
                api.post(f"/api/runs/{run['id']}/start").raise_for_status()
                ws_url = (
                    base_url.replace("http", "ws") + f"/ws/operator?token={run['operator_token']}"
                )
                spec = {"base_url": base_url, "ws_url": ws_url, "token": token,
                        "state_path": f"/api/runs/{run['id']}/state"}  # fmt: skip
                idle = _measure(ctx, {**spec, "n_ws": 3, "n_pollers": 0}, seconds)
                load = _measure(ctx, {**spec, "n_ws": 1, "n_pollers": 10}, seconds)
                other = (
                    api.post(
                        f"/api/studies/{study.json()['id']}/participants", json={"code": "B02"}
                    )
                    .raise_for_status()
                    .json()
                )
                other_run = api.post(
                    f"/api/participants/{other['id']}/runs",
                    json={"condition": other["condition_order"][0], "seed": 2},
                ).raise_for_status()
                fill_samples(ctx.engine, [other_run.json()["id"]], export_samples)
                export = _measure(
                    ctx,
                    {**spec, "n_ws": 1, "n_pollers": 0, "n_exporters": 1,
                     "export_path": f"/api/studies/{study.json()['id']}/export/samples.csv"},
                    seconds,
                )  # fmt: skip
                api.post(f"/api/runs/{run['id']}/finish").raise_for_status()
        finally:
            ctx.close()

    def slowest_hz(phase: dict[str, Any], clients: slice) -> float:
        # The clients' counters are in order: the WebSocket clients first, then the pollers.
        chosen = phase["client_counts"][clients]
        return min(c["states"] for c in chosen) / phase["elapsed_s"] if chosen else math.nan

    return {
        "loop_p99_dev_ms": idle["p99_dev_ms"],
        "loop_median_dev_ms": idle["median_dev_ms"],
        "loop_overruns_per_min": idle["overruns_per_min"],
        "input_latency_p99_ms": idle["latency_p99_ms"],
        "input_latency_median_ms": idle["latency_median_ms"],
        "loop_p99_dev_load_ms": load["p99_dev_ms"],
        "loop_overruns_per_min_load": load["overruns_per_min"],
        "input_latency_p99_load_ms": load["latency_p99_ms"],
        "ws_state_hz_min": slowest_hz(idle, slice(0, 3)),
        "poll_state_hz_min": slowest_hz(load, slice(1, None)),
        "loop_p99_dev_export_ms": export["p99_dev_ms"],
        "loop_max_dev_export_ms": export["max_dev_ms"],
        "exports_completed": export["client_counts"][1]["states"],
        "phases": {"idle": idle, "load": load, "export": export},
    }
