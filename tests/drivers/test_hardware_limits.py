"""The rig's speed limits from rig.toml bound the controller: they can only slow it down."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from riso_control.catalog import load_catalog
from riso_control.controller import Controller, ControllerConfig
from riso_control.drivers.rig import RigConfig, load_rig
from riso_control.input_mapping import OperatorCommand
from riso_control.scene import random_layout
from riso_control.sim.world import Simulator

EXAMPLE = Path(__file__).parents[2] / "rig.example.toml"


def _within_rig(config: ControllerConfig, rig: RigConfig) -> ControllerConfig:
    assert rig.robot is not None
    return config.within_limits(rig.robot.max_speed_mps, rig.robot.max_rotation_radps)


def test_the_example_rig_caps_the_tcp_speed_at_its_own_limit() -> None:
    rig = load_rig(EXAMPLE)
    assert rig.robot is not None
    config = _within_rig(ControllerConfig(), rig)
    assert config.envelope.max_speed_mps == min(0.25, rig.robot.max_speed_mps)
    assert config.assist_max_speed_mps <= config.envelope.max_speed_mps


def test_a_slow_rig_makes_the_commanded_velocity_slow(tmp_path: Path) -> None:
    text = EXAMPLE.read_text().replace("max_speed_mps = 0.15", "max_speed_mps = 0.05")
    slow = tmp_path / "rig.toml"
    slow.write_text(text)
    config = _within_rig(ControllerConfig(mode="human"), load_rig(slow))
    specs = load_catalog()
    sim = Simulator(specs, random_layout(specs, 1))
    controller = Controller(config)
    controller.set_objects(sim.object_views())
    # Full stick forward asks for 0.15 m/s; the rig allows 0.05.
    _, record = controller.tick(sim.state(), OperatorCommand(np.array([0.15, 0.0, 0.0]), True))
    assert math.isclose(float(np.linalg.norm(record.a)), 0.05, rel_tol=1e-9)


def test_a_fast_rig_never_raises_the_controllers_own_caps(tmp_path: Path) -> None:
    text = EXAMPLE.read_text().replace("max_speed_mps = 0.15", "max_speed_mps = 0.5")
    fast = tmp_path / "rig.toml"
    fast.write_text(text)
    base = ControllerConfig()
    config = _within_rig(base, load_rig(fast))
    assert config.envelope.max_speed_mps == base.envelope.max_speed_mps
    assert config.assist_max_speed_mps == base.assist_max_speed_mps
    assert dataclasses.replace(config, envelope=base.envelope) == base
