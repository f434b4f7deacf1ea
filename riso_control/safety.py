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

from riso_control import _native
from riso_control._floats import finite
from riso_control.scene import SceneGeometry

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class EnvelopeFlags:
    speed_capped: bool = False
    workspace_clipped: bool = False
    force_guard: bool = False
    nonfinite_input: bool = False


_NO_FLAGS = EnvelopeFlags()

#: The study scene the workspace box comes from (``riso_control.scene``).
_SCENE = SceneGeometry()


@dataclass(frozen=True)
class SafetyEnvelope:
    """Limits in the base frame; defaults are slow and bounded for a first session."""

    max_speed_mps: float = 0.25
    #: Box every grasp frame must stay in [m]: x, y, z (z_min is the table top).
    x_range_m: tuple[float, float] = _SCENE.workspace_x_m
    y_range_m: tuple[float, float] = _SCENE.workspace_y_m
    z_range_m: tuple[float, float] = _SCENE.workspace_z_m
    #: Upward contact force [N] at which downward motion stops: 20 N, the Cartesian force
    #: collision threshold libfranka's examples set, so the arm's own reflex agrees with it; it
    #: sits above the Shared mode's 15 N contact-force setpoint (the authors' code). It was
    #: 12 N before that force controller existed.
    max_down_force_n: float = 20.0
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
        vx, vy, vz = np.asarray(velocity_mps, dtype=np.float64).reshape(3).tolist()
        (vx, vy, vz), flags = self.limit_velocity_xyz(vx, vy, vz, grasp_pos_m, force_up_n, dt_s)
        return np.array((vx, vy, vz)), flags

    def limit_velocity_xyz(
        self,
        vx: float,
        vy: float,
        vz: float,
        grasp_pos_m: FloatArray,
        force_up_n: float,
        dt_s: float,
    ) -> tuple[tuple[float, float, float], EnvelopeFlags]:
        """:meth:`limit_velocity` on the velocity's three components as floats [m/s], for the
        controller's tick (which has them as floats already); returns them as floats."""
        if vx == 0.0 and vy == 0.0 and vz == 0.0:
            # At rest (most ticks of a teleoperated run): zero speed is never capped, the box's
            # bounds always admit it (upper ≥ 0 ≥ lower) and it does not push down, so the
            # checks below would pass the zeros through unchanged (signs included).
            return (vx, vy, vz), _NO_FLAGS
        nonfinite = not (finite(vx) and finite(vy) and finite(vz))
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
        hi_x, hi_y, hi_z, lo_x, lo_y, lo_z = _bounds(grasp_pos_m.tolist())
        m = self.box_margin_m
        (x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi) = self.x_range_m, self.y_range_m, self.z_range_m
        # Per axis, the step that keeps every frame in the box (written out: a loop over tuples
        # of the nine bounds would box each float). The floor in z has no margin.
        vx, clipped_x = _within(vx, (x_lo + m - lo_x) / dt_s, (x_hi - m - hi_x) / dt_s)
        vy, clipped_y = _within(vy, (y_lo + m - lo_y) / dt_s, (y_hi - m - hi_y) / dt_s)
        vz, clipped_z = _within(vz, (z_lo + 0.0 - lo_z) / dt_s, (z_hi - m - hi_z) / dt_s)
        clipped = clipped_x or clipped_y or clipped_z
        # An unreadable force counts as too much: without a reading, do not push down.
        pushing = not finite(force_up_n) or force_up_n >= self.max_down_force_n
        guard = pushing and vz < 0.0
        if guard:
            vz = 0.0
        limited = (vx, vy, vz)
        if not (capped or clipped or guard or nonfinite):
            # The usual case; the flags are immutable, so every such tick can share one.
            return limited, _NO_FLAGS
        return limited, EnvelopeFlags(capped, clipped, guard, nonfinite)

    def clamp_force(self, force_n: float) -> float:
        lo, hi = self.grip_force_range_n
        return min(max(force_n, lo), hi) if finite(force_n) else lo

    def clamp_pressure(self, pressure_psi: float) -> float:
        lo, hi = self.pressure_range_psi
        # A non-finite request falls back to ambient: neither gripping nor blowing off.
        return min(max(pressure_psi, lo), hi) if finite(pressure_psi) else 0.0


def _within(v: float, lower_mps: float, upper_mps: float) -> tuple[float, bool]:
    """``v`` clipped to [min(lower, 0), max(upper, 0)] (zero speed always admitted), and
    whether it was clipped."""
    upper = max(upper_mps, 0.0)
    lower = min(lower_mps, 0.0)
    if v > upper or v < lower:
        return min(max(v, lower), upper), True
    return v, False


def _bounds(points: list[list[float]]) -> tuple[float, float, float, float, float, float]:
    """The largest and smallest x, y and z of the points, as np.maximum/np.minimum.reduce give
    them (a NaN wins), in plain floats: two reductions over a (3, 3) array cost more than the
    rest of the envelope."""
    hi_x, hi_y, hi_z = lo_x, lo_y, lo_z = points[0]
    for x, y, z in points[1:]:
        # `v != v` is NaN: once one is seen it stays, as in numpy.
        hi_x = x if (x > hi_x or x != x) else hi_x
        hi_y = y if (y > hi_y or y != y) else hi_y
        hi_z = z if (z > hi_z or z != z) else hi_z
        lo_x = x if (x < lo_x or x != x) else lo_x
        lo_y = y if (y < lo_y or y != y) else lo_y
        lo_z = z if (z < lo_z or z != z) else lo_z
    return hi_x, hi_y, hi_z, lo_x, lo_y, lo_z


# Compiled (riso_control/_native.py), these need their own pickling.
_native.pickle_by_fields(EnvelopeFlags, SafetyEnvelope)
