"""drivers/factory.py: the one door from rig.toml to devices, used by hw check and the backend."""

from __future__ import annotations

from pathlib import Path

import pytest

from riso_control.backends.rig import hardware_backend
from riso_control.catalog import load_catalog
from riso_control.drivers.base import DeviceError
from riso_control.drivers.check import check_rig
from riso_control.drivers.factory import make_arm, make_gripper, make_regulator
from riso_control.drivers.franka import FrankaArm, FrankaHand, PandaPyArm
from riso_control.drivers.rig import load_rig

EXAMPLE = Path(__file__).resolve().parents[2] / "rig.example.toml"


def _rig_file(tmp_path: Path, kind: str) -> Path:
    text = EXAMPLE.read_text("utf-8")
    assert 'kind = "fr3"' in text
    path = tmp_path / f"{kind}.toml"
    path.write_text(text.replace('kind = "fr3"', f'kind = "{kind}"'), encoding="utf-8")
    return path


def test_a_panda_rig_gets_the_panda_driver(tmp_path: Path) -> None:
    rig = load_rig(_rig_file(tmp_path, "panda"))
    assert rig.robot is not None and rig.robot.kind == "panda"
    arm = make_arm(rig.robot)
    assert isinstance(arm, PandaPyArm) and arm.host == rig.robot.host
    with pytest.raises(DeviceError, match="no hand driver for a Panda"):
        make_gripper(rig.robot)


def test_an_fr3_rig_gets_the_fr3_drivers_with_its_settings(tmp_path: Path) -> None:
    rig = load_rig(_rig_file(tmp_path, "fr3"))
    assert rig.robot is not None and rig.pressure is not None
    arm = make_arm(rig.robot)
    assert isinstance(arm, FrankaArm) and not isinstance(arm, PandaPyArm)
    assert arm.host == rig.robot.host
    assert isinstance(make_gripper(rig.robot), FrankaHand)
    regulator = make_regulator(rig.pressure)
    assert regulator.port == rig.pressure.port
    assert regulator.keepalive_s == rig.pressure.keepalive_s


def test_the_hardware_backend_builds_a_panda_rig_as_a_panda(tmp_path: Path) -> None:
    """Before the factory the backend drove every rig as an FR3; now it refuses a Panda rig
    it cannot drive whole (no Panda hand driver) before any device is touched."""
    with pytest.raises(DeviceError, match="Panda"):
        hardware_backend(_rig_file(tmp_path, "panda"), tuple(load_catalog()))


def test_hw_check_names_the_panda_arm_and_the_missing_hand_driver(tmp_path: Path) -> None:
    path = _rig_file(tmp_path, "panda")
    head = path.read_text("utf-8").split("[pressure]")[0]
    path.write_text(head, encoding="utf-8")
    reports = check_rig(path)
    by_device = {r.device: r for r in reports}
    arm = by_device["Panda arm at 172.16.0.2"]
    assert not arm.ok  # panda-python is not installed here, or nothing answers
    hand = by_device["Franka Hand"]
    assert not hand.ok and "no hand driver for a Panda" in hand.detail
