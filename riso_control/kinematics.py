"""Franka Panda kinematics: forward kinematics, geometric Jacobian, RISO grasp frames and
damped least-squares velocity IK that respects the joint limits.

Source of every constant: Franka Emika, "Robot and interface specifications" (FCI documentation,
frankaemika.github.io/docs/control_parameters.html): the modified (Craig) Denavit-Hartenberg table,
the flange offset d = 0.107 m, the Franka Hand's TCP 0.1034 m beyond the flange rotated −π/4 about
z, and the joint position and velocity limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from riso_control._jit import entry_point, kernel

FloatArray = npt.NDArray[np.float64]

# Modified DH, one row per frame 1..7 and the flange (8): a_{i-1} [m], d_i [m], alpha_{i-1} [rad].
_DH_A_M = np.array([0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088, 0.0])
_DH_D_M = np.array([0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0, 0.107])
_DH_ALPHA_RAD = np.array([0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2,
                          math.pi / 2, math.pi / 2, 0.0])  # fmt: skip

#: Joint position limits [rad] (FCI "Limits for Panda").
Q_MIN_RAD = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX_RAD = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
#: Joint velocity limits [rad/s].
DQ_MAX_RADPS = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])
#: Franka's "ready" pose: the hand points straight down, 0.3 m in front of the base.
Q_HOME_RAD = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])

#: Flange → Franka Hand TCP (between the fingertips) [m], and its rotation about flange z.
HAND_TCP_OFFSET_M = 0.1034
HAND_YAW_RAD = -math.pi / 4

# The parts of each link transform that do not depend on θ, precomputed once.
_CA = np.cos(_DH_ALPHA_RAD)
_SA = np.sin(_DH_ALPHA_RAD)
_LINK_TEMPLATE = np.zeros((8, 4, 4))
_LINK_TEMPLATE[:, 0, 0] = 1.0  # θ = 0 for the flange (frame 8), which has no joint
_LINK_TEMPLATE[:, 0, 3] = _DH_A_M
_LINK_TEMPLATE[:, 1, 1] = _CA
_LINK_TEMPLATE[:, 1, 2] = -_SA
_LINK_TEMPLATE[:, 1, 3] = -_SA * _DH_D_M
_LINK_TEMPLATE[:, 2, 1] = _SA
_LINK_TEMPLATE[:, 2, 2] = _CA
_LINK_TEMPLATE[:, 2, 3] = _CA * _DH_D_M
_LINK_TEMPLATE[:, 3, 3] = 1.0


@kernel("void(f8[:, :], f8[:, :], f8[:, :])")
def _mat4_into(a: FloatArray, b: FloatArray, out: FloatArray) -> None:  # pragma: no cover
    for i in range(4):
        for j in range(4):
            s = 0.0
            for m in range(4):
                s += a[i, m] * b[m, j]
            out[i, j] = s


@kernel("Tuple((f8[:, :, ::1], f8[:, ::1]))(f8[:], f8[:, :, ::1], f8[:, ::1])")
def _chain(
    q: FloatArray, template: FloatArray, flange_to_tcp_: FloatArray
) -> tuple[FloatArray, FloatArray]:  # pragma: no cover
    """Frames 1..7 and the flange in the base frame, shape (8, 4, 4), and the TCP pose (4, 4).

    Link i is T = RotX(α)·TransX(a)·RotZ(θ)·TransZ(d) (modified DH; Craig, Introduction to
    Robotics, Eq. 3.6): only its upper-left 3×2 block depends on θ.
    """
    links = template.copy()
    for i in range(7):
        ct = math.cos(q[i])
        st = math.sin(q[i])
        ca = template[i, 2, 2]
        sa = template[i, 2, 1]
        links[i, 0, 0] = ct
        links[i, 0, 1] = -st
        links[i, 1, 0] = st * ca
        links[i, 1, 1] = ct * ca
        links[i, 2, 0] = st * sa
        links[i, 2, 1] = ct * sa
    out = np.empty((8, 4, 4))
    out[0] = links[0]
    for i in range(1, 8):
        _mat4_into(out[i - 1], links[i], out[i])
    tcp = np.empty((4, 4))
    _mat4_into(out[7], flange_to_tcp_, tcp)
    return out, tcp


def _check_q(q: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (7,):
        raise ValueError(f"q must have 7 joint angles, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("q must be finite")
    return arr


def frames(q: npt.ArrayLike) -> FloatArray:
    """Poses of frames 1..7 and the flange (8) in the base frame, shape (8, 4, 4)."""
    return _frames(_check_q(q))


def _frames(q: FloatArray) -> FloatArray:
    return _chain(q, _LINK_TEMPLATE, _FLANGE_TO_TCP)[0]


def forward_kinematics(q: npt.ArrayLike) -> FloatArray:
    """Pose of the Panda flange (link 8) in the base frame, shape (4, 4)."""
    result: FloatArray = frames(q)[7]
    return result


@kernel("f8[:, ::1](f8[:, :, :], f8[:])")
def _jacobian_from_frames(f: FloatArray, point: FloatArray) -> FloatArray:  # pragma: no cover
    # In modified DH, joint i turns about the z axis of frame i: column i is [z_i × r_i; z_i]
    # with r_i from the joint's origin to the point.
    px, py, pz = point[0], point[1], point[2]
    jac = np.empty((6, 7))
    for i in range(7):
        z0, z1, z2 = f[i, 0, 2], f[i, 1, 2], f[i, 2, 2]
        r0, r1, r2 = px - f[i, 0, 3], py - f[i, 1, 3], pz - f[i, 2, 3]
        jac[0, i] = z1 * r2 - z2 * r1
        jac[1, i] = z2 * r0 - z0 * r2
        jac[2, i] = z0 * r1 - z1 * r0
        jac[3, i] = z0
        jac[4, i] = z1
        jac[5, i] = z2
    return jac


def jacobian(q: npt.ArrayLike) -> FloatArray:
    """Geometric Jacobian of the flange origin, shape (6, 7), rows [v; ω] in the base frame."""
    f = frames(q)
    return _jacobian_from_frames(f, f[7, :3, 3])


def flange_to_tcp() -> FloatArray:
    """Flange → Franka Hand TCP transform, shape (4, 4)."""
    c, s = math.cos(HAND_YAW_RAD), math.sin(HAND_YAW_RAD)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[2, 3] = HAND_TCP_OFFSET_M
    return t


_FLANGE_TO_TCP = flange_to_tcp()


@dataclass(frozen=True)
class PadGeometry:
    """Where the RISO pads sit on the hand (our rig's 3D-printed mounts).

    Each pad is mounted outboard of one finger, face down. Its centre is ``lateral_m`` beyond the
    finger's inner face along the finger-opening axis (TCP y) and ``below_tips_m`` below the
    fingertips, so that a pad can touch a flat washer on the table without the fingers hitting it.
    """

    lateral_m: float = 0.05
    below_tips_m: float = 0.004
    count: int = 2


def tcp_pose(q: npt.ArrayLike) -> FloatArray:
    """Pose of the Franka Hand TCP in the base frame, shape (4, 4)."""
    return _chain(_check_q(q), _LINK_TEMPLATE, _FLANGE_TO_TCP)[1]


def grasp_frame_positions(
    tcp: FloatArray, width_m: float, pads: PadGeometry = PadGeometry()
) -> FloatArray:
    """Positions of the grasp frames [rigid, soft_1, …, soft_n], shape (1 + n, 3), base frame.

    The rigid frame is the TCP; pad k sits beside finger k (+y for soft_1, −y for soft_2) and so
    moves outward as the fingers open.
    """
    return _grasp_frames(tcp, float(width_m), pads.lateral_m, pads.below_tips_m, pads.count)


@kernel("f8[:, ::1](f8[:, :], f8, f8, f8, i8)")
def _grasp_frames(
    tcp: FloatArray, width_m: float, lateral_m: float, below_m: float, count: int
) -> FloatArray:  # pragma: no cover
    out = np.empty((1 + count, 3))
    half_span_m = 0.5 * width_m + lateral_m
    for j in range(3):
        origin = tcp[j, 3]
        out[0, j] = origin
        # z of the TCP points out of the hand, toward the table when the hand looks down; y
        # is the fingers' opening axis.
        below = origin + below_m * tcp[j, 2]
        lateral = half_span_m * tcp[j, 1]
        for k in range(count):
            out[1 + k, j] = below + lateral if k % 2 == 0 else below - lateral
    return out


@kernel(
    "Tuple((f8[:, ::1], f8[:, ::1], f8[:, ::1]))(f8[:], f8[:, :, ::1], f8[:, ::1], f8, f8, f8, i8)"
)
def _pose_jacobian_grasps(
    q: FloatArray,
    template: FloatArray,
    flange_to_tcp_: FloatArray,
    width_m: float,
    lateral_m: float,
    below_m: float,
    count: int,
) -> tuple[FloatArray, FloatArray, FloatArray]:  # pragma: no cover
    f, tcp = _chain(q, template, flange_to_tcp_)
    jac = _jacobian_from_frames(f, tcp[:3, 3])
    return tcp, jac, _grasp_frames(tcp, width_m, lateral_m, below_m, count)


# Without the dispatcher's typing, for the simulator's own joint array (see entry_point).
_pose_jacobian_grasps_entry = entry_point(_pose_jacobian_grasps)


@kernel("f8[::1](f8[:, :], f8[:, :])")
def rotation_error(r_now: FloatArray, r_goal: FloatArray) -> FloatArray:  # pragma: no cover
    """Small-angle orientation error [rad] about base axes that turns ``r_now`` toward ``r_goal``.

    e = ½ Σ_i r_now[:, i] × r_goal[:, i], written out component by component. Both (3, 3).
    """
    e = np.zeros(3)
    for i in range(3):
        a0, a1, a2 = r_now[0, i], r_now[1, i], r_now[2, i]
        b0, b1, b2 = r_goal[0, i], r_goal[1, i], r_goal[2, i]
        e[0] += a1 * b2 - a2 * b1
        e[1] += a2 * b0 - a0 * b2
        e[2] += a0 * b1 - a1 * b0
    for j in range(3):
        e[j] *= 0.5
    return e


@dataclass(frozen=True)
class IKConfig:
    """Damped least-squares settings.

    ``damping`` is λ in dq = W Jᵀ (J W Jᵀ + λ² I)⁻¹ v; ``limit_margin_rad`` is how close to a joint
    limit a joint starts to be weighted down; ``velocity_scale`` bounds the joint speeds to a
    fraction of Franka's limits (a slow, safe default, as Franka's own examples do).
    """

    damping: float = 0.01
    limit_margin_rad: float = 0.2
    velocity_scale: float = 0.5
    posture_gain: float = 0.2


def tcp_jacobian(q: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The TCP pose (4, 4) and the Jacobian (6, 7) of the TCP origin, base frame."""
    f, tcp = tcp_frames(np.asarray(q, dtype=np.float64))
    return tcp, tcp_jacobian_from_frames(f, tcp)


