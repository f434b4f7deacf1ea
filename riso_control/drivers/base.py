"""One small protocol per device kind, the records they speak, and the errors they raise.

The server and the controller depend on these protocols only. Each real device lives in its own
module (``franka``, ``pressure_serial``, ``realsense``, ``gamepad``) and imports its vendor SDK
inside its constructor or ``connect``, never at module import, so that the base install (the
simulator) needs none of them; ``simulated`` implements every protocol on top of
``riso_control.sim.Simulator``.

Frames and units: the robot base frame (x forward, y left, z up), SI units, pad pressure in psi.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from types import ModuleType, TracebackType
from typing import Protocol, Self, runtime_checkable

import numpy as np
import numpy.typing as npt

from riso_control.input_mapping import GamepadSnapshot

FloatArray = npt.NDArray[np.float64]


# --- errors --------------------------------------------------------------------------------------
class DeviceError(RuntimeError):
    """A device failed to connect, answer or execute a command; the message says which and why."""


class DeviceNotConnected(DeviceError):
    """A device was used before ``connect()`` or after ``close()``."""


class DeviceMissingSDK(DeviceError):
    """A device's vendor library is not installed; the message is the command that installs it."""

    def __init__(self, device: str, package: str, extra: str) -> None:
        self.device = device
        self.package = package
        self.extra = extra
        self.install_command = f"pip install 'riso[{extra}]'"
        super().__init__(
            f"{device} needs the Python package {package!r}, which is not installed; "
            f"run: {self.install_command}"
        )


def import_sdk(module: str, *, device: str, package: str, extra: str) -> ModuleType:
    """Import a vendor SDK at the moment a device needs it.

    Args:
        module: the import name (``"franky"``, ``"serial"``, ``"pyrealsense2"``, ``"pygame"``).
        device: what needs it, for the message (``"the Franka arm"``).
        package: the PyPI distribution that provides it (``"franky-control"``).
        extra: the ``riso`` extra that installs it (``"franka"``).

    Raises:
        DeviceMissingSDK: when the module cannot be imported.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise DeviceMissingSDK(device, package, extra) from exc


# --- records -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmState:
    """What an arm reports: its own clock, joints, end-effector pose and the external wrench.

    ``t_s`` is the robot's clock (libfranka's ``state.time`` on the real arm, the simulator's
    time in simulation), not the wall clock.
    """

    t_s: float
    #: Joint angles [rad] and velocities [rad/s], shape (7,).
    q_rad: FloatArray
    dq_radps: FloatArray
    #: End-effector (TCP) pose, shape (4, 4), base frame.
    ee_pose: FloatArray
    #: External wrench on the end effector [N, N·m], shape (6,), base frame: what the environment
    #: exerts on the robot (libfranka's ``O_F_ext_hat_K``).
    wrench_ext: FloatArray = field(default_factory=lambda: np.zeros(6))
    #: True while the arm reports an error (a reflex) that needs ``recover()``.
    has_errors: bool = False

    @property
    def ee_position_m(self) -> FloatArray:
        """TCP position, shape (3,), base frame [m]."""
        out: FloatArray = self.ee_pose[:3, 3].copy()
        return out


@dataclass(frozen=True)
class GripperState:
    """The two-finger hand: opening width [m], its maximum, and whether it holds something."""

    width_m: float
    max_width_m: float
    grasped: bool
    #: True while a move or grasp started by the driver has not finished.
    busy: bool = False


@dataclass(frozen=True)
class Detection:
    """One object the camera found on the table, in the base frame.

    The footprint is the minimum-area rectangle around the object's top-view outline:
    ``size_x_m`` is its side along ``yaw_rad`` (the angle of that side from the base x axis).
    """

    #: Centre of the object's volume (footprint centre, half its height above the table),
    #: shape (3,), base frame [m], the same convention as ``ObjectView.centre_m``.
    centre_m: FloatArray
    size_x_m: float
    size_y_m: float
    yaw_rad: float
    height_m: float
    #: Area of the outline's convex hull [m²] (smaller than the rectangle's for round things).
    area_m2: float
    #: The catalog object it was matched to by size, or None when nothing fits.
    name: str | None = None
    #: How far the match is from the catalog's dimensions [m] (root-mean-square of the
    #: footprint and height differences); infinity when unmatched.
    match_error_m: float = float("inf")


# --- protocols -----------------------------------------------------------------------------------
class Device(Protocol):
    """Anything with a connection: ``connect()``/``close()`` and a ``with`` block for both.

    Implementations may subclass this protocol explicitly to inherit the context-manager methods.
    """

    #: A short human name for reports (``"franka arm at 172.16.0.2"``).
    name: str

    def connect(self) -> None:
        """Open the connection; idempotent. Raises ``DeviceError`` with the reason on failure."""
        ...

    def close(self) -> None:
        """Release the device; idempotent and never raises for an already closed device."""
        ...

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


@runtime_checkable
class Arm(Device, Protocol):
    """A 7-joint arm streamed velocity commands by the control loop.

    Every velocity command is short-lived: it holds for ``duration_s`` and then the arm stops by
    itself, so that a loop that falls silent (a crash, a hung process) stops the arm.
    """

    def read_state(self) -> ArmState:
        """The latest state. Raises ``DeviceError`` when the arm does not answer."""
        ...

    def send_twist(self, twist: FloatArray, duration_s: float) -> None:
        """Move the TCP at ``twist`` = [v (m/s); ω (rad/s)], shape (6,), base frame.

        Replaces any motion in progress; the arm stops by itself ``duration_s`` later unless
        another command arrives.
        """
        ...

    def send_joint_velocity(self, dq_radps: FloatArray, duration_s: float) -> None:
        """Move the joints at ``dq_radps``, shape (7,), for at most ``duration_s``."""
        ...

    def stop(self) -> None:
        """Bring the arm to rest now (a controlled stop, not an emergency stop)."""
        ...

    def recover(self) -> bool:
        """Clear a reflex error where that is safe. Returns True when the arm can move again."""
        ...


@runtime_checkable
class Gripper(Device, Protocol):
    """The two-finger hand. Commands start a motion and return; ``read_state`` shows progress."""

    def read_state(self) -> GripperState: ...

    def grasp(self, width_m: float, force_n: float, speed_mps: float = 0.05) -> None:
        """Close toward an object ``width_m`` wide and hold it with ``force_n``."""
        ...

    def move(self, width_m: float, speed_mps: float = 0.05) -> None:
        """Move the fingers to ``width_m`` apart without force control."""
        ...

    def open(self) -> None:
        """Open the fingers fully (releasing whatever they hold)."""
        ...


@runtime_checkable
class PressureRegulator(Device, Protocol):
    """The pads' pressure regulator. Open loop: it reports what it was told, not a measurement."""

    def set_pressure_psi(self, pressure_psi: float) -> float:
        """Command a pad pressure [psi]; returns the setpoint actually commanded (after clamping
        to the rig's safe range)."""
        ...

    @property
    def commanded_psi(self) -> float:
        """The setpoint last sent to the regulator [psi] (not a sensor reading)."""
        ...


@runtime_checkable
class ObjectDetector(Device, Protocol):
    """Finds the objects on the table."""

    def detect(self) -> list[Detection]:
        """One detection pass: every object standing on the table, base frame."""
        ...


@runtime_checkable
class InputDevice(Device, Protocol):
    """An operator's handheld device, read as W3C "standard" gamepad snapshots."""

    def read(self) -> GamepadSnapshot | None:
        """The current snapshot, or None when the device has gone (unplugged, disconnected)."""
        ...
