"""The simulator's arm is not a perfect position source, and the pads' seal changes with time.

A compliant, force-limited contact (the arm's stiffness in series with the contact's), the
membrane drawing back as it deflates, a seal that keeps only what was locked when the preload
drops, and a locked seal that peels when the pad slides.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from riso_control import kinematics, physics
from riso_control.catalog import ObjectSpec, parse_catalog
from riso_control.sim import SimConfig, Simulator
from tests.riso_control.simdrive import Driver, single_object_sim

PAD = physics.PadParams()
CFG = SimConfig()
#: The arm's spring in series with the pad's foam [N/m].
SERIES_NPM = 1.0 / (1.0 / CFG.arm_stiffness_npm + 1.0 / PAD.stiffness_npm)
TOP_M = 0.02
X_M, Y_M = 0.5, -0.05


def _slab() -> ObjectSpec:
    """A 20 cm square, 2 cm tall, smooth and flat: the pad's whole disk lies on it."""
    return parse_catalog(
        {
            "object": [
                {
                    "name": "Slab",
                    "grasp": "soft",
                    "shape": "box",
                    "size_x_m": 0.2,
                    "size_y_m": 0.2,
                    "height_m": TOP_M,
                    "mass_kg": 0.05,
                    "surface": "smooth_plastic",
                    "top_flat_fraction": 1.0,
                    "source": "test",
                }
            ]
        }
    )[0]


def _ref_pad_z(sim: Simulator) -> float:
    """Where the arm's reference puts pad 1 (what the commands integrate), base frame z [m]."""
    ref = kinematics.grasp_frame_positions(kinematics.tcp_pose(sim.q), sim.width_m)
    return float(ref[1, 2])


def _move_reference(
    drive: Driver, velocity_mps: tuple[float, float, float], seconds: float
) -> None:
    """Command a constant TCP velocity (orientation held) for ``seconds``."""
    sim = drive.sim
    goal = kinematics.tcp_pose(kinematics.Q_HOME_RAD)[:3, :3]
    dt = sim.config.dt_s
    for _ in range(round(seconds / dt)):
        tcp, jac = kinematics.tcp_jacobian(sim.q)
        omega = 2.0 * kinematics.rotation_error(tcp[:3, :3], goal)
        twist = np.concatenate([np.asarray(velocity_mps), omega])
        drive.step(kinematics.dls_ik(sim.q, jac, twist, dt))


def _pad_on_slab() -> tuple[Simulator, Driver]:
    """Pad 1 resting on the slab's top at zero force, the arm's reference exactly there."""
    sim, drive = single_object_sim(_slab(), X_M, Y_M)
    pad = sim.grasp_positions[1]
    offset = np.array([X_M, Y_M]) - pad[:2]
    tcp = sim.grasp_positions[0]
    drive.move("rigid", (tcp[0] + offset[0], tcp[1] + offset[1], TOP_M + 0.02))
    drive.move("soft_1", (X_M, Y_M, TOP_M + 1e-4), speed_mps=0.02)
    assert sim.contact_force_n == 0.0
    return sim, drive


def _press(drive: Driver, depth_m: float) -> None:
    _move_reference(drive, (0.0, 0.0, -depth_m / 0.5), 0.5)
    drive.wait(0.3)


def test_pressing_the_reference_below_the_surface_makes_a_force_through_the_stiffness() -> None:
    sim, drive = _pad_on_slab()
    _press(drive, 0.003)
    below_m = TOP_M - _ref_pad_z(sim)
    force = float(sim.state().wrench_ext[2])
    # Arm and foam in series: 1000 N/m, about 3 N for 3 mm, and the hand stops above its
    # reference by the arm's share of the deflection.
    assert force == pytest.approx(SERIES_NPM * below_m, rel=0.03)
    assert sim.compliance_lift_m == pytest.approx(force / CFG.arm_stiffness_npm, rel=1e-6)
    assert sim.grasp_positions[1, 2] == pytest.approx(_ref_pad_z(sim) + sim.compliance_lift_m)
    assert TOP_M - sim.grasp_positions[1, 2] == pytest.approx(force / PAD.stiffness_npm, rel=0.03)


