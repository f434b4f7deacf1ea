"""``riso serve --backend hardware`` end to end against franky-sim and the pad firmware emulator.

The server is the real command in its own process, configured by a ``rig.toml`` that points the
arm and hand at franky-sim on 127.0.0.1 and the pad regulator at the emulator's pseudo-terminal
(no camera: the run's planned layout stands in for detection). The test is the experimenter and
the operator: REST to create and start a run, the operator WebSocket to drive, REST to finish.
"""

from __future__ import annotations

import itertools
import json
import os
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from riso_control.input_mapping import BUTTON_LB, N_BUTTONS
from server.bench.clients import client_limits

pytestmark = [pytest.mark.franky_sim, pytest.mark.serial_emulator, pytest.mark.timeout(180)]

ROOT = Path(__file__).resolve().parents[2]
ADMIN_TOKEN = "hardware-e2e-admin-token-" + "x" * 16
AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
FORWARD = [0.0, -1.0, 0.0, 0.0]
NEUTRAL = [0.0, 0.0, 0.0, 0.0]
PSI = [-13.0, -9.0, -4.5, 0.0, 1.5, 2.9]
VOLTS = [0.00, 1.85, 3.95, 6.00, 7.95, 10.00]

RIG_TOML = """\
[robot]
host = "{host}"
kind = "fr3"
relative_dynamics_factor = 0.1
realtime = false
home_q_rad = [0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398]

[hand]
grasp_force_n = 20.0

[pressure]
port = "{port}"
calibration_psi = {psi}
calibration_volts = {volts}
safe_min_psi = -13.0
safe_max_psi = 2.9
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _riso() -> list[str]:
    """The ``riso`` command of this environment (its console script, else the module)."""
    script = Path(sys.executable).with_name("riso")
    return [str(script)] if script.exists() else [sys.executable, "-m", "server.cli"]


def wait_until(predicate: Callable[[], bool], what: str, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


@dataclass
class Console:
    """The operator's console: reads every state message on a thread, sends gamepad frames."""

    ws: Any
    states: list[dict[str, Any]] = field(default_factory=list)
    errors: list[dict[str, Any]] = field(default_factory=list)
    seq: Iterator[int] = field(default_factory=lambda: itertools.count(1))
    last_seq: int = 0

    def __post_init__(self) -> None:
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for message in self.ws:
                data = json.loads(message)
                (self.states if data["type"] == "state" else self.errors).append(data)
        except Exception:
            return

    def send(self, axes: list[float], buttons: list[float] | None = None) -> None:
        self.last_seq = next(self.seq)
        frame = {
            "type": "gamepad",
            "seq": self.last_seq,
            "t_ms": time.monotonic() * 1e3,
            "axes": axes,
            "buttons": buttons or [0.0] * N_BUTTONS,
        }
        self.ws.send(json.dumps(frame))

    def hold_until(
        self,
        axes: list[float],
        done: Callable[[dict[str, Any]], bool],
        what: str,
        hz: float = 60.0,
        wall_timeout_s: float = 30.0,
    ) -> None:
        """Send ``axes`` at ``hz`` until the latest state satisfies ``done``.

        Not for a fixed time: franky-sim runs slower than real time, by how much depends on the
        machine's load, and the states' ``t_s`` is the run's measured (wall) time, so a timed
        hold drives the arm a distance that varies with the load (6 mm in one CI run, 10 cm on
        a quiet machine)."""
        wait_until(lambda: bool(self.states), "a state message")
        wall_end = time.monotonic() + wall_timeout_s
        while not done(self.states[-1]):
            if time.monotonic() > wall_end:
                raise AssertionError(f"{what}: not within {wall_timeout_s} s of holding {axes}")
            self.send(axes)
            time.sleep(1.0 / hz)

    def applied(self) -> dict[str, Any]:
        """The first state message in which the server has applied the last frame sent."""
        wait_until(
            lambda: bool(self.states) and self.states[-1]["seq"] >= self.last_seq,
            f"frame {self.last_seq} applied",
        )
        return self.states[-1]


