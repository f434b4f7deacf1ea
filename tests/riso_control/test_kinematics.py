"""Panda kinematics: the known ready pose, the Jacobian against FK, IK that undoes FK in limits."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from riso_control import kinematics as kin
from riso_control._jit import entry_point

FloatArray = npt.NDArray[np.float64]
FAST = settings(max_examples=60, deadline=None)


@st.composite
def joint_configs(draw: st.DrawFn, margin_rad: float = 0.0) -> FloatArray:
    """Joint angles inside the Panda's position limits (less ``margin_rad``)."""
    unit = draw(hnp.arrays(np.float64, (7,), elements=st.floats(0.0, 1.0)))
    lo = kin.Q_MIN_RAD + margin_rad
    hi = kin.Q_MAX_RAD - margin_rad
    q: FloatArray = lo + unit * (hi - lo)
    return q


@st.composite
def near_home(draw: st.DrawFn, spread_rad: float = 0.3) -> FloatArray:
    """Configurations around the ready pose: where the arm works over the study table."""
    dq = draw(hnp.arrays(np.float64, (7,), elements=st.floats(-spread_rad, spread_rad)))
    q: FloatArray = np.clip(kin.Q_HOME_RAD + dq, kin.Q_MIN_RAD, kin.Q_MAX_RAD)
    return q


def test_home_pose_flange_is_franka_ready_pose() -> None:
    pose = kin.forward_kinematics(kin.Q_HOME_RAD)
    np.testing.assert_allclose(pose[:3, 3], [0.307, 0.0, 0.590], atol=1.5e-3)
    # The flange points straight down in the ready pose.
    np.testing.assert_allclose(pose[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)
    np.testing.assert_array_equal(pose[3], [0.0, 0.0, 0.0, 1.0])


def test_home_tcp_is_hand_length_below_the_flange() -> None:
    flange = kin.forward_kinematics(kin.Q_HOME_RAD)
    tcp = kin.tcp_pose(kin.Q_HOME_RAD)
    np.testing.assert_allclose(tcp[:3, 3], flange[:3, 3] - [0.0, 0.0, 0.1034], atol=1e-9)
    # The fingers open along the base y axis in the ready pose.
    assert abs(tcp[1, 1]) == pytest.approx(1.0, abs=1e-9)


@FAST
@given(joint_configs())
def test_fk_rotation_is_orthonormal(q: FloatArray) -> None:
    rot = kin.forward_kinematics(q)[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12)


def test_fk_rejects_wrong_input() -> None:
    with pytest.raises(ValueError):
        kin.forward_kinematics(np.zeros(6))
    with pytest.raises(ValueError):
        kin.forward_kinematics(np.full(7, np.nan))


def _skew_to_vec(m: FloatArray) -> FloatArray:
    return np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) / 2.0


@FAST
@given(joint_configs())
def test_jacobian_matches_finite_differences_of_fk(q: FloatArray) -> None:
    jac = kin.jacobian(q)
    h = 1e-6
    numeric = np.empty((6, 7))
    rot = kin.forward_kinematics(q)[:3, :3]
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        plus = kin.forward_kinematics(q + dq)
        minus = kin.forward_kinematics(q - dq)
        numeric[:3, i] = (plus[:3, 3] - minus[:3, 3]) / (2 * h)
        # dR/dq · Rᵀ = [ω]×: the angular column is the axial vector of that skew matrix.
        r_dot = (plus[:3, :3] - minus[:3, :3]) / (2 * h)
        numeric[3:, i] = _skew_to_vec(r_dot @ rot.T)
    np.testing.assert_allclose(jac, numeric, atol=1e-7)


@FAST
@given(joint_configs())
def test_tcp_jacobian_matches_finite_differences_of_tcp(q: FloatArray) -> None:
    tcp, jac = kin.tcp_jacobian(q)
    np.testing.assert_allclose(tcp, kin.tcp_pose(q), atol=1e-15)
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        v = (kin.tcp_pose(q + dq)[:3, 3] - kin.tcp_pose(q - dq)[:3, 3]) / (2 * h)
        np.testing.assert_allclose(jac[:3, i], v, atol=1e-7)


twists = hnp.arrays(np.float64, (3,), elements=st.floats(-0.05, 0.05))