def tcp_frames(q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The link frames (8, 4, 4) and the TCP pose (4, 4) for a (7,) float64 array the caller
    vouches for; keep the frames to get the Jacobian later without redoing the chain."""
    return _chain(q, _LINK_TEMPLATE, _FLANGE_TO_TCP)


def tcp_pose_jacobian_grasps(
    q: FloatArray, width_m: float, pads: PadGeometry = PadGeometry()
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The TCP pose (4, 4), its Jacobian (6, 7) and the grasp frames' positions (1 + n, 3) for a
    (7,) float64 array the caller vouches for: :func:`tcp_frames`,
    :func:`tcp_jacobian_from_frames` and :func:`grasp_frame_positions` in one compiled call (the
    simulator's hot path, on its own joint array), with the same arithmetic. Nothing checks
    ``q``, not even its type (the kernel's entry point): another dtype or length gives wrong
    numbers."""
    return _pose_jacobian_grasps_entry(
        q, _LINK_TEMPLATE, _FLANGE_TO_TCP, float(width_m), pads.lateral_m, pads.below_tips_m,
        pads.count,
    )  # fmt: skip


def tcp_jacobian_from_frames(frames_: FloatArray, tcp: FloatArray) -> FloatArray:
    """The TCP Jacobian (6, 7) from the frames and pose :func:`tcp_frames` returned."""
    return _jacobian_from_frames(frames_, tcp[:3, 3])


def dls_ik(
    q: FloatArray,
    jac: FloatArray,
    twist: FloatArray,
    dt_s: float,
    config: IKConfig = IKConfig(),
) -> FloatArray:
    """Joint velocities [rad/s] that realise a Cartesian twist [v; ω] within the joint limits.

    Joints near a position limit are weighted down so that the others take over; the result is
    clamped so that one step of ``dt_s`` never crosses a limit, and scaled uniformly (keeping its
    direction) so that no joint exceeds its velocity limit.

    Args:
        q: shape (7,), joint angles [rad].
        jac: shape (6, 7), the Jacobian of the point the twist refers to.
        twist: shape (6,), [v (m/s); ω (rad/s)], base frame.
        dt_s: control period [s].

    Raises:
        numpy.linalg.LinAlgError: when J W Jᵀ + λ² I is singular (possible only with zero damping).
    """
    dq, solved = _dls_ik(
        q,
        jac,
        twist,
        float(dt_s),
        config.damping,
        config.limit_margin_rad,
        config.velocity_scale,
        config.posture_gain,
    )
    if not solved:
        raise np.linalg.LinAlgError("damped least squares: J W Jᵀ + λ² I is singular")
    return dq


@kernel("Tuple((f8[::1], b1))(f8[:, ::1], f8[::1])")
def _solve_spd(a: FloatArray, b: FloatArray) -> tuple[FloatArray, bool]:  # pragma: no cover
    """x with a·x = b for a symmetric positive definite a (Cholesky, a = L·Lᵀ), and whether a
    was positive definite; a and b are overwritten.

    J W Jᵀ + λ² I is positive definite for any λ > 0, so that Cholesky needs no pivoting; a
    pivot ≤ 0 (or NaN) means the system is singular, or not finite, and is reported as such.
    """
    n = b.shape[0]
    for j in range(n):
        d = a[j, j]
        for k in range(j):
            d -= a[j, k] * a[j, k]
        if not d > 0.0:
            return b, False
        d = math.sqrt(d)
        a[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / d
    for i in range(n):  # L y = b
        s = b[i]
        for k in range(i):
            s -= a[i, k] * b[k]
        b[i] = s / a[i, i]
    for i in range(n - 1, -1, -1):  # Lᵀ x = y
        s = b[i]
        for k in range(i + 1, n):
            s -= a[k, i] * b[k]
        b[i] = s / a[i, i]
    return b, True


def damped_pseudoinverse_step(jac: FloatArray, task: FloatArray, damping_sq: float) -> FloatArray:
    """dq = Jᵀ (J Jᵀ + λ² I)⁻¹ · task: the least-norm joint step [rad] toward a small Cartesian
    step ``task`` (shape (6,), [m; rad]), for a Jacobian ``jac`` of shape (6, 7).

    Computed in a compiled loop rather than with ``@`` and ``np.linalg.solve``: those call BLAS
    and LAPACK, whose kernels are chosen by CPU and round differently, so the simulator (which
    uses this for its contact settling) would not give the same run on another machine.

    Raises:
        numpy.linalg.LinAlgError: when J Jᵀ + λ² I is not positive definite (λ² ≤ 0 and a rank-
            deficient J, or values that are not finite).
    """
    dq, solved = _damped_pseudoinverse_step(
        np.ascontiguousarray(jac, dtype=np.float64),
        np.array(task, dtype=np.float64).reshape(6),
        float(damping_sq),
    )
    if not solved:
        raise np.linalg.LinAlgError("damped pseudoinverse: J Jᵀ + λ² I is not positive definite")
    return dq


@kernel("Tuple((f8[::1], b1))(f8[:, ::1], f8[::1], f8)")
def _damped_pseudoinverse_step(
    jac: FloatArray, task: FloatArray, damping_sq: float
) -> tuple[FloatArray, bool]:  # pragma: no cover
    m, n = jac.shape
    a = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            s = 0.0
            for k in range(n):
                s += jac[i, k] * jac[j, k]
            a[i, j] = s + damping_sq if i == j else s
    x, solved = _solve_spd(a, task)
    dq = np.zeros(n)
    for k in range(n):
        s = 0.0
        for i in range(m):
            s += jac[i, k] * x[i]
        dq[k] = s
    return dq, solved


@kernel("Tuple((f8[::1], b1))(f8[:], f8[:, :], f8[:], f8, f8, f8, f8, f8)")
def _dls_ik(
    q: FloatArray,
    jac: FloatArray,
    twist: FloatArray,
    dt_s: float,
    damping: float,
    margin_rad: float,
    velocity_scale: float,
    posture_gain: float,
) -> tuple[FloatArray, bool]:  # pragma: no cover
    n = 7
    weights = np.empty(n)
    dq0 = np.empty(n)
    for i in range(n):
        # Joints within the margin of a limit are weighted down (never below 5 %).
        room = min(q[i] - Q_MIN_RAD[i], Q_MAX_RAD[i] - q[i])
        weights[i] = min(max(room / margin_rad, 0.05), 1.0)
        # Null-space drift toward the home posture keeps the elbow away from the limits,
        # bounded so that far from home it stays gentle (it only ever moves the elbow).
        drift = min(max(posture_gain * (Q_HOME_RAD[i] - q[i]), -0.2), 0.2)
        dq0[i] = weights[i] * drift
    # dq = dq0 + W Jᵀ (J W Jᵀ + λ² I)⁻¹ (v − J dq0): one linear solve, no explicit inverse.
    a = np.empty((6, 6))
    b = np.empty(6)
    for r in range(6):
        s = 0.0
        for c in range(n):
            s += jac[r, c] * dq0[c]
        b[r] = twist[r] - s
        for c in range(6):
            s = 0.0
            for m in range(n):
                s += jac[r, m] * weights[m] * jac[c, m]
            a[r, c] = s
        a[r, r] += damping * damping
    x, solved = _solve_spd(a, b)
    dq = np.empty(n)
    scale = 0.0
    for i in range(n):
        s = 0.0
        for r in range(6):
            s += jac[r, i] * x[r]
        dq[i] = dq0[i] + weights[i] * s
        scale = max(scale, abs(dq[i]) / (DQ_MAX_RADPS[i] * velocity_scale))
    for i in range(n):
        if scale > 1.0:
            dq[i] /= scale  # keeps the direction
        # Never step past a position limit.
        dq[i] = min(max(dq[i], (Q_MIN_RAD[i] - q[i]) / dt_s), (Q_MAX_RAD[i] - q[i]) / dt_s)
    return dq, solved


def dls_ik_toward(
    q: FloatArray,
    jac: FloatArray,
    tcp: FloatArray,
    goal_rot: FloatArray,
    v_mps: tuple[float, float, float],
    orientation_gain_per_s: float,
    dt_s: float,
    config: IKConfig = IKConfig(),
) -> FloatArray:
    """:func:`dls_ik` for the twist [v; k·e]: the linear velocity ``v_mps`` and the
    :func:`rotation_error` ``e`` of the TCP pose ``tcp`` (4, 4) toward ``goal_rot`` (3, 3),
    times the gain ``k``; the same arithmetic in one compiled call (the controller's hot path).

    Raises:
        numpy.linalg.LinAlgError: as :func:`dls_ik`.
    """
    vx, vy, vz = v_mps
    dq, solved = _dls_ik_toward(
        q,
        jac,
        tcp,
        goal_rot,
        vx,
        vy,
        vz,
        orientation_gain_per_s,
        dt_s,
        config.damping,
        config.limit_margin_rad,
        config.velocity_scale,
        config.posture_gain,
    )
    if not solved:
        raise np.linalg.LinAlgError("damped least squares: J W Jᵀ + λ² I is singular")
    return dq


@kernel(
    "Tuple((f8[::1], b1))(f8[:], f8[:, :], f8[:, :], f8[:, :], f8, f8, f8, f8, f8, f8, f8, f8, f8)"
)
def _dls_ik_toward(
    q: FloatArray,
    jac: FloatArray,
    tcp: FloatArray,
    goal_rot: FloatArray,
    vx: float,
    vy: float,
    vz: float,
    gain: float,
    dt_s: float,
    damping: float,
    margin_rad: float,
    velocity_scale: float,
    posture_gain: float,
) -> tuple[FloatArray, bool]:  # pragma: no cover
    e = rotation_error(tcp[:3, :3], goal_rot)
    twist = np.empty(6)
    twist[0], twist[1], twist[2] = vx, vy, vz
    for j in range(3):
        twist[3 + j] = gain * e[j]
    return _dls_ik(q, jac, twist, dt_s, damping, margin_rad, velocity_scale, posture_gain)


def _solve(a: FloatArray, b: FloatArray) -> FloatArray:
    """x with a·x = b for a (6, 6) symmetric positive definite a and a (6,) b, as the IK solves it.

    Raises:
        numpy.linalg.LinAlgError: when a is singular (or not positive definite).
    """
    x, solved = _solve_spd(np.array(a, dtype=np.float64), np.array(b, dtype=np.float64))
    if not solved:
        raise np.linalg.LinAlgError("the system is singular or not positive definite")
    return x
