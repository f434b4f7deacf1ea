"""The Franka arm and Franka Hand through franky (``franky-control`` on PyPI, the ``franka`` extra).

Which robot this drives: franky-control's PyPI wheels bundle a recent libfranka (0.21 for the
1.x series checked for the issue; this module is tested with franky-control 2.0.0), which speaks
the **FR3** protocol only. A **Panda (FER)** needs libfranka < 0.10, which means either building
franky from source against libfranka 0.9.x, or ``panda-python`` (``pip install panda-python``,
which bundles libfranka 0.9.2). Both cannot live in one process with franky (two libfranka builds
clash), so a Panda backend must run in its own environment; ``PandaPyArm`` sketches that backend
behind the same protocol and is tested with fakes only, since no Panda simulator exists here.

Streaming: each tick sends a short velocity motion (``duration_s`` ≈ 2–3 control periods) that
franky executes asynchronously and that *replaces* the motion in progress. If the loop stops
sending, the last motion runs out and the arm brakes by itself: a crashed or hung loop cannot
leave the arm driving.

Errors: a reflex (a collision or a limit violation the robot caught) aborts the motion with
``franky.ControlException``. ``FrankaArm`` recovers automatically (``recover_from_errors``, what
Desk's "error recovery" does) at most ``max_auto_recoveries`` times per ``recovery_window_s``;
beyond that it stops and raises, because repeated reflexes mean something is wrong that an
operator must look at. Recovery never moves the arm.

franky is imported in ``connect()``, never at module import.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from typing import Any, Literal

import numpy as np

from riso_control.drivers.base import (
    Arm,
    ArmState,
    DeviceError,
    DeviceNotConnected,
    FloatArray,
    Gripper,
    GripperState,
    import_sdk,
)

log = logging.getLogger(__name__)

SignalKind = Literal["twist", "joint"]

#: How long a stopped motion may take to end [s]. franky's stop decelerates within libfranka's
#: limits (well under a second from the speeds the controller commands); an unbounded join would
#: hang the control loop inside libfranka, where nothing can interrupt it, if the robot stopped
#: answering. Ours: a margin over the deceleration.
STOP_JOIN_TIMEOUT_S = 2.0


def _import_franky() -> Any:
    return import_sdk("franky", device="the Franka arm", package="franky-control", extra="franka")


@contextmanager
def _scheduling_kept() -> Iterator[None]:
    """Give the calling thread back its scheduling policy and priority after a franky call.

    Constructing a franky ``Robot`` sets the calling thread to SCHED_FIFO at priority 99, also
    with ``RealtimeConfig.Ignore`` wherever the process may do so (measured against franky-sim,
    franky-control 2.0.0, as root: policy 0 to 1, priority 0 to 99; a lab that follows Franka's
    set-up guide gives its users that right). Threads and processes inherit both from the thread
    that starts them, so every one started after the connection (the server's writers, the
    viewer's process, a browser launched from a test) ran at real-time priority too, where a
    busy one starves all the others: a Chromium on software GL held both cores this way for
    20 minutes here, the control loop's neighbours and the test run's own watchdog with them.
    The caller needs none of it: libfranka raises its control loop's own thread when the
    configuration asks for real time (``ControlLoopBase``'s constructor).
    """
    if not hasattr(os, "sched_getscheduler"):  # not Linux: nothing to keep
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
            # Lowering one's own priority needs no privilege.
            with suppress(OSError):
                os.sched_setscheduler(0, policy, param)


class FrankaArm(Arm):
    """An FR3 through franky, behind the ``Arm`` protocol.

    Args:
        host: the robot's FCI address (``rig.toml`` ``[robot] host``).
        relative_dynamics_factor: scales franky's velocity/acceleration/jerk limits (0–1]; slow by
            default, as franky's own quick start does before anything moves.
        realtime: require a real-time kernel (True on the rig; False for franky-sim or a
            development machine, where libfranka would otherwise refuse to connect).
        max_auto_recoveries, recovery_window_s: the automatic recovery budget.
        clock: monotonic time [s] for the recovery budget (injectable for tests).
    """

    def __init__(
        self,
        host: str,
        *,
        relative_dynamics_factor: float = 0.1,
        realtime: bool = False,
        max_auto_recoveries: int = 3,
        recovery_window_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0.0 < relative_dynamics_factor <= 1.0:
            raise ValueError("relative_dynamics_factor must be in (0, 1]")
        self.name = f"Franka arm at {host}"
        self.host = host
        self.relative_dynamics_factor = relative_dynamics_factor
        self.realtime = realtime
        self.max_auto_recoveries = max_auto_recoveries
        self.recovery_window_s = recovery_window_s
        self._clock = clock
        self._franky: Any = None
        self._robot: Any = None
        self._signal: SignalKind | None = None
        self._recoveries: deque[float] = deque()
        self.recoveries = 0

    # --- connection ----------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect to the robot's FCI.

        Raises:
            DeviceMissingSDK: franky-control is not installed.
            DeviceError: the robot does not answer, or speaks another protocol version (a Panda).
        """
        if self._robot is not None:
            return
        franky = _import_franky()
        rt = franky.RealtimeConfig.Enforce if self.realtime else franky.RealtimeConfig.Ignore
        try:
            with _scheduling_kept():
                robot = franky.Robot(self.host, realtime_config=rt)
            robot.relative_dynamics_factor = self.relative_dynamics_factor
        except franky.IncompatibleVersionException as exc:
            raise DeviceError(
                f"{self.name}: protocol version mismatch ({exc}). franky-control speaks the FR3 "
                "protocol; a Panda (FER) needs libfranka < 0.10 (see riso_control.drivers.franka)"
            ) from exc
        except (franky.Exception, RuntimeError) as exc:
            raise DeviceError(f"{self.name}: cannot connect: {exc}") from exc
        self._franky, self._robot = franky, robot
        log.info("%s: connected", self.name)

    def close(self) -> None:
        robot, self._robot = self._robot, None
        if robot is not None:
            try:
                robot.stop()
            except Exception:
                log.debug("%s: stop on close failed", self.name, exc_info=True)
        self._signal = None

    def _r(self) -> Any:
        if self._robot is None:
            raise DeviceNotConnected(f"{self.name} is not connected")
        return self._robot

    # --- state ---------------------------------------------------------------------------------
    def read_state(self) -> ArmState:
        robot = self._r()
        try:
            s = robot.state
            has_errors = bool(robot.has_errors)
        except self._franky.Exception as exc:
            raise DeviceError(f"{self.name}: state read failed: {exc}") from exc
        return ArmState(
            t_s=float(s.time.to_sec()),
            q_rad=np.array(s.q, dtype=np.float64),
            dq_radps=np.array(s.dq, dtype=np.float64),
            ee_pose=np.array(s.O_T_EE.matrix, dtype=np.float64),
            wrench_ext=np.array(s.O_F_ext_hat_K, dtype=np.float64),
            has_errors=has_errors,
        )

    # --- motion --------------------------------------------------------------------------------
    def send_twist(self, twist: FloatArray, duration_s: float) -> None:
        twist = np.asarray(twist, dtype=np.float64)
        if twist.shape != (6,) or not np.all(np.isfinite(twist)):
            raise ValueError("twist must be 6 finite numbers [vx, vy, vz, wx, wy, wz]")
        f = self._franky or _import_franky()
        self._move(
            "twist",
            lambda: f.CartesianVelocityMotion(
                f.RobotVelocity(f.Twist(twist[:3].tolist(), twist[3:].tolist())),
                duration=f.Duration(_ms(duration_s)),
            ),
        )

    def send_joint_velocity(self, dq_radps: FloatArray, duration_s: float) -> None:
        dq = np.asarray(dq_radps, dtype=np.float64)
        if dq.shape != (7,) or not np.all(np.isfinite(dq)):
            raise ValueError("joint velocity must be 7 finite numbers")
        f = self._franky or _import_franky()
        self._move(
            "joint",
            lambda: f.JointVelocityMotion(dq.tolist(), duration=f.Duration(_ms(duration_s))),
        )

    def _move(self, kind: SignalKind, make_motion: Callable[[], Any]) -> None:
        robot = self._r()
        f = self._franky
        for attempt in range(2):
            try:
                if self._signal is not None and self._signal != kind:
                    # franky refuses to change the control signal type mid-motion: stop first.
                    robot.stop()
                    self._join_stopped(robot)
                robot.move(make_motion(), asynchronous=True)
                self._signal = kind
                return
            except f.ControlException as exc:
                # The previous motion ended in a reflex (reported on the next move). Recover if
                # the budget allows and re-issue once; otherwise stop and tell the loop.
                self._signal = None
                if attempt == 0 and self._auto_recover(exc):
                    continue
                raise DeviceError(f"{self.name}: motion aborted: {exc}") from exc
            except f.Exception as exc:
                self._signal = None
                raise DeviceError(f"{self.name}: motion refused: {exc}") from exc

    def _auto_recover(self, exc: BaseException) -> bool:
        now = self._clock()
        while self._recoveries and now - self._recoveries[0] > self.recovery_window_s:
            self._recoveries.popleft()
        if len(self._recoveries) >= self.max_auto_recoveries:
            log.error("%s: %s; recovery budget spent, not recovering", self.name, exc)
            return False
        self._recoveries.append(now)
        log.warning("%s: %s; recovering automatically", self.name, exc)
        return self.recover()

    def stop(self) -> None:
        robot = self._r()
        try:
            robot.stop()
            self._join_stopped(robot)
        except self._franky.ControlException:
            # A motion stopped by us ends with an exception in its thread; it is not an error.
            log.debug("%s: motion ended on stop", self.name, exc_info=True)
        except self._franky.Exception as exc:
            raise DeviceError(f"{self.name}: stop failed: {exc}") from exc
        finally:
            self._signal = None

    def _join_stopped(self, robot: Any) -> None:
        if not robot.join_motion(STOP_JOIN_TIMEOUT_S):
            raise DeviceError(
                f"{self.name}: the stopped motion did not end within {STOP_JOIN_TIMEOUT_S} s"
            )

    def recover(self) -> bool:
        robot = self._r()
        try:
            ok = bool(robot.recover_from_errors())
        except self._franky.Exception as exc:
            log.error("%s: recovery failed: %s", self.name, exc)
            return False
        if ok:
            self.recoveries += 1
        return ok


def _ms(duration_s: float) -> int:
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError("duration_s must be a positive number of seconds")
    return max(1, round(duration_s * 1000.0))


class FrankaHand(Gripper):
    """The Franka Hand through franky. Moves and grasps run in the background (franky's async
    calls) so that the 100 Hz loop never waits for the fingers.

    Args:
        host: the robot's FCI address (the hand is served by the same controller).
        epsilon_m: how far the grasped width may differ from the commanded one and still count
            as a grasp (both directions). The RISO fingers close on objects of unknown width, so
            the default accepts anything between closed and open.
    """

    def __init__(self, host: str, *, epsilon_m: float = 0.08) -> None:
        self.name = f"Franka Hand at {host}"
        self.host = host
        self.epsilon_m = epsilon_m
        self._franky: Any = None
        self._gripper: Any = None
        self._pending: Any = None
        self.max_width_m = 0.08

    def connect(self) -> None:
        if self._gripper is not None:
            return
        franky = _import_franky()
        try:
            with _scheduling_kept():
                self._gripper = franky.Gripper(self.host)
            self.max_width_m = float(self._gripper.max_width) or self.max_width_m
        except (franky.Exception, RuntimeError) as exc:
            raise DeviceError(f"{self.name}: cannot connect: {exc}") from exc
        self._franky = franky

    def close(self) -> None:
        self._gripper = None
        self._pending = None

    def _g(self) -> Any:
        if self._gripper is None:
            raise DeviceNotConnected(f"{self.name} is not connected")
        return self._gripper

    def read_state(self) -> GripperState:
        g = self._g()
        try:
            s = g.state
        except self._franky.Exception as exc:
            raise DeviceError(f"{self.name}: state read failed: {exc}") from exc
        busy = self._pending is not None and not self._pending.wait(0)
        return GripperState(
            width_m=float(s.width),
            max_width_m=float(s.max_width),
            grasped=bool(s.is_grasped),
            busy=busy,
        )

    def wait(self, timeout_s: float = 5.0) -> bool:
        """Block until the last move/grasp finished; returns its result (False on timeout)."""
        if self._pending is None:
            return True
        if not self._pending.wait(timeout_s):
            return False
        return bool(self._pending.get())

    def grasp(self, width_m: float, force_n: float, speed_mps: float = 0.05) -> None:
        if not (math.isfinite(force_n) and 0.0 <= force_n <= 140.0):
            raise ValueError("grasp force must be within 0–140 N (the Franka Hand's range)")
        g = self._g()
        self._pending = g.grasp_async(
            width_m, speed_mps, force_n, epsilon_inner=self.epsilon_m, epsilon_outer=self.epsilon_m
        )

    def move(self, width_m: float, speed_mps: float = 0.05) -> None:
        if not 0.0 <= width_m <= self.max_width_m:
            raise ValueError(f"width must be within 0–{self.max_width_m} m")
        self._pending = self._g().move_async(width_m, speed_mps)

    def open(self) -> None:
        self.move(self.max_width_m, 0.1)


class PandaPyArm(Arm):
    """A Panda (FER) through ``panda-python`` (libfranka 0.9.2), behind the ``Arm`` protocol.

    A fallback, tested only with a fake ``panda_py`` module (no FER simulator exists here) and
    never on a Panda; run it in an environment without franky. Each joint-velocity command
    becomes one short, blocking ``move_to_joint_position`` segment to ``q + dq·duration`` that
    ends at rest, so a silent loop still leaves the arm stopped, but motion is segmented and
    slower than the FR3 path. Cartesian twists are refused: send the controller's IK output.
    """

    def __init__(self, host: str, *, panda_module: Any = None) -> None:
        self.name = f"Panda arm at {host}"
        self.host = host
        self._mod = panda_module
        self._panda: Any = None

    def connect(self) -> None:
        if self._panda is not None:
            return
        mod = self._mod or import_sdk(
            "panda_py", device="the Panda arm", package="panda-python", extra="franka"
        )
        try:
            self._panda = mod.Panda(self.host)
        except Exception as exc:
            raise DeviceError(f"{self.name}: cannot connect: {exc}") from exc

    def close(self) -> None:
        self._panda = None

    def _p(self) -> Any:
        if self._panda is None:
            raise DeviceNotConnected(f"{self.name} is not connected")
        return self._panda

    def read_state(self) -> ArmState:
        s = self._p().get_state()
        return ArmState(
            t_s=float(s.time.to_sec()) if hasattr(s.time, "to_sec") else float(s.time),
            q_rad=np.array(s.q, dtype=np.float64),
            dq_radps=np.array(s.dq, dtype=np.float64),
            ee_pose=np.array(s.O_T_EE, dtype=np.float64).reshape(4, 4).T,
            wrench_ext=np.array(s.O_F_ext_hat_K, dtype=np.float64),
        )

    def send_joint_velocity(self, dq_radps: FloatArray, duration_s: float) -> None:
        dq = np.asarray(dq_radps, dtype=np.float64)
        if dq.shape != (7,) or not np.all(np.isfinite(dq)):
            raise ValueError("joint velocity must be 7 finite numbers")
        p = self._p()
        q = np.array(p.get_state().q) + dq * duration_s
        p.move_to_joint_position(q.tolist(), speed_factor=0.1)

    def send_twist(self, twist: FloatArray, duration_s: float) -> None:
        raise DeviceError(
            f"{self.name}: Cartesian streaming is not implemented for the Panda backend; "
            "send joint velocities (the controller's IK output) instead"
        )

    def stop(self) -> None:
        # libfranka motions in panda-py are blocking segments: nothing runs between commands.
        self._p()

    def recover(self) -> bool:
        p = self._p()
        p.recover()
        return True
