"""RISO gripper physics: the switchable adhesive pads and the rigid Franka Hand fingers.

The pad model follows the scaling law for soft adhesives (Bartlett et al., "Looking beyond
fibrillar features to scale gecko-like adhesion", Adv. Mater. 24, 2012), which the RISO paper
states as Eq. 1-2:

    F_c ∝ √G_c · √(A / C)          (Eq. 1)
    F_c ∝ √(G_c R² / C(P))         (Eq. 2)

with G_c the interface's fracture energy, A the contact area (∝ R² for a contact of size R) and
C the compliance in the loading direction. The pads are active membrane-foundation adhesives
(AMFA; Swift et al., 2020): a membrane over a foam foundation whose compliance is tuned by the
pressure P behind it. Pulling a vacuum (P < 0) draws the membrane onto the foam, stiffening the
contact (C falls, F_c rises); inflating it (P > 0) bulges the membrane so it peels from the object.

Calibration (``PadParams``): the scaling law fixes only ratios, so one reference force is needed.
Every number below that is not a geometric fact of the pad (75 mm square, 30 mm radius active
disk, 6 mm thick, −13 to +2.9 psi, ~0.1 s switching — the RISO paper) is our assumption, chosen
to be physically plausible, and is meant to be replaced by a lab's pull-off measurements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from riso_control import _native
from riso_control.catalog import ObjectSpec

FloatArray = npt.NDArray[np.float64]
G_MPS2 = 9.81

#: Relative fracture energy G_c / G_c(smooth plastic) per surface class. Rough and granular
#: surfaces seal on a fraction of their area and so have a lower effective G_c (Bartlett 2012
#: discusses the loss of adhesion with roughness); these ratios are our assumptions.
SURFACE_GC_RATIO: dict[str, float] = {
    "smooth_plastic": 1.0,
    "metal": 0.9,
    "food_coated": 0.6,
    "textured_plastic": 0.45,
    "wood": 0.5,
    "granular": 0.4,
}

#: Coulomb friction of the Franka Hand's fingertips on each surface class (our assumptions,
#: typical of rubber-like fingertip pads).
SURFACE_FRICTION: dict[str, float] = {
    "smooth_plastic": 0.5,
    "metal": 0.4,
    "food_coated": 0.4,
    "textured_plastic": 0.7,
    "wood": 0.6,
    "granular": 0.3,
}


@dataclass(frozen=True)
class PadParams:
    """One switchable adhesive pad."""

    #: Active disk radius and the square mount's side (RISO paper).
    active_radius_m: float = 0.030
    side_m: float = 0.075
    thickness_m: float = 0.006
    #: Pressure range [psi] and first-order time constant (≈0.1 s to 95 % → τ ≈ 0.033 s).
    pressure_min_psi: float = -13.0
    pressure_max_psi: float = 2.9
    tau_s: float = 0.033
    #: Assumed pull-off force of a fully sealed active disk on smooth plastic at −13 psi.
    reference_force_n: float = 4.0
    #: Compliance ratio C(0 psi) / C(−13 psi): the vacuum stiffens the contact 16-fold, so by
    #: Eq. 2 the capacity at −13 psi is 4× that at ambient pressure (our assumption).
    compliance_ratio_ambient: float = 16.0
    #: Above this pressure the inflated membrane has peeled completely (release).
    release_pressure_psi: float = 0.5
    #: Foam stiffness: preload force per metre of compression, and the preload at which the
    #: membrane has conformed to the whole reachable area (our assumptions).
    stiffness_npm: float = 1500.0
    full_seal_preload_n: float = 2.5
    #: A pad grips when its pressure is below this [psi].
    grip_threshold_psi: float = -1.0
    #: How far the membrane's face draws back toward the foam at full vacuum [m], linear in the
    #: pressure below ambient. Under a hand that holds its position this unloads the contact as
    #: the pad deflates (ours: a membrane standing 1-2 mm proud of its foam at ambient).
    membrane_retract_m: float = 0.0015
    #: Time constant [s] with which the membrane conforms to (or lets go of) a surface at
    #: ambient pressure; under vacuum it conforms slower in proportion to its compliance and
    #: what it holds is locked (ours: a soft membrane settles within a few tenths of a second).
    conform_tau_s: float = 0.1
    #: Horizontal slide [m] a locked seal takes in the foam's shear before its edge starts to
    #: peel, and the further slide over which the whole seal would peel (ours: about 1/6 of the
    #: 6 mm foam's thickness in elastic shear; a peel front crossing a few mm of the seal).
    seal_slip_tolerance_m: float = 0.001
    seal_slip_break_m: float = 0.004


@dataclass(frozen=True)
class HandParams:
    """The Franka Hand (Franka Emika datasheet: 80 mm stroke, 70 N continuous force)."""

    max_width_m: float = 0.080
    max_force_n: float = 70.0
    #: Closing speed of the two fingers together [m/s] (datasheet: up to 0.05 m/s per finger).
    speed_mps: float = 0.1
    #: Fingertip pad width, across the finger axis [m].
    finger_width_m: float = 0.018
    finger_length_m: float = 0.05


def compliance_factor(pressure_psi: float, pad: PadParams = PadParams()) -> float:
    """C(P) / C(−13 psi): 1 at full vacuum, growing log-linearly to the ambient ratio at 0 psi."""
    p = min(max(pressure_psi, pad.pressure_min_psi), 0.0)
    frac = (p - pad.pressure_min_psi) / (0.0 - pad.pressure_min_psi)
    return math.exp(math.log(pad.compliance_ratio_ambient) * frac)


def release_factor(pressure_psi: float, pad: PadParams = PadParams()) -> float:
    """Share of the seal still attached as the membrane inflates: 1 at P ≤ 0, 0 at release."""
    if pressure_psi <= 0.0:
        return 1.0
    return max(0.0, 1.0 - pressure_psi / pad.release_pressure_psi)


def force_capacity_n(
    contact_area_m2: float, pressure_psi: float, surface: str, pad: PadParams = PadParams()
) -> float:
    """Eq. 1-2: F_c = F_ref · √(G_c/G_ref) · √(A/A_ref) · √(C_ref/C(P)), times the release factor.

    A_ref is the whole active disk; C_ref the compliance at −13 psi; G_ref smooth plastic.
    """
    if contact_area_m2 <= 0.0:
        return 0.0
    a_ref = math.pi * pad.active_radius_m**2
    gc = SURFACE_GC_RATIO[surface]
    scale = math.sqrt(gc * contact_area_m2 / a_ref / compliance_factor(pressure_psi, pad))
    return pad.reference_force_n * scale * release_factor(pressure_psi, pad)


def pressure_step(
    pressure_psi: float, setpoint_psi: float, dt_s: float, pad: PadParams = PadParams()
) -> float:
    """First-order response of the pad pressure to the regulator's setpoint (exact in time)."""
    target = min(max(setpoint_psi, pad.pressure_min_psi), pad.pressure_max_psi)
    return target + (pressure_psi - target) * math.exp(-dt_s / pad.tau_s)


