"""Fixtures shared by the test tree: the protocol-level simulator of the Franka (franky-sim).

franky-sim listens on libfranka's fixed ports (1337 for the arm, 1338 for the hand), so one
server is started for the whole session (``franky_sim_server``) and every test that needs it
shares it; it takes one client at a time, so each test closes its connections before the next
one connects. A new connection restarts the simulation's clock but not its arm or hand, so tests
take ``franky_sim``, which first puts the arm back at franky-sim's start posture, at rest, and
opens the hand: each test starts from the same state whatever ran before it (the suite runs in
random order, pytest-randomly).
"""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import pytest

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
FRANKY_SIM_HOST = "127.0.0.1"
FCI_PORT = 1337
#: Debian's Chromium: the browser tests never download a browser build.
CHROMIUM = "/usr/bin/chromium"


#: Fixtures that bring a marker's device family with them: a test that takes one is marked, so
#: ``pytest -m <marker>`` selects it even where its module forgot the marker.
FIXTURE_MARKERS = {
    "franky_sim": "franky_sim",
    "franky_sim_server": "franky_sim",
    "playwright_driver": "browser",
    "browser": "browser",
    "page": "browser",
    "pg_schemas": "postgres",
    "private_postgres": "postgres",
}


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # tryfirst: before ``-m`` deselects by marker.
    for item in items:
        for fixture in getattr(item, "fixturenames", ()):
            marker = FIXTURE_MARKERS.get(fixture)
            if marker is not None and item.get_closest_marker(marker) is None:
                item.add_marker(marker)


#: A test's hard wall-clock bound (setup, call and teardown), as a multiple of its
#: pytest-timeout bound (``timeout`` in pyproject.toml, or its ``@pytest.mark.timeout``); past
#: it the whole run stops with every thread's stack printed. pytest-timeout fails a slow test
#: gracefully, but only by a signal the main thread handles between Python instructions: a call
#: blocked inside a C extension (libfranka's TCP reads retry on EINTR) never sees it, and CI then
#: waits out its 90 minutes with nothing said. faulthandler's timer is a C thread: it prints and
#: exits whatever the main thread is doing. Ours: twice the graceful bound.
HARD_TIMEOUT_FACTOR = 2.0
#: Where the stacks go: pytest captures the process's stderr while a test runs, and a process
#: that exits loses what was captured, so they go to a file that the Makefile prints when pytest
#: fails (``make test``). Emptied at the start of every session. ``RISO_HANG_STACKS`` moves it
#: (tests/test_harness.py runs a pytest of its own, which must not empty this run's file).
HANG_STACKS = Path(os.environ.get("RISO_HANG_STACKS", ROOT / "artifacts" / "hang-stacks.txt"))
_hang_file: Any = None
#: When the running test's hard bound ends (time.monotonic()), or None between tests.
_hard_deadline: float | None = None


def _graceful_timeout_s(item: pytest.Item) -> float:
    marker = item.get_closest_marker("timeout")
    if marker is not None and marker.args:
        return float(marker.args[0])
    return float(item.config.getini("timeout") or 300.0)


def _arm_hard_timer() -> None:
    if _hard_deadline is not None:
        remaining_s = max(_hard_deadline - time.monotonic(), 0.001)
        faulthandler.dump_traceback_later(remaining_s, exit=True, file=_hang_file or sys.__stderr__)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    global _hard_deadline
    hard_s = HARD_TIMEOUT_FACTOR * _graceful_timeout_s(item)
    if _hang_file is not None:
        _hang_file.seek(0)
        _hang_file.truncate()
        _hang_file.write(f"{item.nodeid} ran past {hard_s:.0f} s: the stack of every thread\n")
        _hang_file.flush()
    _hard_deadline = time.monotonic() + hard_s
    _arm_hard_timer()
    try:
        yield
    finally:
        _hard_deadline = None
        faulthandler.cancel_dump_traceback_later()
        if _hang_file is not None:
            _hang_file.seek(0)
            _hang_file.truncate()


@pytest.hookimpl(trylast=True)
def pytest_exception_interact() -> None:
    """Re-arm the hard bound after a failure. pytest's faulthandler plugin cancels the process's
    one faulthandler timer whenever a setup or a call fails (and pytest-timeout its own), so the
    failed test's teardown ran unbounded: a teardown that then hung (a browser test's server, a
    Chromium left spinning) waited out CI's 90 minutes with only the header in the file."""
    _arm_hard_timer()


