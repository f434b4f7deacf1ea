"""Franka Panda kinematics: forward kinematics, geometric Jacobian, RISO grasp frames and
damped least-squares velocity IK that respects the joint limits.

Source of every constant: Franka Emika, "Robot and interface specifications" (FCI documentation,
frankaemika.github.io/docs/control_parameters.html): the modified (Craig) Denavit-Hartenberg table,
the flange offset d = 0.107 m, the Franka Hand's TCP 0.1034 m beyond the flange rotated −π/4 about
z, and the joint position and velocity limits.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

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
_LINK_TEMPLATE[:, 0, 3] = _DH_A_M
_LINK_TEMPLATE[:, 1, 2] = -_SA
_LINK_TEMPLATE[:, 1, 3] = -_SA * _DH_D_M
_LINK_TEMPLATE[:, 2, 2] = _CA
_LINK_TEMPLATE[:, 2, 3] = _CA * _DH_D_M
_LINK_TEMPLATE[:, 3, 3] = 1.0
_CA_SA = np.stack([_CA, _SA], axis=1)
# The flange (frame 8) has no joint: its link transform is the θ = 0 one, filled in here with
# the numbers the general formula gives (signed zeros included), so that only the 7 joints are
# computed per call.
_LINK_TEMPLATE[7, 0, 0] = math.cos(0.0)
_LINK_TEMPLATE[7, 0, 1] = -math.sin(0.0)
_LINK_TEMPLATE[7, 1:3, 0] = 0.0 * _CA_SA[7]
_LINK_TEMPLATE[7, 1:3, 1] = 1.0 * _CA_SA[7]
_CA_SA_JOINTS = _CA_SA[:7]


def _link_transforms(q: FloatArray) -> FloatArray:
    """shape (8, 4, 4): T_{i-1,i} for the 7 joints and the flange, modified DH.

    T = RotX(α)·TransX(a)·RotZ(θ)·TransZ(d) (Craig, Introduction to Robotics, Eq. 3.6); only the
    upper-left 3×2 block depends on θ.
    """
    ct = np.cos(q)
    st = np.sin(q)
    t = _LINK_TEMPLATE.copy()
    t[:7, 0, 0] = ct
    # The exact operations (negation, products) write straight into their blocks: no temporary
    # and no second copy per block.
    np.negative(st, out=t[:7, 0, 1])
    np.multiply(st[:, np.newaxis], _CA_SA_JOINTS, out=t[:7, 1:3, 0])
    np.multiply(ct[:, np.newaxis], _CA_SA_JOINTS, out=t[:7, 1:3, 1])
    return t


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
    links = _link_transforms(q)
    out = np.empty((8, 4, 4))
    out[0] = links[0]
    prev = out[0]
    # np.dot rather than np.matmul (or @) throughout the per-tick kinematics: both hand a 2-D
    # float64 product to the same BLAS routine (gemm, or gemv for a vector), so the numbers are
    # identical, and np.dot's dispatch costs well under half of the matmul ufunc's on these sizes.
    for i in range(1, 8):
        frame = out[i]
        np.dot(prev, links[i], out=frame)
        prev = frame
    return out


def forward_kinematics(q: npt.ArrayLike) -> FloatArray:
    """Pose of the Panda flange (link 8) in the base frame, shape (4, 4)."""
    result: FloatArray = frames(q)[7]
    return result


def _jacobian_from_frames(f: FloatArray, point: FloatArray) -> FloatArray:
    # In modified DH, joint i turns about the z axis of frame i: column i is [z_i × r_i; z_i]
    # with r_i from the joint's origin to the point. Plain floats: on (7, 3) arrays numpy's
    # per-call overhead (np.cross most of all) costs more than the arithmetic, and every
    # operation here is elementwise, so the numbers are the vectorised form's, bit for bit.
    px, py, pz = point.tolist()
    axes = f[:7, :3, 2].tolist()
    vx: list[float] = []
    vy: list[float] = []
    vz: list[float] = []
    for (z0, z1, z2), (o0, o1, o2) in zip(axes, f[:7, :3, 3].tolist(), strict=True):
        r0, r1, r2 = px - o0, py - o1, pz - o2
        vx.append(z1 * r2 - z2 * r1)
        vy.append(z2 * r0 - z0 * r2)
        vz.append(z0 * r1 - z1 * r0)
    jac = np.empty((6, 7))
    jac[:3] = (vx, vy, vz)
    jac[3:] = f[:7, :3, 2].T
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
    result: FloatArray = np.dot(_frames(_check_q(q))[7], _FLANGE_TO_TCP)
    return result


def grasp_frame_positions(
    tcp: FloatArray, width_m: float, pads: PadGeometry = PadGeometry()
) -> FloatArray:
    """Positions of the grasp frames [rigid, soft_1, …, soft_n], shape (1 + n, 3), base frame.

    The rigid frame is the TCP; pad k sits beside finger k (+y for soft_1, −y for soft_2) and so
    moves outward as the fingers open.
    """
    # Plain floats: on 3-vectors numpy's per-call overhead is most of the cost. Every operation
    # is elementwise, so the numbers are the same as the vectorised form's, bit for bit.
    (_, yx, zx, ox), (_, yy, zy, oy), (_, yz, zz, oz) = tcp[:3].tolist()
    half_span_m = 0.5 * width_m + pads.lateral_m
    lx, ly, lz = half_span_m * yx, half_span_m * yy, half_span_m * yz
    # z of the TCP points out of the hand, toward the table when the hand looks down.
    below_m = pads.below_tips_m
    bx, by, bz = ox + below_m * zx, oy + below_m * zy, oz + below_m * zz
    flat = [ox, oy, oz]
    for k in range(pads.count):
        flat += (bx + lx, by + ly, bz + lz) if k % 2 == 0 else (bx - lx, by - ly, bz - lz)
    # One flat array reshaped: numpy builds it from a flat list in about half the time.
    return np.array(flat).reshape(1 + pads.count, 3)


def rotation_error(r_now: FloatArray, r_goal: FloatArray) -> FloatArray:
    """Small-angle orientation error [rad] about base axes that turns ``r_now`` toward ``r_goal``.

    e = ½ Σ_i r_now[:, i] × r_goal[:, i], written out component by component.
    """
    # Row by row, each row pair one BLAS dot product (ndarray.dot is np.dot, with less
    # dispatch), then plain float arithmetic: the same operations as filling an array and
    # halving it.
    a0, a1, a2 = r_now
    b0, b1, b2 = r_goal
    return np.array(
        (
            (a1.dot(b2) - a2.dot(b1)) * 0.5,
            (a2.dot(b0) - a0.dot(b2)) * 0.5,
            (a0.dot(b1) - a1.dot(b0)) * 0.5,
        )
    )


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
    f = _frames(q)
    tcp: FloatArray = np.dot(f[7], _FLANGE_TO_TCP)
    return f, tcp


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
    """
    margin = config.limit_margin_rad
    # How far each joint may move either way [rad]; the limit on the step below reuses them.
    to_min = Q_MIN_RAD - q
    to_max = Q_MAX_RAD - q
    room = np.minimum(q - Q_MIN_RAD, to_max)
    weights = np.minimum(np.maximum(room / margin, 0.05), 1.0)
    # Null-space drift toward the home posture keeps the elbow away from the limits:
    # dq = dq0 + W Jᵀ (J W Jᵀ + λ² I)⁻¹ (v − J dq0), one linear solve and no explicit inverse.
    # Bounded so that far from home the drift stays gentle (it only ever moves the elbow).
    # (np.minimum/np.maximum rather than np.clip, and the diagonal through a strided view rather
    # than fancy indexing: the same numbers at a fraction of the call overhead on these sizes.)
    drift = np.minimum(np.maximum(config.posture_gain * (Q_HOME_RAD - q), -0.2), 0.2)
    dq0 = weights * drift
    jac_t = jac.T
    jjt = np.dot(jac * weights, jac_t)
    jjt.flat[::7] += config.damping**2
    dq = dq0 + weights * np.dot(jac_t, _solve(jjt, twist - np.dot(jac, dq0)))
    dq_max = DQ_MAX_RADPS * config.velocity_scale
    scale = float(np.maximum.reduce(np.abs(dq) / dq_max))
    if scale > 1.0:
        dq /= scale
    # Never step past a position limit.
    result: FloatArray = np.minimum(np.maximum(dq, to_min / dt_s), to_max / dt_s)
    return result


