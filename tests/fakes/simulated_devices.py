"""Every device protocol implemented on the embedded simulator.

The simulator takes one ``RobotCommand`` per step covering arm, hand and pads, while the devices
are separate objects; ``SimulatedRig`` owns the simulator and the command being assembled, and
each simulated device edits its part of it. The loop calls ``SimulatedRig.step()`` once per tick
(the simulator is not threaded: its clock advances only when stepped).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np

from riso_control import kinematics
from riso_control.catalog import ObjectSpec
from riso_control.drivers.base import (
    Arm,
    ArmState,
    Detection,
    DeviceNotConnected,
    FloatArray,
    Gripper,
    GripperState,
    InputDevice,
    ObjectDetector,
    PressureRegulator,
)
from riso_control.input_mapping import GamepadSnapshot
from riso_control.records import RobotCommand
from riso_control.sim import Simulator, WorldEvent

log = logging.getLogger(__name__)


@dataclass
class _Motion:
    dq_radps: FloatArray
    #: Twist to re-solve each step through the Jacobian, or None for a joint-velocity motion.
    twist: FloatArray | None
    until_t_s: float


class SimulatedRig:
    """Owns the simulator and the command its devices assemble; step it once per tick."""

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim
        self.command = RobotCommand(np.zeros(7), 0.0, 0.0, "hold")
        self._motion: _Motion | None = None

    def set_motion(self, dq_radps: FloatArray, twist: FloatArray | None, duration_s: float) -> None:
        self._motion = _Motion(dq_radps.copy(), twist, self.sim.t_s + max(duration_s, 0.0))

    def clear_motion(self) -> None:
        self._motion = None

    def step(self) -> list[WorldEvent]:
        """Apply the assembled command for one simulator step and advance its clock."""
        dq = np.zeros(7)
        m = self._motion
        if m is not None and self.sim.t_s < m.until_t_s - 1e-12:
            if m.twist is not None:
                # Re-solve each step: a Cartesian velocity holds in Cartesian space, as on the arm.
                _, jac = kinematics.tcp_jacobian(self.sim.q)
                dq = kinematics.dls_ik(self.sim.q, jac, m.twist, self.sim.config.dt_s)
            else:
                dq = m.dq_radps
        elif m is not None:
            # The motion ran out: the arm stops by itself, like franky's short-lived motions.
            self._motion = None
        self.sim.apply(replace(self.command, dq_radps=dq))
        events = self.sim.step()
        # Finger commands are edges: the simulator latches them, so send each once.
        if self.command.finger != "hold":
            self.command = replace(self.command, finger="hold")
        return events


class _SimDevice:
    """Connection bookkeeping shared by the simulated devices."""

    name: str

    def __init__(self, rig: SimulatedRig, name: str) -> None:
        self.rig = rig
        self.name = name
        self._connected = False

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def _check(self) -> None:
        if not self._connected:
            raise DeviceNotConnected(f"{self.name} is not connected")


class SimulatedArm(_SimDevice, Arm):
    """The simulator's kinematic Panda behind the ``Arm`` protocol."""

    def __init__(self, rig: SimulatedRig, name: str = "simulated arm") -> None:
        super().__init__(rig, name)

    def read_state(self) -> ArmState:
        self._check()
        s = self.rig.sim.state()
        return ArmState(
            t_s=s.t_s,
            q_rad=s.q_rad,
            dq_radps=s.dq_radps,
            ee_pose=self.rig.sim.tcp.copy(),
            wrench_ext=s.wrench_ext.copy(),
        )

    def send_twist(self, twist: FloatArray, duration_s: float) -> None:
        self._check()
        twist = np.asarray(twist, dtype=np.float64)
        if twist.shape != (6,) or not np.all(np.isfinite(twist)):
            raise ValueError("twist must be 6 finite numbers [vx, vy, vz, wx, wy, wz]")
        self.rig.set_motion(np.zeros(7), twist.copy(), duration_s)

    def send_joint_velocity(self, dq_radps: FloatArray, duration_s: float) -> None:
        self._check()
        dq = np.asarray(dq_radps, dtype=np.float64)
        if dq.shape != (7,) or not np.all(np.isfinite(dq)):
            raise ValueError("joint velocity must be 7 finite numbers")
        self.rig.set_motion(dq, None, duration_s)

    def stop(self) -> None:
        self._check()
        self.rig.clear_motion()

    def recover(self) -> bool:
        # The simulator has no reflexes: there is never anything to recover from.
        self._check()
        return True


