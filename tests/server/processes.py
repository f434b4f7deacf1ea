"""``riso serve`` as a real process for the station, signal and storage-fault tests.

Each server is its own process on free loopback ports with its own environment (data
directory, station, database URL, spool directory), driven over REST and the operator socket as
a lab drives it. PostgreSQL servers get a throwaway schema through the URL's ``options``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx

from server.bench.clients import client_limits
from tests.server.test_crash_safety import (
    ADMIN_TOKEN,
    AUTH,
    Operator,
    Served,
    _free_port,
    _operator,
)

RISO = Path(sys.executable).parent / "riso"

__all__ = ["AUTH", "Operator", "Proc", "_operator", "new_run", "pg_url", "serve", "try_serve"]


@dataclass
class Proc:
    """A ``riso serve`` that is expected to refuse to start."""

    returncode: int
    output: str
    seconds: float


def pg_url(base_url: str, schema: str) -> str:
    """The PostgreSQL URL with ``schema`` first on the search path of every connection."""
    sep = "&" if "?" in base_url else "?"
    return f"{base_url}{sep}options={quote(f'-csearch_path={schema}')}"


def _env(data_dir: Path, extra: dict[str, str] | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RISO_")}
    env.update(RISO_DATA_DIR=str(data_dir), RISO_ADMIN_TOKEN=ADMIN_TOKEN)
    env.update(extra or {})
    return env


def _serve_argv() -> list[str]:
    """``riso serve`` on three free loopback ports: the API, the 3D view's origin and viser."""
    return [str(RISO), "serve", "--port", str(_free_port()), "--view-port", str(_free_port()),
            "--viser-port", str(_free_port())]  # fmt: skip


def serve(
    data_dir: Path, env: dict[str, str] | None = None, *, log_dir: Path | None = None
) -> Served:
    """Starts ``riso serve`` and waits until ``/api/health`` answers (60 s at most)."""
    argv = _serve_argv()
    port = int(argv[argv.index("--port") + 1])
    log_path = (log_dir or data_dir.parent) / f"serve-{port}.log"
    with log_path.open("wb") as out:
        process = subprocess.Popen(
            argv,
            env=_env(data_dir, env),
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    base_url = f"http://127.0.0.1:{port}"
    api = httpx.Client(limits=client_limits(), base_url=base_url, headers=AUTH, timeout=30.0)
    deadline_s = time.monotonic() + 60.0
    while True:
        if process.poll() is not None:
            raise AssertionError(f"riso serve exited: {log_path.read_text(errors='replace')}")
        with contextlib.suppress(httpx.TransportError):
            if api.get("/api/health").status_code == 200:
                return Served(process, base_url, api, log_path)
        if time.monotonic() > deadline_s:
            process.kill()
            raise AssertionError("riso serve did not answer /api/health within 60 s")
        time.sleep(0.1)


def try_serve(data_dir: Path, env: dict[str, str] | None = None, timeout_s: float = 60.0) -> Proc:
    """Runs a ``riso serve`` that should refuse; returns its exit code and output."""
    started_s = time.monotonic()
    done = subprocess.run(
        _serve_argv(),
        env=_env(data_dir, env),
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    return Proc(done.returncode, done.stdout + done.stderr, time.monotonic() - started_s)


def new_run(api: httpx.Client, name: str, *, seed: int = 3) -> dict[str, Any]:
    """A study with one participant and their first run, started; returns the run."""
    study = api.post("/api/studies", json={"name": name})
    assert study.status_code == 201, study.text
    participant = api.post(f"/api/studies/{study.json()['id']}/participants", json={"code": "P01"})
    assert participant.status_code == 201, participant.text
    condition = participant.json()["condition_order"][0]
    created = api.post(
        f"/api/participants/{participant.json()['id']}/runs",
        json={"condition": condition, "seed": seed},
    )
    assert created.status_code == 201, created.text
    run: dict[str, Any] = created.json()
    started = api.post(f"/api/runs/{run['id']}/start")
    assert started.status_code == 200, started.text
    return run


def stop(served: Served, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> tuple[int, float]:
    """Sends ``sig`` and waits for the exit; returns (exit code, seconds from signal to exit)."""
    sent_s = time.monotonic()
    served.process.send_signal(sig)
    try:
        code = served.process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        served.process.kill()
        served.process.wait(5)
        raise AssertionError(f"riso serve did not exit within {timeout_s} s of {sig}") from None
    finally:
        served.api.close()
    return code, time.monotonic() - sent_s