@pytest.fixture
def served(franky_sim: str, tmp_path: Path) -> Iterator[tuple[str, Any, Path]]:
    """``riso serve --backend hardware`` on free ports; yields (base URL, emulator, data dir)."""
    pytest.importorskip("serial", reason="pyserial missing: pip install 'riso[serial]'")
    from riso_control.drivers.firmware_emulator import FirmwareEmulator

    data_dir = tmp_path / "data"
    with FirmwareEmulator(tmp_path / "ttyPAD") as emulator:
        rig = tmp_path / "rig.toml"
        rig.write_text(
            RIG_TOML.format(host=franky_sim, port=emulator.port, psi=PSI, volts=VOLTS),
            "utf-8",
        )
        port = _free_port()
        env = {
            **os.environ,
            "RISO_DATA_DIR": str(data_dir),
            "RISO_ADMIN_TOKEN": ADMIN_TOKEN,
            "RISO_DATABASE_URL": "",
        }
        log_path = tmp_path / "serve.log"
        with log_path.open("w") as log_file:
            proc = subprocess.Popen(
                [*_riso(), "serve", "--backend", "hardware",
                 "--rig", str(rig), "--port", str(port), "--view-port", str(_free_port()),
                 "--viser-port", str(_free_port())],
                cwd=ROOT, env=env, stdout=log_file, stderr=subprocess.STDOUT,
            )  # fmt: skip
            base = f"http://127.0.0.1:{port}"
            try:
                deadline = time.monotonic() + 60.0
                while True:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        pytest.fail(f"riso serve did not start:\n{log_path.read_text()[-2000:]}")
                    try:
                        if httpx.get(f"{base}/api/health", timeout=1.0).status_code == 200:
                            break
                    except httpx.TransportError:
                        time.sleep(0.2)
                yield base, emulator, data_dir
            finally:
                proc.terminate()
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)