def test_the_contact_force_is_limited_and_the_reference_winds_no_further() -> None:
    sim, drive = _pad_on_slab()
    _press(drive, 0.04)  # 4 cm below the surface: 40 N through the series spring
    force = float(sim.state().wrench_ext[2])
    assert force == pytest.approx(CFG.arm_force_limit_n, rel=1e-6)
    windup_m = sim.grasp_positions[1, 2] - _ref_pad_z(sim)
    assert windup_m == pytest.approx(CFG.arm_force_limit_n / CFG.arm_stiffness_npm, rel=0.02)
    # The reference is no further below than the windup: rising by the windup and the
    # contact's own deflection (and a millimetre) takes the pad off.
    deflection_m = TOP_M - sim.grasp_positions[1, 2]
    _move_reference(drive, (0.0, 0.0, (windup_m + deflection_m + 0.001) / 0.5), 0.5)
    assert sim.contact_force_n == 0.0


def test_the_membrane_draws_back_as_it_deflates_and_unloads_a_hand_that_holds_still() -> None:
    sim, drive = _pad_on_slab()
    _press(drive, 0.004)
    before = sim.contact_force_n
    drive.pressure_setpoint_psi = -13.0
    drive.wait(0.5)
    after = sim.contact_force_n
    assert before - after == pytest.approx(SERIES_NPM * PAD.membrane_retract_m, rel=0.03)


def _seal_after_deflating(hand_rise_m: float) -> float:
    """Preload 4 mm, then deflate in 2 psi steps every 0.25 s while the hand rises."""
    sim, drive = _pad_on_slab()
    _press(drive, 0.004)
    drive.wait(0.5)
    full = sim.pad_seal_m2(0)
    assert full == pytest.approx(math.pi * PAD.active_radius_m**2, rel=0.05)
    steps = 7
    for n in range(1, steps + 1):
        drive.pressure_setpoint_psi = max(-2.0 * n, -13.0)
        _move_reference(drive, (0.0, 0.0, hand_rise_m / steps / 0.25), 0.25)
    drive.wait(0.5)
    return sim.pad_seal_m2(0) / full


def test_a_seal_keeps_what_was_locked_and_loses_what_was_not_when_the_preload_drops() -> None:
    held = _seal_after_deflating(0.0)
    relaxed = _seal_after_deflating(0.0035)  # the hand eases off while the pad deflates
    # Held preload: the membrane drawing back still leaves 4 mm − 1.5 mm of preload (full seal).
    assert held > 0.95
    # Eased off to almost nothing: what was not yet locked let go.
    assert relaxed < 0.8 * held


def _sealed_then_slide(pressure_psi: float, slide_m: float) -> float:
    sim, drive = _pad_on_slab()
    _press(drive, 0.005)
    drive.pressure_setpoint_psi = pressure_psi
    drive.wait(1.0)
    before = sim.pad_seal_m2(0)
    _move_reference(drive, (slide_m / 0.5, 0.0, 0.0), 0.5)
    drive.wait(0.3)
    return sim.pad_seal_m2(0) / before


def test_a_locked_seal_peels_when_the_pad_slides_and_an_unlocked_one_reconforms() -> None:
    assert _sealed_then_slide(-13.0, 0.0008) == pytest.approx(1.0, abs=0.02)  # foam shear
    slid = _sealed_then_slide(-13.0, 0.004)
    assert slid < 0.5
    assert _sealed_then_slide(0.0, 0.004) == pytest.approx(1.0, abs=0.02)


def test_bad_arm_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="arm_stiffness_npm"):
        SimConfig(arm_stiffness_npm=0.0)
    with pytest.raises(ValueError, match="arm_force_limit_n"):
        SimConfig(arm_force_limit_n=float("nan"))
