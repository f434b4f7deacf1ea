"""RISO gripper physics (pad adhesion Eq. 1-2, finger friction), unit by unit and end to end in the
simulator: the grasps the study's operators make succeed or fail for the physical reasons."""

from __future__ import annotations

import itertools
import math

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from riso_control import physics
from riso_control.catalog import ObjectSpec, by_name, load_catalog, parse_catalog
from riso_control.sim import Simulator
from tests.riso_control.simdrive import Driver, object_state, single_object_sim

FloatArray = npt.NDArray[np.float64]
FAST = settings(max_examples=60, deadline=None)
PAD = physics.PadParams()
DISK_M2 = math.pi * PAD.active_radius_m**2
CATALOG = by_name(load_catalog())


def _spec(**fields: object) -> ObjectSpec:
    entry: dict[str, object] = {
        "name": "Test",
        "grasp": "soft",
        "shape": "box",
        "size_x_m": 0.2,
        "size_y_m": 0.2,
        "height_m": 0.02,
        "mass_kg": 0.05,
        "surface": "smooth_plastic",
        "source": "test",
    }
    entry.update(fields)
    return parse_catalog({"object": [entry]})[0]


# --- Eq. 1-2: the pad's force capacity -------------------------------------------------------


def test_full_disk_at_full_vacuum_gives_the_reference_force() -> None:
    assert physics.force_capacity_n(DISK_M2, -13.0, "smooth_plastic") == pytest.approx(
        PAD.reference_force_n
    )


def test_load_above_capacity_drops_and_below_holds() -> None:
    capacity = physics.force_capacity_n(DISK_M2 / 4, -13.0, "metal")
    limit_kg = capacity / physics.G_MPS2
    assert physics.soft_grasp_holds(capacity, 0.95 * limit_kg, 0.0, 1.0)
    assert not physics.soft_grasp_holds(capacity, 1.05 * limit_kg, 0.0, 1.0)
    # Lifting briskly or loading the seal off-centre (peeling) needs more capacity.
    assert not physics.soft_grasp_holds(capacity, 0.95 * limit_kg, 2.0, 1.0)
    assert not physics.soft_grasp_holds(capacity, 0.95 * limit_kg, 0.0, 1.2)


@FAST
@given(
    st.floats(-13.0, 0.5),
    st.floats(0.01, 5.0),
    st.floats(1e-5, DISK_M2),
    st.sampled_from(sorted(physics.SURFACE_GC_RATIO)),
)
def test_capacity_rises_as_the_pressure_falls(
    p_psi: float, dp_psi: float, area_m2: float, surface: str
) -> None:
    lower = max(p_psi - dp_psi, -13.0)
    assert physics.force_capacity_n(area_m2, lower, surface) >= physics.force_capacity_n(
        area_m2, p_psi, surface
    )


def test_vacuum_grips_harder_than_ambient_and_inflation_releases() -> None:
    at_vacuum = physics.force_capacity_n(DISK_M2, -13.0, "smooth_plastic")
    at_ambient = physics.force_capacity_n(DISK_M2, 0.0, "smooth_plastic")
    assert at_vacuum > 2 * at_ambient > 0.0
    for p in (PAD.release_pressure_psi, 1.0, 2.9, 100.0):
        assert physics.force_capacity_n(DISK_M2, p, "smooth_plastic") == 0.0


@FAST
@given(st.floats(1e-6, DISK_M2), st.floats(1.01, 4.0))
def test_capacity_grows_with_the_sealed_area(area_m2: float, factor: float) -> None:
    small = physics.force_capacity_n(area_m2 / factor, -13.0, "wood")
    large = physics.force_capacity_n(area_m2, -13.0, "wood")
    assert large > small > 0.0


def test_no_contact_no_capacity() -> None:
    assert physics.force_capacity_n(0.0, -13.0, "smooth_plastic") == 0.0