def _disk_samples(n_rings: int = 12) -> FloatArray:
    """Equal-area sample points over the unit disk, shape (K, 2).

    The centre plus rings at radius k/n with 6k points each: ring k stands for an annulus whose
    area grows as k, so every point carries the same share of the disk.
    """
    pts = [np.zeros((1, 2))]
    for ring in range(1, n_rings + 1):
        r = ring / n_rings
        count = 6 * ring
        ang = np.linspace(0.0, 2 * math.pi, count, endpoint=False) + 0.5 * ring
        pts.append(np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1))
    return np.concatenate(pts)


_UNIT_DISK = _disk_samples()


def footprint_contains(
    spec: ObjectSpec, xy_rel_m: FloatArray, yaw_rad: float, *, pile_radius_m: float | None = None
) -> npt.NDArray[np.bool_]:
    """Which points lie on the object's footprint.

    Args:
        xy_rel_m: shape (K, 2), relative to the object's centre, base frame.
    """
    if spec.shape == "box":
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        local_x = c * xy_rel_m[:, 0] + s * xy_rel_m[:, 1]
        local_y = -s * xy_rel_m[:, 0] + c * xy_rel_m[:, 1]
        inside: npt.NDArray[np.bool_] = (np.abs(local_x) <= 0.5 * spec.size_x_m) & (
            np.abs(local_y) <= 0.5 * spec.size_y_m
        )
        return inside
    r2 = np.sum(xy_rel_m**2, axis=1)
    outer = 0.5 * spec.diameter_m if pile_radius_m is None else pile_radius_m
    result: npt.NDArray[np.bool_] = r2 <= outer**2
    if spec.shape == "ring":
        result &= r2 >= (0.5 * spec.inner_diameter_m) ** 2
    return result