@FAST
@given(near_home(), twists, st.booleans())
def test_dls_ik_undoes_fk_for_a_small_twist(q: FloatArray, v: FloatArray, posture: bool) -> None:
    """Integrating the IK's joint velocities moves the TCP by v·t (and does not turn it).

    With or without the posture term: its null-space drift must not move the TCP (see
    test_dls_ik_posture_drift_does_not_move_the_tcp).
    """
    assume(np.linalg.norm(v) > 0.005)
    config = kin.IKConfig() if posture else kin.IKConfig(posture_gain=0.0)
    dt, steps = 0.01, 10
    start = kin.tcp_pose(q)
    for _ in range(steps):
        _, jac = kin.tcp_jacobian(q)
        q = q + kin.dls_ik(q, jac, np.concatenate([v, np.zeros(3)]), dt, config) * dt
    end = kin.tcp_pose(q)
    moved = end[:3, 3] - start[:3, 3]
    expected = v * steps * dt
    drift_mps = 0.006 if posture else 0.0
    bound = 0.1 * np.linalg.norm(expected) + drift_mps * steps * dt
    assert np.linalg.norm(moved - expected) <= bound
    assert np.linalg.norm(kin.rotation_error(start[:3, :3], end[:3, :3])) < 5e-3


def test_dls_ik_follows_a_straight_line_from_home() -> None:
    """A 10 cm move along +x from the ready pose ends within 5 mm of where it should."""
    q = kin.Q_HOME_RAD.copy()
    start = kin.tcp_pose(q)[:3, 3]
    v = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(100):
        _, jac = kin.tcp_jacobian(q)
        q = q + kin.dls_ik(q, jac, v, 0.01) * 0.01
    np.testing.assert_allclose(kin.tcp_pose(q)[:3, 3], start + np.array([0.1, 0.0, 0.0]), atol=5e-3)


def test_dls_ik_posture_drift_does_not_move_the_tcp() -> None:
    # A pose the controller reaches over the table, on the way to the bin (from the simulator).
    q = np.array([-0.18, -0.12, -0.5, -2.29, -0.07, 2.18, 0.15])
    _, jac = kin.tcp_jacobian(q)
    dq = kin.dls_ik(q, jac, np.zeros(6), 0.01)
    assert np.linalg.norm(jac[:3] @ dq) < 1e-3


absurd_twists = hnp.arrays(np.float64, (6,), elements=st.floats(-50.0, 50.0))


@settings(max_examples=100, deadline=None)
@given(joint_configs(), absurd_twists, st.sampled_from([0.001, 0.01, 0.1]))
def test_dls_ik_respects_velocity_and_position_limits(
    q: FloatArray, twist: FloatArray, dt: float
) -> None:
    _, jac = kin.tcp_jacobian(q)
    dq = kin.dls_ik(q, jac, twist, dt)
    assert np.all(np.isfinite(dq))
    assert np.all(np.abs(dq) <= kin.DQ_MAX_RADPS * (1 + 1e-12))
    q_next = q + dq * dt
    assert np.all(q_next >= kin.Q_MIN_RAD - 1e-12)
    assert np.all(q_next <= kin.Q_MAX_RAD + 1e-12)


def test_dls_ik_stops_a_joint_at_its_limit() -> None:
    """At the elbow's upper limit, no command pushes it further."""
    q = kin.Q_HOME_RAD.copy()
    q[3] = kin.Q_MAX_RAD[3]
    _, jac = kin.tcp_jacobian(q)
    for axis in range(6):
        for sign in (1.0, -1.0):
            twist = np.zeros(6)
            twist[axis] = sign * 0.5
            dq = kin.dls_ik(q, jac, twist, 0.01)
            assert q[3] + dq[3] * 0.01 <= kin.Q_MAX_RAD[3] + 1e-12


@FAST
@given(joint_configs(), st.floats(0.0, 0.08))
def test_pads_are_symmetric_about_the_tcp(q: FloatArray, width: float) -> None:
    tcp = kin.tcp_pose(q)
    frames = kin.grasp_frame_positions(tcp, width)
    assert frames.shape == (3, 3)
    np.testing.assert_allclose(frames[0], tcp[:3, 3], atol=1e-15)
    rel1, rel2 = frames[1] - tcp[:3, 3], frames[2] - tcp[:3, 3]
    # Equal and opposite across the finger axis (TCP y), the same height along TCP z.
    y_axis, z_axis = tcp[:3, 1], tcp[:3, 2]
    assert rel1 @ y_axis == pytest.approx(-(rel2 @ y_axis), abs=1e-12)
    assert rel1 @ z_axis == pytest.approx(rel2 @ z_axis, abs=1e-12)
    assert np.linalg.norm(rel1) == pytest.approx(np.linalg.norm(rel2), abs=1e-12)
    # The pads face the table a few mm below the fingertips.
    assert rel1 @ z_axis > 0.0


@FAST
@given(joint_configs(), st.floats(0.0, 0.079), st.floats(0.0005, 0.01))
def test_pads_move_apart_as_the_fingers_open(q: FloatArray, width: float, more: float) -> None:
    tcp = kin.tcp_pose(q)
    narrow = kin.grasp_frame_positions(tcp, width)
    wide = kin.grasp_frame_positions(tcp, width + more)
    gap_narrow = np.linalg.norm(narrow[1] - narrow[2])
    gap_wide = np.linalg.norm(wide[1] - wide[2])
    assert gap_wide == pytest.approx(gap_narrow + more, abs=1e-12)
    assert gap_narrow == pytest.approx(width + 2 * kin.PadGeometry().lateral_m, abs=1e-12)