class SimulatedGripper(_SimDevice, Gripper):
    """The simulator's Franka Hand. A grasp needs no width: the fingers stop on contact."""

    def __init__(self, rig: SimulatedRig, name: str = "simulated hand") -> None:
        super().__init__(rig, name)

    def read_state(self) -> GripperState:
        self._check()
        s = self.rig.sim.state()
        hand = self.rig.sim.config.hand
        return GripperState(
            width_m=s.gripper_width_m, max_width_m=hand.max_width_m, grasped=s.grasped
        )

    def grasp(self, width_m: float, force_n: float, speed_mps: float = 0.05) -> None:
        self._check()
        if not (math.isfinite(force_n) and force_n >= 0.0):
            raise ValueError("grasp force must be a finite number ≥ 0 N")
        self.rig.command = replace(self.rig.command, finger="close", grip_force_n=force_n)

    def move(self, width_m: float, speed_mps: float = 0.05) -> None:
        # The simulated hand only opens or closes fully; a move wider than now opens it.
        self._check()
        if width_m >= self.rig.sim.width_m:
            self.open()
        else:
            self.rig.command = replace(self.rig.command, finger="close", grip_force_n=0.0)

    def open(self) -> None:
        self._check()
        self.rig.command = replace(self.rig.command, finger="open", grip_force_n=0.0)


class SimulatedPressureRegulator(_SimDevice, PressureRegulator):
    """The simulated pads' regulator, clamped to the pad's pressure range."""

    def __init__(self, rig: SimulatedRig, name: str = "simulated pressure regulator") -> None:
        super().__init__(rig, name)
        self._commanded_psi = 0.0

    def set_pressure_psi(self, pressure_psi: float) -> float:
        self._check()
        if not math.isfinite(pressure_psi):
            raise ValueError("pressure setpoint must be finite")
        pad = self.rig.sim.config.pad
        p = min(max(pressure_psi, pad.pressure_min_psi), pad.pressure_max_psi)
        self._commanded_psi = p
        self.rig.command = replace(self.rig.command, pressure_setpoint_psi=p)
        return p

    @property
    def commanded_psi(self) -> float:
        return self._commanded_psi


class SimulatedDetector(_SimDevice, ObjectDetector):
    """A perfect camera: the simulator's objects still on the table, with their catalog sizes."""

    def __init__(
        self,
        rig: SimulatedRig,
        specs: Iterable[ObjectSpec],
        name: str = "simulated camera",
    ) -> None:
        super().__init__(rig, name)
        self._specs = {s.name: s for s in specs}

    def detect(self) -> list[Detection]:
        self._check()
        out: list[Detection] = []
        for view in self.rig.sim.object_views():
            if view.status != "table":
                continue
            spec = self._specs.get(view.name)
            if spec is None:
                continue
            sx, sy = (
                (spec.size_x_m, spec.size_y_m)
                if spec.shape == "box"
                else (spec.diameter_m, spec.diameter_m)
            )
            out.append(
                Detection(
                    centre_m=view.centre_m.copy(),
                    size_x_m=sx,
                    size_y_m=sy,
                    yaw_rad=view.yaw_rad,
                    height_m=view.height_m,
                    area_m2=spec.footprint_area_m2,
                    name=view.name,
                    match_error_m=0.0,
                )
            )
        return out


class ScriptedInput(_SimDevice, InputDevice):
    """Plays back a list of snapshots, one per ``read()``, then holds the last (or neutral)."""

    def __init__(
        self, snapshots: Iterable[GamepadSnapshot] = (), name: str = "scripted gamepad"
    ) -> None:
        self.name = name
        self._connected = False
        self._queue: deque[GamepadSnapshot] = deque(snapshots)
        self._last = GamepadSnapshot.neutral()

    def push(self, snap: GamepadSnapshot) -> None:
        """Queue one more snapshot."""
        self._queue.append(snap)

    def read(self) -> GamepadSnapshot | None:
        if not self._connected:
            return None
        if self._queue:
            self._last = self._queue.popleft()
        return self._last
