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


def _link_transforms(q: FloatArray) -> FloatArray:
    """shape (8, 4, 4): T_{i-1,i} for the 7 joints and the flange, modified DH.

    T = RotX(α)·TransX(a)·RotZ(θ)·TransZ(d) (Craig, Introduction to Robotics, Eq. 3.6); only the
    upper-left 3×2 block depends on θ.
    """
    theta = np.zeros(8)
    theta[:7] = q
    ct = np.cos(theta)
    st = np.sin(theta)
    t = _LINK_TEMPLATE.copy()
    t[:, 0, 0] = ct
    t[:, 0, 1] = -st
    t[:, 1:3, 0] = st[:, np.newaxis] * _CA_SA
    t[:, 1:3, 1] = ct[:, np.newaxis] * _CA_SA
    return t


_CA_SA = np.stack([_CA, _SA], axis=1)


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
    for i in range(1, 8):
        np.matmul(out[i - 1], links[i], out=out[i])
    return out


def forward_kinematics(q: npt.ArrayLike) -> FloatArray:
    """Pose of the Panda flange (link 8) in the base frame, shape (4, 4)."""
    result: FloatArray = frames(q)[7]
    return result


def _jacobian_from_frames(f: FloatArray, point: FloatArray) -> FloatArray:
    # In modified DH, joint i turns about the z axis of frame i.
    z = f[:7, :3, 2]
    p = f[:7, :3, 3]
    r = point[np.newaxis] - p
    jac = np.empty((6, 7))
    # z × r, written out: np.cross costs more than the rest of this function on (7, 3) arrays.
    jac[0] = z[:, 1] * r[:, 2] - z[:, 2] * r[:, 1]
    jac[1] = z[:, 2] * r[:, 0] - z[:, 0] * r[:, 2]
    jac[2] = z[:, 0] * r[:, 1] - z[:, 1] * r[:, 0]
    jac[3:] = z.T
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
_DIAG6 = np.diag_indices(6)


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
    result: FloatArray = _frames(_check_q(q))[7] @ _FLANGE_TO_TCP
    return result


def grasp_frame_positions(
    tcp: FloatArray, width_m: float, pads: PadGeometry = PadGeometry()
) -> FloatArray:
    """Positions of the grasp frames [rigid, soft_1, …, soft_n], shape (1 + n, 3), base frame.

    The rigid frame is the TCP; pad k sits beside finger k (+y for soft_1, −y for soft_2) and so
    moves outward as the fingers open.
    """
    out = np.empty((1 + pads.count, 3))
    origin = tcp[:3, 3]
    out[0] = origin
    lateral = (0.5 * width_m + pads.lateral_m) * tcp[:3, 1]
    # z of the TCP points out of the hand, toward the table when the hand looks down.
    below = origin + pads.below_tips_m * tcp[:3, 2]
    for k in range(pads.count):
        out[1 + k] = below + lateral if k % 2 == 0 else below - lateral
    return out


def rotation_error(r_now: FloatArray, r_goal: FloatArray) -> FloatArray:
    """Small-angle orientation error [rad] about base axes that turns ``r_now`` toward ``r_goal``.

    e = ½ Σ_i r_now[:, i] × r_goal[:, i], written as one vectorised cross product.
    """
    a = r_now
    b = r_goal
    e = np.empty(3)
    e[0] = np.dot(a[1], b[2]) - np.dot(a[2], b[1])
    e[1] = np.dot(a[2], b[0]) - np.dot(a[0], b[2])
    e[2] = np.dot(a[0], b[1]) - np.dot(a[1], b[0])
    e *= 0.5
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
    f = _frames(q)
    tcp: FloatArray = f[7] @ _FLANGE_TO_TCP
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
    room = np.minimum(q - Q_MIN_RAD, Q_MAX_RAD - q)
    weights = np.minimum(np.maximum(room / margin, 0.05), 1.0)
    # Null-space drift toward the home posture keeps the elbow away from the limits:
    # dq = dq0 + W Jᵀ (J W Jᵀ + λ² I)⁻¹ (v − J dq0), one linear solve and no explicit inverse.
    # Bounded so that far from home the drift stays gentle (it only ever moves the elbow).
    dq0 = weights * np.clip(config.posture_gain * (Q_HOME_RAD - q), -0.2, 0.2)
    jjt = (jac * weights) @ jac.T
    jjt[_DIAG6] += config.damping**2
    dq = dq0 + weights * (jac.T @ np.linalg.solve(jjt, twist - jac @ dq0))
    dq_max = DQ_MAX_RADPS * config.velocity_scale
    scale = float(np.max(np.abs(dq) / dq_max))
    if scale > 1.0:
        dq /= scale
    # Never step past a position limit.
    result: FloatArray = np.minimum(np.maximum(dq, (Q_MIN_RAD - q) / dt_s), (Q_MAX_RAD - q) / dt_s)
    return result
