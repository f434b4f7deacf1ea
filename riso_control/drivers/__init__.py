"""Device drivers: one protocol per device kind (``base``), a simulated implementation of each
(``simulated``), and the real devices, each in its own module with its SDK imported lazily:
``franka`` (franky), ``pressure_serial`` (pyserial), ``realsense`` + ``detection``
(pyrealsense2, OpenCV), ``gamepad`` (pygame). ``rig`` loads ``rig.toml``; ``check`` is
``riso hw check``.

Importing this package imports no vendor SDK.
"""

from riso_control.drivers.base import (
    Arm,
    ArmState,
    Detection,
    Device,
    DeviceError,
    DeviceMissingSDK,
    DeviceNotConnected,
    Gripper,
    GripperState,
    InputDevice,
    ObjectDetector,
    PressureRegulator,
)

__all__ = [
    "Arm",
    "ArmState",
    "Detection",
    "Device",
    "DeviceError",
    "DeviceMissingSDK",
    "DeviceNotConnected",
    "Gripper",
    "GripperState",
    "InputDevice",
    "ObjectDetector",
    "PressureRegulator",
]