@FAST
@given(near_home(), hnp.arrays(np.float64, (6,), elements=st.floats(-0.3, 0.3)))
def test_ik_solve_agrees_with_numpy_solve(q: FloatArray, rhs: FloatArray) -> None:
    """The IK's own Cholesky solve gives np.linalg.solve's answer to rounding, and leaves its
    arguments alone."""
    _, jac = kin.tcp_jacobian(q)
    jjt = jac @ jac.T + 1e-4 * np.eye(6)
    before = (jjt.copy(), rhs.copy())
    x = kin._solve(jjt, rhs)
    np.testing.assert_allclose(jjt @ x, rhs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(x, np.linalg.solve(jjt, rhs), rtol=1e-8, atol=1e-10)
    assert np.array_equal(jjt, before[0]) and np.array_equal(rhs, before[1])


@FAST
@given(joint_configs(), st.floats(0.0, 0.08))
def test_grasp_frames_match_their_vector_formula_exactly(q: FloatArray, width: float) -> None:
    """The plain-float grasp frames are the vectorised formula's numbers, bit for bit."""
    tcp = kin.tcp_pose(q)
    pads = kin.PadGeometry()
    lateral = (0.5 * width + pads.lateral_m) * tcp[:3, 1]
    below = tcp[:3, 3] + pads.below_tips_m * tcp[:3, 2]
    expected = np.stack([tcp[:3, 3], below + lateral, below - lateral])
    assert np.array_equal(kin.grasp_frame_positions(tcp, width, pads), expected)


def test_ik_solve_still_raises_on_a_singular_system() -> None:
    """Zero damping at a singular Jacobian: the fast path must not turn the error into NaNs."""
    singular = np.zeros((6, 6))
    singular[0, 0] = 1.0
    with pytest.raises(np.linalg.LinAlgError), np.errstate(invalid="ignore"):
        kin._solve(singular, np.ones(6))


@FAST
@given(joint_configs(), st.floats(0.0, 0.08))
def test_the_fused_pose_jacobian_and_grasp_frames_are_the_separate_calls_bit_for_bit(
    q: FloatArray, width: float
) -> None:
    tcp, jac, grasps = kin.tcp_pose_jacobian_grasps(q, width)
    frames, tcp_alone = kin.tcp_frames(q)
    assert np.array_equal(tcp, tcp_alone)
    assert np.array_equal(jac, kin.tcp_jacobian_from_frames(frames, tcp_alone))
    assert np.array_equal(grasps, kin.grasp_frame_positions(tcp_alone, width))


@FAST
@given(joint_configs(), st.floats(0.0, 0.08))
def test_a_kernels_entry_point_runs_the_dispatchers_code_bit_for_bit(
    q: FloatArray, width: float
) -> None:
    """The hot path's call without numba's dispatcher (riso_control._jit.entry_point)."""
    pads = kin.PadGeometry()
    args = (q, kin._LINK_TEMPLATE, kin._FLANGE_TO_TCP, width, pads.lateral_m, pads.below_tips_m)
    by_dispatcher = kin._pose_jacobian_grasps(*args, pads.count)
    by_entry = entry_point(kin._pose_jacobian_grasps)(*args, pads.count)
    assert len(by_entry) == 3
    for a, b in zip(by_entry, by_dispatcher, strict=True):
        assert a.dtype == np.float64 and a.flags.c_contiguous
        assert np.array_equal(a, b)
    # The dispatcher is the checked door: an array of another type is refused there.
    with pytest.raises(TypeError):
        kin._pose_jacobian_grasps(q.astype(np.float32), *args[1:], pads.count)


@FAST
@given(
    near_home(),
    hnp.arrays(np.float64, (3,), elements=st.floats(-0.2, 0.2)),
    near_home(),
    st.floats(0.0, 5.0),
)
def test_the_fused_ik_toward_an_orientation_is_dls_ik_of_its_twist_bit_for_bit(
    q: FloatArray, v: FloatArray, q_goal: FloatArray, gain: float
) -> None:
    tcp, jac = kin.tcp_jacobian(q)
    goal = kin.tcp_pose(q_goal)[:3, :3].copy()
    vx, vy, vz = v.tolist()
    wx, wy, wz = kin.rotation_error(tcp[:3, :3], goal).tolist()
    twist = np.array((vx, vy, vz, gain * wx, gain * wy, gain * wz))
    expected = kin.dls_ik(q, jac, twist, 0.01)
    assert np.array_equal(kin.dls_ik_toward(q, jac, tcp, goal, (vx, vy, vz), gain, 0.01), expected)