def pytest_sessionstart(session: pytest.Session) -> None:
    """Say the order's seed before the first test, also under ``-q``: a run that never ends
    (CI's time limit) has no summary, and the seed is what replays its order."""
    global _hang_file
    HANG_STACKS.parent.mkdir(exist_ok=True)
    _hang_file = HANG_STACKS.open("w")
    config = session.config
    seed = config.getoption("randomly_seed", default=None)
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None and isinstance(seed, int):
        reporter.write_line(f"random order: --randomly-seed={seed}")


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    """Print the order's seed last, beside the failures, also under ``-q`` (which hides the
    header where pytest-randomly prints it): ``--randomly-seed=N`` replays the same order."""
    seed = config.getoption("randomly_seed", default=None)
    if isinstance(seed, int) and config.getoption("randomly_reorganize", default=False):
        terminalreporter.write_line(f"random order: replay it with --randomly-seed={seed}")


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((FRANKY_SIM_HOST, port)) == 0


@pytest.fixture(scope="session")
def franky_sim_server() -> Iterator[str]:
    """franky-sim (MuJoCo FR3) running as a subprocess on 127.0.0.1; yields its host.

    Tests take ``franky_sim`` instead (the same server, arm and hand put back first).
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
    # Its output goes to a file, never to a pipe nobody reads: a full pipe would block the
    # simulator on a write, and every franky call waiting on it.
    log_path = ROOT / ".cache" / "franky-sim.log"
    log_file = log_path.open("w")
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
        stdout=log_file,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 60.0
        while not _port_open(FCI_PORT):
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                proc.wait(10)
                out = log_path.read_text(errors="replace")
                pytest.skip(f"franky-sim did not start: {out.strip()[-400:]}")
            time.sleep(0.2)
        yield FRANKY_SIM_HOST
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        log_file.close()


#: franky-sim's own start posture (``franky_sim.constants.DEFAULT_INITIAL_JOINT_POS``) [rad].
FRANKY_SIM_START_Q_RAD = (0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785)
#: Homed means every joint within this of the start posture [rad] and slower than the speed
#: below [rad/s] (ours: franky-sim settles to ~1e-4 rad and ~2e-4 rad/s within 1 s of robot time
#: after a joint motion; these leave a margin while still being the posture a fresh sim has).
HOMED_TOL_RAD = 0.002
AT_REST_RADPS = 0.005
#: Wall-clock bound on homing [s]: franky-sim runs well below real time on a loaded machine.
HOMING_WALL_S = 60.0


#: Homing attempts: on a loaded machine franky-sim can miss libfranka's UDP deadline
#: ("UDP receive: Timeout"); a new connection then homes it (ours: 3 is past any seen so far).
HOMING_ATTEMPTS = 3


def _home_franky_sim(host: str) -> None:
    """Move franky-sim's arm to its start posture, wait until it settles there, open the hand."""
    import franky

    from riso_control.drivers.franka import _scheduling_kept

    # The test process's main thread must not become a real-time one (see _scheduling_kept).
    with _scheduling_kept():
        robot = franky.Robot(host, realtime_config=franky.RealtimeConfig.Ignore)
    robot.recover_from_errors()
    robot.relative_dynamics_factor = 0.3
    # Asynchronous, and every wait below bounded: a blocking franky call waits inside libfranka,
    # where no test timeout reaches it, so a stalled simulator would hang the whole run.
    robot.move(
        franky.JointMotion(franky.JointState(list(FRANKY_SIM_START_Q_RAD))), asynchronous=True
    )
    deadline = time.monotonic() + HOMING_WALL_S
    while True:
        state = robot.state
        off_rad = max(abs(q - q0) for q, q0 in zip(state.q, FRANKY_SIM_START_Q_RAD, strict=True))
        speed_radps = max(abs(dq) for dq in state.dq)
        if off_rad < HOMED_TOL_RAD and speed_radps < AT_REST_RADPS:
            break
        if time.monotonic() > deadline:
            pytest.fail(
                f"franky-sim's arm did not settle at its start posture within {HOMING_WALL_S} s:"
                f" {off_rad:.4f} rad off, {speed_radps:.4f} rad/s (t = {state.time.to_sec()} s)"
            )
        time.sleep(0.01)
    if not robot.join_motion(HOMING_WALL_S):
        pytest.fail(f"franky-sim's homing motion did not end within {HOMING_WALL_S} s")
    with _scheduling_kept():
        gripper = franky.Gripper(host)
    opening = gripper.move_async(gripper.max_width, 0.1)
    if not opening.wait(HOMING_WALL_S):
        pytest.fail(f"franky-sim's hand did not answer an open command within {HOMING_WALL_S} s")
    opened = opening.get()
    # franky-sim takes one client at a time: disconnect before the test connects.
    del robot, gripper, opening
    assert opened, "franky-sim's hand did not open"


@pytest.fixture
def franky_sim(franky_sim_server: str) -> str:
    """franky-sim with its arm at the start posture, at rest, and its hand open; yields its host.

    The shared server keeps its arm and hand between connections: without this a test would
    start wherever the one before it left them (perhaps at the workspace's edge, or grasping).
    franky's joint motion returns while the arm still moves (~0.3 rad/s, 0.03 rad short of the
    target), and a disconnection freezes the arm where it is (x = 0.559 m instead of 0.554 m, from
    where the drive tests fell short of their distances), so the fixture waits until it settles.
    """
    import franky

    for attempt in range(1, HOMING_ATTEMPTS + 1):
        try:
            _home_franky_sim(franky_sim_server)
            break
        except franky.NetworkException as exc:
            if attempt == HOMING_ATTEMPTS:
                raise
            log.warning("homing franky-sim, attempt %d of %d: %s", attempt, HOMING_ATTEMPTS, exc)
    return franky_sim_server


