"""The Franka driver against franky-sim (libfranka's network protocol over MuJoCo's FR3).

franky-sim runs in its own virtual environment (``scripts/franky-sim-venv.sh``) as a subprocess
bound to 127.0.0.1. It runs slower than real time on small machines, so every timing assertion
is on the robot's clock (``state.time``), never the wall clock. franky-sim does not simulate
robot errors (its automatic error recovery always succeeds and no reflex is ever raised), so
the reflex itself is provoked in a fake-robot unit test below; against the simulator the test
exercises the real recovery command. The ``franky_sim`` fixture is in ``tests/conftest.py``.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from riso_control.drivers.base import DeviceError, DeviceMissingSDK
from riso_control.drivers.franka import FrankaArm, FrankaHand, PandaPyArm


def _wait_robot_time(arm: FrankaArm, t_s: float, wall_timeout_s: float = 5.0) -> float:
    deadline = time.monotonic() + wall_timeout_s
    while True:
        now = arm.read_state().t_s
        if now >= t_s - 1e-9:
            return now
        if time.monotonic() > deadline:
            raise AssertionError(f"robot clock stuck at {now} s, waiting for {t_s} s")
        time.sleep(0.001)


@pytest.mark.franky_sim
@pytest.mark.timeout(180)
def test_connecting_leaves_the_calling_thread_at_its_own_scheduling(franky_sim: str) -> None:
    # franky's Robot constructor makes its caller a SCHED_FIFO 99 thread, and everything that
    # thread starts later inherits it (riso_control.drivers.franka._scheduling_kept).
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    with FrankaArm(franky_sim) as arm, FrankaHand(franky_sim) as hand:
        assert arm.read_state().q_rad.shape == (7,)
        assert hand.max_width_m > 0.0
        assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
        seen: list[int] = []
        child = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
        child.start()
        child.join()
        assert seen == [before[0]], "a thread started after the connection changed policy"


def test_arm_streams_stops_by_itself_recovers_and_the_hand_grasps(franky_sim: str) -> None:
    with FrankaArm(franky_sim, relative_dynamics_factor=0.2) as arm:
        s0 = arm.read_state()
        assert s0.q_rad.shape == (7,) and s0.ee_pose.shape == (4, 4)
        assert np.allclose(s0.ee_pose[3], [0, 0, 0, 1])
        assert s0.wrench_ext.shape == (6,)
        # 2 s of robot time at 100 Hz, each command a 30 ms motion re-issued every 10 ms.
        v_mps = 0.02
        t = s0.t_s
        ticks = 0
        while t < s0.t_s + 2.0:
            arm.send_twist(np.array([v_mps, 0.0, 0.0, 0.0, 0.0, 0.0]), duration_s=0.03)
            t = _wait_robot_time(arm, t + 0.01)
            ticks += 1
        s1 = arm.read_state()
        assert ticks >= 190
        moved = s1.ee_position_m - s0.ee_position_m
        # v·T less the acceleration ramp; no drift sideways or up.
        assert 0.7 * v_mps * 2.0 < moved[0] < 1.1 * v_mps * 2.0
        assert abs(moved[1]) < 0.003 and abs(moved[2]) < 0.003
        # The loop falls silent: the last short motion runs out and the arm stops by itself.
        _wait_robot_time(arm, s1.t_s + 0.3)
        s2 = arm.read_state()
        _wait_robot_time(arm, s2.t_s + 0.2)
        s3 = arm.read_state()
        assert np.linalg.norm(s3.ee_position_m - s2.ee_position_m) < 0.0005
        assert np.max(np.abs(s3.dq_radps)) < 0.01
        # Joint velocities after Cartesian ones (the driver switches signal types safely).
        arm.send_joint_velocity(np.array([0.05, 0, 0, 0, 0, 0, 0.0]), duration_s=0.2)
        _wait_robot_time(arm, s3.t_s + 0.4)
        s4 = arm.read_state()
        assert s4.q_rad[0] - s3.q_rad[0] > 0.002
        arm.stop()
        # The recovery command reaches the robot and it moves again afterwards.
        assert arm.recover()
        arm.send_twist(np.array([0.0, 0.0, -0.01, 0.0, 0.0, 0.0]), duration_s=0.3)
        _wait_robot_time(arm, s4.t_s + 0.6)
        assert arm.read_state().ee_position_m[2] < s4.ee_position_m[2] - 0.001
        arm.stop()

    with FrankaHand(franky_sim) as hand:
        hand.open()
        assert hand.wait(10.0)
        assert hand.read_state().width_m > 0.075
        hand.grasp(0.02, force_n=20.0, speed_mps=0.05)
        assert hand.read_state().busy or hand.wait(0)
        assert hand.wait(10.0)
        state = hand.read_state()
        assert state.grasped and not state.busy
        assert state.width_m < 0.03


# --- reflexes and the Panda path, with fakes (no simulator raises reflexes) ----------------------
class _FakeFrankyError(Exception):
    pass


class _FakeControlError(_FakeFrankyError):
    pass


class _FakeFranky:
    # franky's names, so that the driver catches these as it catches the real ones.
    Exception = _FakeFrankyError
    ControlException = _FakeControlError

    def __init__(self) -> None:
        self.Duration = lambda ms: ms
        self.Twist = lambda v, w: (v, w)
        self.RobotVelocity = lambda tw: tw
        self.CartesianVelocityMotion = lambda target, duration: ("twist", target, duration)
        self.JointVelocityMotion = lambda dq, duration: ("joint", dq, duration)


class _ReflexRobot:
    """Fails the next ``fail_moves`` moves with a reflex, like libfranka after a collision."""

    def __init__(self, franky: _FakeFranky, fail_moves: int) -> None:
        self.franky = franky
        self.fail_moves = fail_moves
        self.moves: list[Any] = []
        self.recovered = 0

    def move(self, motion: Any, asynchronous: bool) -> None:
        if self.fail_moves > 0:
            self.fail_moves -= 1
            raise self.franky.ControlException("cartesian_reflex")
        self.moves.append(motion)

    def recover_from_errors(self) -> bool:
        self.recovered += 1
        return True

    def stop(self) -> None:
        pass

    def join_motion(self, timeout: float | None = None) -> bool:
        return True  # franky's signature: True when the motion ended within the timeout


def _arm_with(robot: _ReflexRobot, franky: _FakeFranky, budget: int) -> FrankaArm:
    arm = FrankaArm("fake", max_auto_recoveries=budget, clock=lambda: 0.0)
    arm._franky, arm._robot = franky, robot  # the connection a real connect() would make
    return arm


def test_a_reflex_is_recovered_automatically_within_the_budget() -> None:
    f = _FakeFranky()
    robot = _ReflexRobot(f, fail_moves=1)
    arm = _arm_with(robot, f, budget=3)
    arm.send_twist(np.zeros(6), 0.03)
    assert robot.recovered == 1 and len(robot.moves) == 1


def test_repeated_reflexes_stop_automatic_recovery() -> None:
    f = _FakeFranky()
    robot = _ReflexRobot(f, fail_moves=100)
    arm = _arm_with(robot, f, budget=2)
    for _ in range(2):
        with pytest.raises(DeviceError, match="motion aborted"):
            arm.send_twist(np.zeros(6), 0.03)
    with pytest.raises(DeviceError, match="motion aborted"):
        arm.send_twist(np.zeros(6), 0.03)
    assert robot.recovered == 2


def test_panda_backend_behind_the_same_protocol_with_a_fake_panda_py() -> None:
    state = SimpleNamespace(
        time=1.5, q=[0.0] * 7, dq=[0.0] * 7, O_T_EE=list(np.eye(4).T.ravel()), O_F_ext_hat_K=[0] * 6
    )
    calls: list[Any] = []
    panda = SimpleNamespace(
        get_state=lambda: state,
        move_to_joint_position=lambda q, speed_factor: calls.append(q),
        recover=lambda: calls.append("recover"),
    )
    arm = PandaPyArm("fake", panda_module=SimpleNamespace(Panda=lambda host: panda))
    with arm:
        assert arm.read_state().t_s == 1.5
        arm.send_joint_velocity(np.full(7, 0.1), 0.5)
        assert calls[-1] == pytest.approx([0.05] * 7)
        assert arm.recover()


def test_missing_franky_names_the_install_command(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "franky", None)
    with pytest.raises(DeviceMissingSDK) as err:
        FrankaArm("127.0.0.1").connect()
    assert "pip install 'riso[franka]'" in str(err.value)