def pad_overlap_area_m2(
    spec: ObjectSpec,
    offset_m: FloatArray,
    yaw_rad: float,
    pad: PadParams = PadParams(),
    *,
    pile_radius_m: float | None = None,
) -> float:
    """Area [m²] where the pad's active disk covers the object's footprint.

    Args:
        offset_m: shape (2,), pad centre minus object centre in the table plane (base frame):
            the alignment error.
    """
    pts = _UNIT_DISK * pad.active_radius_m + offset_m[np.newaxis, :2]
    share = float(np.mean(footprint_contains(spec, pts, yaw_rad, pile_radius_m=pile_radius_m)))
    return share * math.pi * pad.active_radius_m**2


def pad_contact_geometry(
    spec: ObjectSpec,
    offset_m: FloatArray,
    yaw_rad: float,
    pad: PadParams = PadParams(),
    *,
    pile_radius_m: float | None = None,
) -> tuple[float, float]:
    """The overlap area [m²] and how far its centroid lies from the object's centre [m].

    One pass over the disk samples gives both (the simulator needs them together).

    Args:
        offset_m: shape (2,), pad centre minus object centre in the table plane (base frame).
    """
    pts = _UNIT_DISK * pad.active_radius_m + offset_m[np.newaxis, :2]
    inside = footprint_contains(spec, pts, yaw_rad, pile_radius_m=pile_radius_m)
    count = int(np.count_nonzero(inside))
    if count == 0:
        return 0.0, 0.0
    area = count / len(pts) * math.pi * pad.active_radius_m**2
    centroid = pts[inside].mean(axis=0)
    return area, float(math.hypot(centroid[0], centroid[1]))


def sealed_area_m2(overlap_m2: float, preload_n: float, spec: ObjectSpec, pad: PadParams) -> float:
    """Area that seals once settled: the flat share of the overlap, growing with the preload."""
    return overlap_m2 * spec.top_flat_fraction * engagement_target(preload_n, pad)


def engagement_target(preload_n: float, pad: PadParams = PadParams()) -> float:
    """The share of the reachable area [0, 1] a membrane settles onto under this preload [N]."""
    return min(1.0, max(0.0, preload_n / pad.full_seal_preload_n))


def membrane_retraction_m(pressure_psi: float, pad: PadParams = PadParams()) -> float:
    """How far [m] the membrane's face has drawn back toward the foam (0 at or above ambient)."""
    p = min(max(pressure_psi, pad.pressure_min_psi), 0.0)
    return pad.membrane_retract_m * p / pad.pressure_min_psi


def lock_share(pressure_psi: float, pad: PadParams = PadParams()) -> float:
    """How locked [0, 1] the membrane's shape is: 0 at ambient (free to conform and to let go),
    1 at full vacuum (stiffened onto the foam: it neither conforms further nor peels back).

    Follows the compliance C(P) of Eq. 2: the share of the ambient compliance that is gone.
    """
    softest = compliance_factor(0.0, pad)
    softness = compliance_factor(pressure_psi, pad) / softest
    return (1.0 - softness) / (1.0 - 1.0 / softest)