# --- the pressure regulator -----------------------------------------------------------------


def _time_to_fraction(start: float, setpoint: float, fraction: float, dt: float = 0.001) -> float:
    p, t = start, 0.0
    while abs(p - start) < fraction * abs(setpoint - start):
        p = physics.pressure_step(p, setpoint, dt)
        t += dt
        assert t < 5.0
    return t


@pytest.mark.parametrize("start, setpoint", [(0.0, -13.0), (-13.0, 2.9), (2.9, 0.0)])
def test_pressure_reaches_95_percent_of_a_step_within_100_ms(start: float, setpoint: float) -> None:
    assert _time_to_fraction(start, setpoint, 0.95) <= 0.1


def test_pressure_step_does_not_depend_on_the_tick_length() -> None:
    p_fine = 0.0
    for _ in range(100):
        p_fine = physics.pressure_step(p_fine, -13.0, 0.001)
    p_coarse = physics.pressure_step(0.0, -13.0, 0.1)
    assert p_fine == pytest.approx(p_coarse, rel=1e-9)


def test_inflating_releases_a_vacuum_grip_within_200_ms() -> None:
    p, t = -13.0, 0.0
    while physics.force_capacity_n(DISK_M2, p, "smooth_plastic") > 0.0:
        p = physics.pressure_step(p, 2.9, 0.01)
        t += 0.01
        assert t <= 0.2


def test_pressure_setpoint_is_limited_to_the_regulator_range() -> None:
    p = 0.0
    for _ in range(200):
        p = physics.pressure_step(p, -100.0, 0.01)
    assert p == pytest.approx(-13.0, abs=1e-6)
    for _ in range(200):
        p = physics.pressure_step(p, 100.0, 0.01)
    assert p == pytest.approx(2.9, abs=1e-6)


# --- where the pad meets the object ---------------------------------------------------------


def test_centred_large_footprint_covers_the_whole_active_disk() -> None:
    area = physics.pad_overlap_area_m2(_spec(), np.zeros(2), 0.3)
    assert area == pytest.approx(DISK_M2, rel=1e-9)


@pytest.mark.parametrize("offset", [(0.2, 0.0), (0.0, -0.16), (0.13, 0.13)])
def test_far_pad_has_no_overlap(offset: tuple[float, float]) -> None:
    assert physics.pad_overlap_area_m2(_spec(), np.array(offset), 0.0) == 0.0


def test_overlap_shrinks_as_the_pad_slides_off() -> None:
    spec = _spec(size_x_m=0.08, size_y_m=0.08)
    areas = [physics.pad_overlap_area_m2(spec, np.array([x, 0.0]), 0.0) for x in (0, 0.03, 0.05)]
    assert areas[0] > areas[1] > areas[2] > 0.0
    # Half the disk lies over a footprint whose edge passes through the pad's centre.
    half = physics.pad_overlap_area_m2(spec, np.array([0.04, 0.0]), 0.0)
    assert half == pytest.approx(DISK_M2 / 2, rel=0.05)


@pytest.mark.parametrize("side_m", [0.02, 0.03, 0.04])
def test_small_centred_footprint_overlap_is_its_own_area(side_m: float) -> None:
    spec = _spec(size_x_m=side_m, size_y_m=side_m)  # fits inside the 30 mm-radius disk
    area = physics.pad_overlap_area_m2(spec, np.zeros(2), 0.0)
    assert area == pytest.approx(side_m**2, rel=0.1)


def test_sealed_area_grows_with_preload_up_to_the_overlap() -> None:
    spec = _spec(top_flat_fraction=0.5)
    sealed = [physics.sealed_area_m2(DISK_M2, f, spec, PAD) for f in (0.0, 1.0, 2.0, 2.5, 10.0)]
    assert sealed[0] == 0.0
    assert sealed[1] < sealed[2] < sealed[3]
    assert sealed[3] == sealed[4] == pytest.approx(0.5 * DISK_M2)