def _solve(a: FloatArray, b: FloatArray) -> FloatArray:
    """x with a·x = b, for a (6, 6) symmetric positive definite a and a (6,) b.

    The LAPACK routine ``np.linalg.solve`` itself calls (LU with partial pivoting, ``gesv``),
    without its argument checks and error-state handling, which cost several times the
    solve on a 6×6 system: the same numbers, bit for bit. A result that is not finite (a
    singular ``a``, possible only with zero damping, or a non-finite ``b``) is redone by
    ``np.linalg.solve``, so that a singular system still raises ``LinAlgError`` as it did.
    """
    if _SOLVE1 is not None:
        x: FloatArray = _SOLVE1(a, b, signature="dd->d")
        # One sum tells whether all six are finite (NaN and inf propagate through it).
        if math.isfinite(float(np.add.reduce(x))):
            return x
    return np.asarray(np.linalg.solve(a, b), dtype=np.float64)


def _gesv_gufunc() -> Callable[..., FloatArray] | None:
    # A private numpy module (in numpy 1.x and 2.x alike): fall back to the public function
    # should a future numpy move it.
    try:
        from numpy.linalg import _umath_linalg
    except ImportError:  # pragma: no cover - depends on the numpy version
        return None
    return getattr(_umath_linalg, "solve1", None)


_SOLVE1 = _gesv_gufunc()