def test_the_hardware_backend_runs_the_console_against_franky_sim(
    served: tuple[str, Any, Path],
) -> None:
    from websockets.sync.client import connect

    base, emulator, data_dir = served
    with httpx.Client(limits=client_limits(), base_url=base, headers=AUTH, timeout=60.0) as api:
        study = api.post("/api/studies", json={"name": "rig"}).json()
        api.post(f"/api/studies/{study['id']}/participants", json={"code": "P01"})
        p2 = api.post(f"/api/studies/{study['id']}/participants", json={"code": "P02"}).json()
        assert p2["condition_order"][0] == "human"
        run = api.post(f"/api/participants/{p2['id']}/runs", json={"condition": "human"}).json()
        # Starting connects the rig: the arm and hand on franky-sim, the pads on the emulator.
        started = api.post(f"/api/runs/{run['id']}/start")
        assert started.status_code == 200, started.text
        assert started.json()["status"] == "running"
        # The pad regulator got its first setpoint: atmospheric (0 psi is 6 V on this rig).
        assert emulator.wait_for_frames(1, timeout_s=5.0)
        assert emulator.last_volts == pytest.approx(6.0)

        url = base.replace("http", "ws") + f"/ws/operator?token={run['operator_token']}"
        console = Console(connect(url, open_timeout=10))
        try:
            wait_until(
                lambda: bool(console.states) and console.states[-1]["run_status"] == "running",
                "a state message of the running run",
            )
            start = console.states[-1]
            assert start["mode"] == "human"
            # Without a camera the run's planned layout is the table the controller sees.
            assert {o["name"] for o in start["objects"]} == {p["name"] for p in run["layout"]}
            assert start["belief"]["objects"]

            # The stick held forward until the arm is 3 cm forward (``ee`` is the pose of
            # franky-sim's measured joints): it drives forward, and only forward.
            x0_m = start["ee"][0]
            first = len(console.states)
            console.hold_until(
                FORWARD, lambda state: state["ee"][0] - x0_m > 0.03, "the arm 3 cm forward"
            )
            moved = console.applied()
            driving = [s for s in console.states[first:] if s["seq"] >= 1]
            path = [(s["t_s"], s["ee"], s["velocity"]) for s in driving[::5]]
            # What the loop commanded: forward (or nothing, on a tick whose input a loaded host
            # let go stale), and nothing sideways or vertical, on every tick.
            commanded = [s["velocity"] for s in driving]
            assert any(v[0] > 0.0 for v in commanded), path
            assert all(v[0] >= 0.0 and v[1:] == [0.0, 0.0] for v in commanded), path
            # What the arm did. Sideways to within 30 % of the way forward; vertically to within
            # the way forward: franky-sim tracks joint velocities with a damping-only torque law
            # on a gravity model of its own (no position loop), and in one CI run on a loaded
            # host its arm moved 2.6 cm vertically over this 3.2 cm drive (the commands were not
            # recorded then; they are checked above now).
            dx, dy, dz = (e - s for e, s in zip(moved["ee"], start["ee"], strict=True))
            assert dx > 0.03, (start["ee"], moved["ee"], path)
            assert abs(dy) < 0.3 * dx and abs(dz) < dx, ((dx, dy, dz), path)

            # Three presses of LB, each a press and a release: the pad setpoint goes down by
            # three steps, and the lower setpoint reaches the Arduino as lower volts.
            frames_before = len(emulator.frames)
            for _ in range(3):
                lb = [0.0] * N_BUTTONS
                lb[BUTTON_LB] = 1.0
                console.send(NEUTRAL, lb)
                console.applied()
                console.send(NEUTRAL)
                console.applied()
            setpoint = console.applied()["pressure_setpoint_psi"]
            assert setpoint == pytest.approx(-6.0)
            # −6 psi on the rig's table: 1.85 V + (3 / 4.5) · (3.95 V − 1.85 V) = 3.25 V.
            wait_until(
                lambda: emulator.last_volts == pytest.approx(3.25, abs=0.01),
                "the lower setpoint at the emulator",
            )
            assert len(emulator.frames) > frames_before
            volts = [f.volts for f in emulator.frames[frames_before:]]
            assert all(b <= a for a, b in itertools.pairwise(volts)), volts
        finally:
            console.ws.close()

        finished = api.post(f"/api/runs/{run['id']}/finish")
        assert finished.status_code == 200, finished.text
        body = finished.json()
        assert body["status"] == "finished"
        # Input time (per object) comes from the recorded samples, on the robot's clock: about
        # the second the stick was held.
        assert body["metrics"]["input_time_s"] * body["n_objects"] > 0.3

        # The participant's second run drives the same rig: its connection is kept, not made
        # again (the arm's controller takes one client at a time; a second would hang).
        second = api.post(f"/api/participants/{p2['id']}/runs", json={"condition": "shared"})
        assert second.status_code == 201, second.text
        started = api.post(f"/api/runs/{second.json()['id']}/start", timeout=15.0)
        assert started.status_code == 200, started.text
        state_url = f"/api/runs/{second.json()['id']}/state"
        wait_until(lambda: api.get(state_url).json()["run_status"] == "running", "run 2 running")
        state = api.get(state_url).json()
        assert state["mode"] == "shared" and state["t_s"] > 0.0
        assert {o["name"] for o in state["objects"]} == {p["name"] for p in second.json()["layout"]}
        assert api.post(f"/api/runs/{second.json()['id']}/abort").json()["status"] == "aborted"

    with sqlite3.connect(data_dir / "riso.sqlite3") as db:
        n_samples, first_tick, last_tick = db.execute(
            "SELECT count(*), min(tick), max(tick) FROM samples WHERE run_id = ?", (run["id"],)
        ).fetchone()
    # Every tick of the run is logged, none missing: at 100 Hz the run (the drive, three
    # bumper presses, the finish) lasts well over half a second.
    assert n_samples == last_tick - first_tick + 1, (n_samples, first_tick, last_tick)
    assert n_samples > 50