# --- the rigid fingers ----------------------------------------------------------------------


def test_rigid_grasp_holds_when_two_mu_f_carries_the_weight() -> None:
    syrup = CATALOG["Chocolate Syrup"]
    mu = physics.SURFACE_FRICTION[syrup.surface]
    needed_n = syrup.mass_kg * physics.G_MPS2 / (2 * mu)  # 6.7 N for the 680 g bottle
    assert physics.rigid_grasp_holds(1.02 * needed_n, syrup.mass_kg, mu)
    assert not physics.rigid_grasp_holds(0.98 * needed_n, syrup.mass_kg, mu)
    # Accelerating upward needs more grip.
    assert not physics.rigid_grasp_holds(1.02 * needed_n, syrup.mass_kg, mu, accel_up_mps2=1.0)
    assert physics.rigid_grasp_holds(70.0, syrup.mass_kg, mu, accel_up_mps2=1.0)


# --- piles ----------------------------------------------------------------------------------

PILES = ["Beans", "Metal Nuts", "M&M's", "Plastic Nuts"]


@pytest.mark.parametrize("name", PILES)
def test_pile_items_lifted_grows_with_the_sealed_area(name: str) -> None:
    spec = CATALOG[name]
    counts = [
        physics.pile_items_lifted(spec, spec.item_count, 0.5 * spec.diameter_m, a, -13.0)
        for a in np.linspace(0.0, DISK_M2, 12)
    ]
    assert counts[0] == 0
    assert counts[-1] > 0
    assert all(b >= a for a, b in itertools.pairwise(counts))
    assert max(counts) <= spec.item_count


@pytest.mark.parametrize("name", PILES)
def test_inflated_pad_lifts_nothing_from_a_pile(name: str) -> None:
    spec = CATALOG[name]
    assert physics.pile_items_lifted(spec, spec.item_count, 0.03, DISK_M2, 0.5) == 0
    assert physics.pile_items_lifted(spec, 0, 0.03, DISK_M2, -13.0) == 0


# --- end to end in the simulator ------------------------------------------------------------

WASHER_XY = (0.45, -0.10)


def _pad_pick_washer(offset_x_m: float) -> tuple[Simulator, Driver]:
    """Put soft_1 over the washer (offset along x), press ~2.5 mm, pull a vacuum, lift 10 cm."""
    washer = CATALOG["Washer"]
    sim, drive = single_object_sim(washer, *WASHER_XY)
    x, y = WASHER_XY[0] + offset_x_m, WASHER_XY[1]
    drive.move("soft_1", (x, y, 0.03))
    drive.move("soft_1", (x, y, washer.height_m - 0.0025), speed_mps=0.02)
    # The pad is being pressed onto the washer: the arm feels the foam's push.
    assert sim.state().wrench_ext[2] > 2.0
    drive.pressure_setpoint_psi = -13.0
    drive.wait(0.3)
    assert sim.state().pressure_psi < -12.0
    drive.move("soft_1", (x, y, 0.10), speed_mps=0.05)
    return sim, drive


def test_aligned_pad_lifts_the_washer_and_it_follows_the_pad() -> None:
    sim, drive = _pad_pick_washer(0.0)
    lifted = drive.lifted("Washer")
    assert [(e.grasp, e.items) for e in lifted] == [("soft_1", 1)]
    status, centre = object_state(sim, "Washer")
    assert status == "held"
    pad = sim.grasp_positions[1]
    # The washer hangs from the pad's face: top face at the pad, centre under it.
    np.testing.assert_allclose(centre[:2], pad[:2], atol=2e-3)
    assert centre[2] == pytest.approx(pad[2] - 0.0015, abs=2e-3)
    # Carry it sideways: it comes along.
    drive.move("soft_1", (pad[0] - 0.05, pad[1] + 0.05, pad[2]), speed_mps=0.05)
    status, centre = object_state(sim, "Washer")
    assert status == "held"
    np.testing.assert_allclose(centre[:2], sim.grasp_positions[1][:2], atol=2e-3)
    # Inflating releases it within 0.2 s, and it falls back onto the table.
    drive.pressure_setpoint_psi = 2.9
    drive.wait(0.2)
    assert object_state(sim, "Washer")[0] != "held"
    drive.wait(1.0)
    assert [(e.kind, e.where) for e in drive.events if e.kind == "landed"] == [("landed", "table")]
    assert object_state(sim, "Washer")[0] == "dropped"


