"""The one door from ``rig.toml`` to devices: every driver the rig names is built here.

``riso hw check`` and the hardware backend both build their devices through these functions, so
they can never disagree about what a rig is (before, the check honoured ``kind = "panda"`` while
the backend always built the FR3 driver). Each function returns an unconnected device; vendor SDKs
are imported by the drivers when they connect, so building never needs an optional extra.
"""

from __future__ import annotations

from riso_control import kinematics
from riso_control.catalog import ObjectSpec
from riso_control.drivers.base import (
    Arm,
    DeviceError,
    FloatArray,
    Gripper,
    InputDevice,
    ObjectDetector,
)
from riso_control.drivers.franka import FrankaArm, FrankaHand, PandaPyArm
from riso_control.drivers.gamepad import PygameGamepad
from riso_control.drivers.pressure_serial import SerialPressureRegulator
from riso_control.drivers.realsense import RealSenseCamera, RealSenseDetector
from riso_control.drivers.rig import CameraConfig, GamepadConfig, PressureConfig, RobotConfig


def make_arm(robot: RobotConfig) -> Arm:
    """The arm driver for ``[robot]``: franky for an FR3, panda-python for a Panda (FER)."""
    if robot.kind == "panda":
        return PandaPyArm(robot.host)
    return FrankaArm(
        robot.host, relative_dynamics_factor=robot.relative_dynamics_factor, realtime=robot.realtime
    )


def make_gripper(robot: RobotConfig) -> Gripper:
    """The Franka Hand on ``[robot]``'s controller.

    Raises:
        DeviceError: for a Panda: the hand driver is franky's, which cannot share a process with
            panda-python (see ``drivers/franka.py``), and no panda-python hand driver exists yet.
    """
    if robot.kind == "panda":
        raise DeviceError(
            f'Franka Hand at {robot.host}: no hand driver for a Panda (kind = "panda") yet; '
            "the FR3 hand driver (franky) cannot share a process with panda-python"
        )
    return FrankaHand(robot.host)


def make_regulator(pressure: PressureConfig) -> SerialPressureRegulator:
    """The pads' pressure regulator on ``[pressure]``'s serial port."""
    return SerialPressureRegulator(
        pressure.port,
        pressure.calibration,
        baud=pressure.baud,
        max_rate_hz=pressure.max_rate_hz,
        keepalive_s=pressure.keepalive_s,
    )


def make_camera(camera: CameraConfig) -> RealSenseCamera:
    """The RealSense depth camera of ``[camera]`` (the detector's eyes; ``hw check`` reads it)."""
    return RealSenseCamera(
        camera.serial,
        width=camera.width,
        height=camera.height,
        fps=camera.fps,
        intrinsics_override=camera.intrinsics_override,
    )


def make_detector(camera: CameraConfig, specs: tuple[ObjectSpec, ...], arm: Arm) -> ObjectDetector:
    """The object detector on ``[camera]``; ``arm`` places a camera mounted on the hand."""
    extrinsic = camera.extrinsic

    def camera_pose() -> FloatArray:
        if camera.mount == "fixed":
            return extrinsic
        # On the hand: T_base_cam = T_base_flange · T_flange_cam, at the time of capture.
        flange: FloatArray = kinematics.forward_kinematics(arm.read_state().q_rad) @ extrinsic
        return flange

    return RealSenseDetector(make_camera(camera), camera_pose, specs)


def make_input(gamepad: GamepadConfig) -> InputDevice:
    """The local gamepad of ``[gamepad]``."""
    return PygameGamepad(gamepad.index)
