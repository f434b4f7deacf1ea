"""The safety envelope, enforced in the controller for every mode and every backend.

Whatever the operator, the assistance or a bug upstream asks for, the commanded end-effector
velocity leaving here is finite, no faster than the speed cap, never carries a grasp frame out of
the workspace box (which keeps everything above the table), and never pushes further down once the
contact force reaches the guard's limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class EnvelopeFlags:
    speed_capped: bool = False
    workspace_clipped: bool = False
    force_guard: bool = False
    nonfinite_input: bool = False


@dataclass(frozen=True)
class SafetyEnvelope:
    """Limits in the base frame; defaults are slow and bounded for a first session."""

    max_speed_mps: float = 0.25
    #: Box every grasp frame must stay in [m]: x, y, z (z_min is the table top).
    x_range_m: tuple[float, float] = (0.20, 0.80)
    y_range_m: tuple[float, float] = (-0.80, 0.55)
    z_range_m: tuple[float, float] = (0.0, 0.60)
    #: Upward contact force [N] at which downward motion stops (pads want ≈ 2-5 N of preload).
    max_down_force_n: float = 12.0
    grip_force_range_n: tuple[float, float] = (0.0, 70.0)
    #: The velocity limit keeps frames this far inside the box's sides and top, so that the arm's
    #: imperfect tracking of the commanded twist (damped IK, orientation hold) never crosses them.
    #: Not at the bottom: that is the table top, which the pads must reach to touch a washer.
    box_margin_m: float = 0.003
    pressure_range_psi: tuple[float, float] = (-13.0, 2.9)

    def limit_velocity(
        self, velocity_mps: FloatArray, grasp_pos_m: FloatArray, force_up_n: float, dt_s: float
    ) -> tuple[FloatArray, EnvelopeFlags]:
        """Clip a commanded end-effector velocity to the envelope.

        Args:
            velocity_mps: shape (3,), base frame.
            grasp_pos_m: shape (G, 3), base frame; every point that must stay in the box.
            force_up_n: the contact force pushing the hand up (external wrench fz).
            dt_s: the control period.
        """
        vx, vy, vz = (float(c) for c in np.asarray(velocity_mps, dtype=np.float64).reshape(3))
        nonfinite = not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz))
        if nonfinite:
            vx = vy = vz = 0.0
        # Scaled norm: squaring a huge component must not overflow to inf.
        biggest = max(abs(vx), abs(vy), abs(vz))
        speed = (
            biggest * math.sqrt((vx / biggest) ** 2 + (vy / biggest) ** 2 + (vz / biggest) ** 2)
            if biggest > 0
            else 0.0
        )
        capped = speed > self.max_speed_mps
        if capped:
            k = self.max_speed_mps / speed
            vx, vy, vz = vx * k, vy * k, vz * k
        # The most restrictive grasp frame decides: none may leave the box in this step. A frame
        # already outside may move back in, never further out.
        hi_pos = grasp_pos_m.max(axis=0).tolist()
        lo_pos = grasp_pos_m.min(axis=0).tolist()
        out = []
        clipped = False
        m = self.box_margin_m
        for v, (lo, hi), p_hi, p_lo, lo_margin in zip(
            (vx, vy, vz),
            (self.x_range_m, self.y_range_m, self.z_range_m),
            hi_pos,
            lo_pos,
            (m, m, 0.0),
            strict=True,
        ):
            upper = max((hi - m - p_hi) / dt_s, 0.0)
            lower = min((lo + lo_margin - p_lo) / dt_s, 0.0)
            if v > upper or v < lower:
                v = min(max(v, lower), upper)
                clipped = True
            out.append(v)
        # An unreadable force counts as too much: without a reading, do not push down.
        pushing = not math.isfinite(force_up_n) or force_up_n >= self.max_down_force_n
        guard = pushing and out[2] < 0.0
        if guard:
            out[2] = 0.0
        return np.array(out), EnvelopeFlags(capped, clipped, guard, nonfinite)

    def clamp_force(self, force_n: float) -> float:
        lo, hi = self.grip_force_range_n
        return min(max(force_n, lo), hi) if math.isfinite(force_n) else lo

    def clamp_pressure(self, pressure_psi: float) -> float:
        lo, hi = self.pressure_range_psi
        # A non-finite request falls back to ambient: neither gripping nor blowing off.
        return min(max(pressure_psi, lo), hi) if math.isfinite(pressure_psi) else 0.0