def test_badly_misaligned_pad_does_not_lift_the_washer() -> None:
    sim, drive = _pad_pick_washer(0.040)
    assert drive.lifted("Washer") == []
    status, centre = object_state(sim, "Washer")
    assert status == "table"
    assert centre[2] == pytest.approx(0.0015, abs=1e-6)


def _cylinder(diameter_m: float, mass_kg: float = 0.3) -> ObjectSpec:
    return _spec(
        name=f"Cylinder {diameter_m * 1000:.0f} mm",
        grasp="rigid",
        shape="cylinder",
        diameter_m=diameter_m,
        height_m=0.10,
        mass_kg=mass_kg,
    )


def _finger_pick(spec: ObjectSpec, grip_force_n: float) -> tuple[Simulator, Driver]:
    sim, drive = single_object_sim(spec, 0.5, 0.0)
    drive.move("rigid", (0.5, 0.0, 0.15))
    drive.move("rigid", (0.5, 0.0, 0.06), speed_mps=0.05)
    drive.grip_force_n = grip_force_n
    drive.finger = "close"
    drive.wait(0.6)
    drive.finger = "hold"
    drive.move("rigid", (0.5, 0.0, 0.20), speed_mps=0.05)
    return sim, drive


def test_fingers_pinch_and_lift_a_50_mm_cylinder() -> None:
    spec = _cylinder(0.050)
    sim, drive = _finger_pick(spec, 40.0)
    assert [e.grasp for e in drive.lifted(spec.name)] == ["rigid"]
    assert sim.state().grasped
    assert sim.width_m == pytest.approx(0.050)
    status, centre = object_state(sim, spec.name)
    assert status == "held"
    np.testing.assert_allclose(centre[:2], sim.tcp[:2, 3], atol=2e-3)
    assert centre[2] > 0.15


def test_fingers_cannot_pinch_a_90_mm_cylinder() -> None:
    spec = _cylinder(0.090)
    sim, drive = single_object_sim(spec, 0.5, 0.0)
    drive.move("rigid", (0.5, 0.0, 0.15))
    # Wider than the open fingers: they land on its top, and the arm presses no further.
    with pytest.raises(AssertionError, match="could not bring"):
        drive.move("rigid", (0.5, 0.0, 0.06), speed_mps=0.05, max_s=3.0)
    assert sim.tcp[2, 3] == pytest.approx(spec.height_m, abs=0.004)
    assert 0.0 < sim.contact_force_n <= sim.config.arm_force_limit_n + 1e-9
    drive.grip_force_n = 40.0
    drive.finger = "close"
    drive.wait(0.6)
    drive.finger = "hold"
    drive.move("rigid", (0.5, 0.0, 0.20), speed_mps=0.05)
    assert drive.lifted(spec.name) == []
    assert not sim.state().grasped
    status, centre = object_state(sim, spec.name)
    assert status == "table"
    assert centre[2] == pytest.approx(0.05)


def test_too_little_grip_force_lets_the_cylinder_stay_on_the_table() -> None:
    spec = _cylinder(0.050, mass_kg=0.6)  # needs 5.9 N of grip on smooth plastic
    sim, drive = _finger_pick(spec, 4.0)
    assert drive.lifted(spec.name) == []
    assert object_state(sim, spec.name)[0] == "table"