def engagement_step(
    engagement: float, target: float, pressure_psi: float, dt_s: float, pad: PadParams = PadParams()
) -> float:
    """Advance the membrane's engagement toward its target over ``dt_s`` (exact for a constant
    target and pressure).

    Conforming (rising) runs at a rate proportional to the membrane's compliance C(P), so a pad
    already under vacuum conforms 16× slower; letting go (falling, when the preload drops) runs
    only on the unlocked share, so a seal made at ambient and then deflated with the preload
    kept is kept, while one whose preload drops during deflation loses what was not yet locked.
    """
    if target >= engagement:
        # C(P) / C(ambient): 1 at ambient, 1/16 at full vacuum.
        rate = compliance_factor(pressure_psi, pad) / compliance_factor(0.0, pad)
    else:
        rate = 1.0 - lock_share(pressure_psi, pad)
    k = 1.0 - math.exp(-dt_s * rate / pad.conform_tau_s)
    return engagement + (target - engagement) * k


def slip_peel(
    engagement: float, slide_m: float, pressure_psi: float, pad: PadParams = PadParams()
) -> float:
    """The engagement left after a locked seal slides ``slide_m`` beyond its elastic tolerance.

    Args:
        slide_m: horizontal slide [m] beyond ``seal_slip_tolerance_m`` in this step (≥ 0).
    """
    if slide_m <= 0.0:
        return engagement
    peeled = lock_share(pressure_psi, pad) * slide_m / pad.seal_slip_break_m
    return engagement * max(0.0, 1.0 - peeled)


def peel_load_factor(load_offset_m: float, contact_radius_m: float) -> float:
    """Extra load from the moment of a weight hung off-centre from the contact (peeling).

    A load at distance e from the centre of a contact of radius r concentrates the stress at the
    contact's edge; linear-elastic edge loading gives roughly 1 + 2e/r.
    """
    if contact_radius_m <= 0.0:
        return math.inf
    return 1.0 + 2.0 * load_offset_m / contact_radius_m


def soft_grasp_holds(capacity_n: float, mass_kg: float, accel_up_mps2: float, peel: float) -> bool:
    """A soft grasp holds while F_c ≥ the load (weight, inertia and peeling moment)."""
    load_n = mass_kg * (G_MPS2 + max(0.0, accel_up_mps2)) * peel
    return capacity_n >= load_n


def rigid_grasp_holds(
    grip_force_n: float, mass_kg: float, friction: float, accel_up_mps2: float = 0.0
) -> bool:
    """Two fingers hold by friction: 2·μ·f ≥ m·(g + a)."""
    return 2.0 * friction * grip_force_n >= mass_kg * (G_MPS2 + max(0.0, accel_up_mps2))


def pile_items_lifted(
    spec: ObjectSpec,
    remaining: int,
    pile_radius_m: float,
    sealed_m2: float,
    pressure_psi: float,
    pad: PadParams = PadParams(),
) -> int:
    """How many pieces of a pile a pad carries away.

    The pieces under the seal are those whose top faces it covers (random close packing covers
    about 60 % of a plane with pieces); each is held if the share of capacity its own top face
    gets (Eq. 1 with that face's sealed area) carries its weight.
    """
    if remaining <= 0 or sealed_m2 <= 0.0:
        return 0
    item_area = math.pi * (0.5 * spec.item_diameter_m) ** 2
    pile_area = math.pi * pile_radius_m**2
    # Fewer pieces cover less of the heap's disk; the seal meets pieces only where they lie.
    packing = min(0.6, remaining * item_area / pile_area)
    covered = sealed_m2 * packing
    n_contact = int(covered / item_area)
    if n_contact == 0:
        return 0
    per_item_area = covered / n_contact
    per_item_capacity = force_capacity_n(per_item_area, pressure_psi, spec.surface, pad)
    if per_item_capacity < spec.item_mass_kg * G_MPS2:
        return 0
    return min(remaining, n_contact)


# Compiled (riso_control/_native.py), these need their own pickling.
_native.pickle_by_fields(PadParams, HandParams)
