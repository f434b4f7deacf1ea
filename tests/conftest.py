"""Fixtures shared by the test tree: the protocol-level simulator of the Franka (franky-sim).

franky-sim listens on libfranka's fixed ports (1337 for the arm, 1338 for the hand), so one
server is started for the whole session and every test that needs it shares it; it takes one
client at a time, so each test closes its connections before the next one connects. Each new
connection starts a fresh simulation (the robot's clock restarts near zero).
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FRANKY_SIM_HOST = "127.0.0.1"
FCI_PORT = 1337


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((FRANKY_SIM_HOST, port)) == 0


@pytest.fixture(scope="session")
def franky_sim() -> Iterator[str]:
    """franky-sim (MuJoCo FR3) running as a subprocess on 127.0.0.1; yields its host.

    Skips, with the reason, when franky-control is missing, the port is taken, the simulator's
    own virtual environment cannot be built (``scripts/franky-sim-venv.sh``) or it does not start.
    """
    pytest.importorskip("franky", reason="franky-control missing: pip install 'riso[franka]'")
    if _port_open(FCI_PORT):
        pytest.skip(
            f"something already listens on {FRANKY_SIM_HOST}:{FCI_PORT}; cannot start franky-sim"
        )
    venv = os.environ.get("RISO_FRANKY_SIM_VENV", str(ROOT / ".cache" / "franky-sim-venv"))
    try:
        built = subprocess.run(
            ["bash", str(ROOT / "scripts" / "franky-sim-venv.sh"), venv],
            capture_output=True,
            text=True,
            timeout=900,
            check=False,
        )
    except subprocess.TimeoutExpired:
        pytest.skip("building the franky-sim venv took over 15 min (is PyPI reachable?)")
    if built.returncode != 0:
        pytest.skip(f"cannot build the franky-sim venv: {built.stderr.strip()[-400:]}")
    python = built.stdout.strip().splitlines()[-1]
    proc = subprocess.Popen(
        [
            python,
            "-m",
            "franky_sim.run_server",
            "--simulator",
            "mujoco",
            "--hostname",
            FRANKY_SIM_HOST,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 60.0
    while not _port_open(FCI_PORT):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            out = proc.stdout.read() if proc.stdout else ""
            pytest.skip(f"franky-sim did not start: {out.strip()[-400:]}")
        time.sleep(0.2)
    try:
        yield FRANKY_SIM_HOST
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


#: franky-sim's own start posture (``franky_sim.constants.DEFAULT_INITIAL_JOINT_POS``) [rad].
FRANKY_SIM_START_Q_RAD = (0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785)


@pytest.fixture
def franky_sim_at_start(franky_sim: str) -> str:
    """franky-sim with its arm moved back to the start posture; yields its host.

    A new connection restarts franky-sim's clock but not its arm: without this, a test would
    start wherever the one before it left the arm (perhaps at the edge of the workspace).
    """
    import franky

    robot = franky.Robot(franky_sim, realtime_config=franky.RealtimeConfig.Ignore)
    robot.relative_dynamics_factor = 0.3
    robot.move(franky.JointMotion(franky.JointState(list(FRANKY_SIM_START_Q_RAD))))
    del robot  # franky-sim takes one client at a time: disconnect before the test connects
    return franky_sim
