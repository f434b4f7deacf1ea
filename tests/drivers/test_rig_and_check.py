"""rig.toml loading (errors name the field) and ``check_rig`` against real protocol simulators."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from riso_control.drivers.check import check_rig
from riso_control.drivers.firmware_emulator import FirmwareEmulator
from riso_control.drivers.rig import RigError, load_rig, parse_rig

EXAMPLE = Path(__file__).resolve().parents[2] / "rig.example.toml"


def _example() -> dict[str, object]:
    return tomllib.loads(EXAMPLE.read_text("utf-8"))


def test_the_example_rig_file_loads() -> None:
    rig = load_rig(EXAMPLE)
    assert rig.robot is not None and rig.robot.host == "172.16.0.2"
    assert rig.pressure is not None and rig.pressure.baud == 115200
    assert rig.pressure.calibration.volts_for(0.0) == pytest.approx(6.0)
    assert rig.camera is not None and rig.camera.extrinsic.shape == (4, 4)
    assert np.allclose(rig.camera.extrinsic[:3, 3], [0.47, 0.0, 0.72])
    assert rig.hand is not None and rig.gamepad is not None


@pytest.mark.parametrize(
    ("section", "key", "value", "message"),
    [
        ("robot", "host", None, r"\[robot\] host: missing"),
        ("robot", "home_q_rad", [0.0] * 6, r"\[robot\] home_q_rad: needs 7 numbers"),
        ("robot", "relative_dynamics_factor", 3.0, r"\[robot\] relative_dynamics_factor"),
        ("pressure", "calibration_volts", [0, 1, 0.5, 2, 3, 4], r"\[pressure\] calibration.*"),
        ("pressure", "safe_max_psi", 5.0, r"inside the calibrated range"),
        ("pressure", "baud", "fast", r"\[pressure\] baud: must be an integer"),
        ("camera", "extrinsic", [[1, 0, 0, 0]] * 4, r"\[camera\] extrinsic: not a rigid"),
        ("camera", "mount", "ceiling", r"\[camera\] mount: must be one of fixed, hand"),
    ],
)
def test_a_wrong_or_missing_value_names_the_field(
    section: str, key: str, value: object, message: str
) -> None:
    data = _example()
    table = data[section]
    assert isinstance(table, dict)
    if value is None:
        del table[key]
    else:
        table[key] = value
    with pytest.raises(RigError, match=message):
        parse_rig(data)


def test_a_missing_rig_file_is_a_clear_report(tmp_path: Path) -> None:
    (report,) = check_rig(tmp_path / "nope.toml")
    assert not report.ok and "cannot read rig file" in report.detail


@pytest.mark.serial_emulator
@pytest.mark.timeout(60)
def test_check_reports_each_device_and_who_failed(tmp_path: Path) -> None:
    pytest.importorskip("serial", reason="pyserial missing: pip install 'riso[serial]'")
    pytest.importorskip("franky", reason="franky-control missing: pip install 'riso[franka]'")
    with FirmwareEmulator(tmp_path / "ttyPAD") as emu:
        rig = tmp_path / "rig.toml"
        text = EXAMPLE.read_text("utf-8")
        text = text.replace(
            'port = "/dev/serial/by-id/usb-Arduino__www.arduino.cc__0043_0000000000000000-if00"',
            f'port = "{emu.port}"',
        )
        # Nothing listens on this loopback address: the arm must fail with a reason.
        text = text.replace('host = "172.16.0.2"', 'host = "127.0.0.9"').replace(
            "realtime = true", "realtime = false"
        )
        head = text.split("[camera]")[0]
        rig.write_text(head.replace("[hand]", "[hand]\n") + "\n", "utf-8")
        reports = check_rig(rig)
        assert emu.wait_for_frames(1)
    by_name = {r.device: r for r in reports}
    pad = by_name[f"pad pressure regulator on {emu.port}"]
    assert pad.ok and "+0.00 psi" in pad.detail
    arm = by_name["Franka arm at 127.0.0.9"]
    assert not arm.ok and "cannot connect" in arm.detail
    assert "Franka Hand at 127.0.0.9" in by_name
    assert not all(r.ok for r in reports)