@pytest.fixture(autouse=True)
def _scheduling_stays_normal() -> Iterator[None]:
    """Fail a test that leaves the test process's thread at another scheduling policy or
    priority (and put it back). A real-time main thread hands its policy to every thread and
    process started after it: a Chromium of a later test then ran at SCHED_FIFO 99 and starved
    the whole run, the hard bound's watchdog included (riso_control.drivers.franka
    ._scheduling_kept)."""
    if not hasattr(os, "sched_getscheduler"):
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    yield
    after = os.sched_getscheduler(0), os.sched_getparam(0)
    if after != (policy, param):
        os.sched_setscheduler(0, policy, param)
        pytest.fail(
            f"the test left its thread at scheduling policy {after[0]}, priority"
            f" {after[1].sched_priority} (it started at {policy}, {param.sched_priority})"
        )


def _proc_stat(pid: int) -> tuple[int, int, str] | None:
    """A process's parent, start time (clock ticks since boot) and state letter from /proc, or
    None once it has gone."""
    try:
        text = (Path("/proc") / str(pid) / "stat").read_text()
    except OSError:
        return None
    # The name (field 2) may hold spaces and parentheses: the fields after its last ")".
    fields = text.rpartition(")")[2].split()
    return int(fields[1]), int(fields[19]), fields[0]


def _process_tree(root_pid: int) -> list[tuple[int, int]]:
    """``root_pid`` and every process descended from it, each as (pid, start time)."""
    children: dict[int, list[tuple[int, int]]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (stat := _proc_stat(int(entry.name))) is not None:
            children.setdefault(stat[0], []).append((int(entry.name), stat[1]))
    root = _proc_stat(root_pid)
    if root is None:
        return []
    tree, frontier = [], [(root_pid, root[1])]
    while frontier:
        node = frontier.pop()
        tree.append(node)
        frontier.extend(children.get(node[0], ()))
    return tree


def _pids_with_argument(argument: str) -> list[int]:
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if argument.encode() in cmdline.read_bytes().split(b"\0"):
                found.append(int(cmdline.parent.name))
        except OSError:
            continue
    return found


@contextmanager
def launch_chromium(driver: Any, args: Sequence[str], *, tag: str | None = None) -> Iterator[Any]:
    """Debian's Chromium from the session's Playwright driver, and its whole process tree
    killed when the block ends, whatever happened in it.

    A 3D-view test's Chromium (its zygote and a renderer on software GL) was seen here at full
    load on both cores for over 20 minutes of a ``make test`` that then never ended. The cause
    was its real-time priority, inherited from a main thread franky had raised (see
    ``_scheduling_stays_normal``); whatever the cause, a test's browser must not outlive the
    test: it is tagged with an argument of its own, found by it in /proc, and every process
    under it is sent SIGKILL after ``browser.close()``. ``tag``: that argument, when
    the caller wants to find the processes itself.
    """
    tag = tag or f"--riso-test-browser={uuid.uuid4().hex}"
    browser = driver.chromium.launch(executable_path=CHROMIUM, args=[*args, tag], timeout=60_000)
    try:
        yield browser
    finally:
        tree = [pid for root in _pids_with_argument(tag) for pid in _process_tree(root)]
        try:
            browser.close()
        except Exception as exc:  # the kill below must still run
            log.warning("closing the test's Chromium failed: %r", exc)
        for pid, started in tree:
            if _alive(pid, started):
                with suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        # SIGKILL is delivered, not done: the block ends when they are gone (or wait to be reaped).
        deadline = time.monotonic() + 10.0
        while any(_alive(*node) for node in tree) and time.monotonic() < deadline:
            time.sleep(0.05)


def _alive(pid: int, started: int) -> bool:
    """Whether the process of that number and start time still runs (not ended, not a zombie;
    a number the system has given to a new process since is not it)."""
    stat = _proc_stat(pid)
    return stat is not None and stat[1] == started and stat[2] != "Z"


@pytest.fixture(scope="session")
def playwright_driver() -> Iterator[Any]:
    """Playwright's sync API, started once for the session; every browser test launches its
    Chromium from it. A second ``sync_playwright()`` while one runs fails ("using Playwright Sync
    API inside the asyncio loop"), so a test that started its own failed whenever it ran after
    a test that holds the session's browser.
    """
    if not Path(CHROMIUM).exists():
        pytest.skip(f"Debian's chromium is not installed at {CHROMIUM} (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    with sync_api.sync_playwright() as driver:
        yield driver
