"""The simulated devices: every protocol on the embedded simulator."""

from __future__ import annotations

import numpy as np
import pytest

from riso_control.catalog import load_catalog
from riso_control.drivers.base import (
    Arm,
    DeviceMissingSDK,
    DeviceNotConnected,
    Gripper,
    InputDevice,
    ObjectDetector,
    PressureRegulator,
    import_sdk,
)
from riso_control.input_mapping import GamepadSnapshot
from riso_control.scene import random_layout
from riso_control.sim import Simulator
from tests.fakes.simulated_devices import (
    ScriptedInput,
    SimulatedArm,
    SimulatedDetector,
    SimulatedGripper,
    SimulatedPressureRegulator,
    SimulatedRig,
)

SPECS = load_catalog()


@pytest.fixture
def rig() -> SimulatedRig:
    return SimulatedRig(Simulator(SPECS, random_layout(SPECS, seed=1)))


def test_each_simulated_device_satisfies_its_protocol(rig: SimulatedRig) -> None:
    assert isinstance(SimulatedArm(rig), Arm)
    assert isinstance(SimulatedGripper(rig), Gripper)
    assert isinstance(SimulatedPressureRegulator(rig), PressureRegulator)
    assert isinstance(SimulatedDetector(rig, SPECS), ObjectDetector)
    assert isinstance(ScriptedInput(), InputDevice)


def test_a_twist_moves_the_tcp_and_stops_when_the_loop_falls_silent(rig: SimulatedRig) -> None:
    with SimulatedArm(rig) as arm:
        s0 = arm.read_state()
        for _ in range(50):  # 0.5 s at 100 Hz, each command a 30 ms motion
            arm.send_twist(np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.03)
            rig.step()
        s1 = arm.read_state()
        assert s1.t_s == pytest.approx(s0.t_s + 0.5)
        assert s1.ee_position_m[0] - s0.ee_position_m[0] == pytest.approx(0.025, abs=0.003)
        for _ in range(10):
            rig.step()
        s2 = arm.read_state()
        for _ in range(10):
            rig.step()
        assert np.allclose(arm.read_state().q_rad, s2.q_rad)
    with pytest.raises(DeviceNotConnected):
        arm.read_state()


def test_hand_pads_and_camera(rig: SimulatedRig) -> None:
    with (
        SimulatedGripper(rig) as hand,
        SimulatedPressureRegulator(rig) as pads,
        SimulatedDetector(rig, SPECS) as cam,
    ):
        assert pads.set_pressure_psi(-40.0) == -13.0
        assert pads.commanded_psi == -13.0
        hand.grasp(0.02, 20.0)
        for _ in range(100):
            rig.step()
        assert rig.sim.state().pressure_psi < -12.0
        assert hand.read_state().width_m < 0.01  # nothing between the fingers: fully closed
        hand.open()
        for _ in range(100):
            rig.step()
        assert hand.read_state().width_m == pytest.approx(0.08)
        names = {d.name for d in cam.detect()}
        assert names == {s.name for s in SPECS}


def test_scripted_input_plays_back_and_holds() -> None:
    press = GamepadSnapshot((0.0, -1.0, 0.0, 0.0), (0.0,) * 17)
    pad = ScriptedInput([press])
    assert pad.read() is None  # not connected yet
    with pad:
        assert pad.read() == press
        assert pad.read() == press


def test_missing_sdk_message_is_the_install_command() -> None:
    with pytest.raises(DeviceMissingSDK) as err:
        import_sdk("no_such_vendor_sdk", device="the widget", package="widget-sdk", extra="widget")
    assert str(err.value).endswith("run: pip install 'riso[widget]'")


def test_importing_every_driver_module_imports_no_vendor_sdk() -> None:
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import riso_control.drivers.check, riso_control.drivers.franka, "
        "riso_control.drivers.pressure_serial, riso_control.drivers.realsense, "
        "riso_control.drivers.gamepad, riso_control.drivers.detection, "
        "riso_control.drivers.factory, riso_control.drivers.firmware_emulator\n"
        "sdks = {'franky', 'serial', 'pyrealsense2', 'cv2', 'pygame', 'panda_py', 'server'}\n"
        "print(sorted(sdks & set(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
