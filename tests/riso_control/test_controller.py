"""The controller tick: Human and Shared mode, idle, e-stop, setpoints, and the simulated loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from riso_control import intent
from riso_control.catalog import load_catalog
from riso_control.controller import Controller, ControllerConfig, TickRecord
from riso_control.input_mapping import (
    BUTTON_START,
    N_BUTTONS,
    GamepadSnapshot,
    InputMapping,
    OperatorCommand,
)
from riso_control.records import RobotCommand
from riso_control.scene import random_layout
from riso_control.sim import Simulator

FloatArray = npt.NDArray[np.float64]
SPECS = load_catalog()
LAYOUT = random_layout(SPECS, 11)
FAST = settings(max_examples=50, deadline=None)

small_velocity = hnp.arrays(np.float64, (3,), elements=st.floats(-0.1, 0.1))


def _setup(mode: str = "human", **config: object) -> tuple[Simulator, Controller]:
    sim = Simulator(SPECS, LAYOUT)
    ctl = Controller(ControllerConfig(mode=mode, **config))  # type: ignore[arg-type]
    ctl.set_objects(sim.object_views())
    return sim, ctl


def _run(sim: Simulator, ctl: Controller, cmd: OperatorCommand, ticks: int) -> None:
    for _ in range(ticks):
        robot_cmd, _rec = ctl.tick(sim.state(), cmd)
        sim.apply(robot_cmd)
        sim.step()


def _snapshot(
    axes: tuple[float, ...] = (0.0,) * 4, pressed: tuple[int, ...] = ()
) -> GamepadSnapshot:
    buttons = [1.0 if i in pressed else 0.0 for i in range(N_BUTTONS)]
    return GamepadSnapshot.parse(list(axes), buttons)


@FAST
@given(small_velocity, st.floats(0.0, 1.0))
def test_human_mode_sends_the_operators_velocity(a_h: FloatArray, alpha: float) -> None:
    sim, ctl = _setup("human", alpha=alpha)
    robot_cmd, rec = ctl.tick(sim.state(), OperatorCommand(a_h, True))
    assert rec.alpha == 1.0
    assert rec.mode == "human"
    np.testing.assert_array_equal(rec.a_r, np.zeros(3))
    np.testing.assert_array_equal(rec.a, a_h)  # well inside the envelope at the ready pose
    if np.any(a_h):
        assert np.any(robot_cmd.dq_radps)


@FAST
@given(small_velocity, st.floats(0.0, 1.0), st.integers(0, 30))
def test_shared_mode_blends_operator_and_robot(a_h: FloatArray, alpha: float, warmup: int) -> None:
    sim, ctl = _setup("shared", alpha=alpha)
    _run(sim, ctl, OperatorCommand(np.array([0.05, 0.02, -0.05]), True), warmup)
    _, rec = ctl.tick(sim.state(), OperatorCommand(a_h, True))
    assert rec.alpha == alpha
    assert not (rec.flags.speed_capped or rec.flags.workspace_clipped or rec.flags.force_guard)
    np.testing.assert_allclose(rec.a, alpha * a_h + (1 - alpha) * rec.a_r, atol=1e-12)


def test_shared_mode_assistance_is_the_beliefs_pull_toward_the_targets() -> None:
    sim, ctl = _setup("shared", alpha=0.5)
    _run(sim, ctl, OperatorCommand(np.array([0.05, 0.0, -0.05]), True), 20)
    _, rec = ctl.tick(sim.state(), OperatorCommand(np.array([0.05, 0.0, -0.05]), True))
    expected = ctl.config.assist_gain_per_s * intent.assist_action(
        rec.belief, ctl.targets, rec.grasp_pos_m
    )
    cap = ctl.config.assist_max_speed_mps
    if np.linalg.norm(expected) > cap:
        expected *= cap / np.linalg.norm(expected)
    np.testing.assert_allclose(rec.a_r, expected, atol=1e-12)
    assert np.linalg.norm(rec.a_r) > 0.0


@pytest.mark.parametrize("mode", ["human", "conservative", "shared"])
def test_idle_input_gives_zero_joint_velocities(mode: str) -> None:
    """Stale input stops every mode; a released stick stops Human and the conservative Shared
    (the paper's Shared keeps assisting on a released stick: see test_shared_mode.py)."""
    if mode == "conservative":
        sim = Simulator(SPECS, LAYOUT)
        ctl = Controller(ControllerConfig.conservative())
        ctl.set_objects(sim.object_views())
    else:
        sim, ctl = _setup(mode)
    _run(sim, ctl, OperatorCommand(np.array([0.1, 0.05, -0.1]), True), 30)
    q_before = sim.q.copy()
    mapping = InputMapping()
    idles = [OperatorCommand.idle()]
    if mode != "shared":
        idles.append(mapping.map(_snapshot((0.05, -0.1, 0.0, 0.08)), None, 0.01))
    for idle in idles:
        assert not idle.active  # sticks inside the deadband
        for _ in range(50):
            robot_cmd, rec = ctl.tick(sim.state(), idle)
            np.testing.assert_array_equal(robot_cmd.dq_radps, np.zeros(7))
            np.testing.assert_array_equal(rec.a, np.zeros(3))
            sim.apply(robot_cmd)
            sim.step()
    np.testing.assert_array_equal(sim.q, q_before)


def test_estop_latches_and_zeroes_the_command_until_reset() -> None:
    sim, ctl = _setup("shared")
    mapping = InputMapping()
    forward = _snapshot((0.0, -1.0, 0.0, 0.0))
    with_start = _snapshot((0.0, -1.0, 0.0, 0.0), pressed=(BUTTON_START, 5))
    cmd = mapping.map(with_start, forward, 0.01)
    assert cmd.estop
    robot_cmd, rec = ctl.tick(sim.state(), cmd)
    assert rec.estop and ctl.estop
    pressure_before = ctl.pressure_setpoint_psi
    # Start released, stick still forward, the pad bumper pressed: nothing moves or changes.
    for prev, snap in [(with_start, forward), (forward, _snapshot((0, -1, 0, 0), pressed=(4,)))]:
        for _ in range(20):
            robot_cmd, rec = ctl.tick(sim.state(), mapping.map(snap, prev, 0.01))
            prev = snap
            assert rec.estop
            np.testing.assert_array_equal(robot_cmd.dq_radps, np.zeros(7))
            np.testing.assert_array_equal(rec.a, np.zeros(3))
            assert robot_cmd.finger == "hold"
    assert ctl.pressure_setpoint_psi == pressure_before
    ctl.reset_estop()
    robot_cmd, rec = ctl.tick(sim.state(), mapping.map(forward, forward, 0.01))
    assert not rec.estop
    np.testing.assert_allclose(rec.a, intent.blend(rec.a_h, rec.a_r, rec.alpha), atol=1e-12)
    assert rec.a_h[0] == pytest.approx(0.15)
    assert rec.a[0] > 0.0
    assert np.any(robot_cmd.dq_radps)


def test_stick_forward_for_one_second_moves_the_hand_forward() -> None:
    sim, ctl = _setup("human")
    mapping = InputMapping()
    start = sim.tcp[:3, 3].copy()
    snap, prev = _snapshot((0.0, -1.0, 0.0, 0.0)), None
    for _ in range(100):  # 1 s at 100 Hz
        robot_cmd, _rec = ctl.tick(sim.state(), mapping.map(snap, prev, 0.01))
        prev = snap
        sim.apply(robot_cmd)
        sim.step()
    moved = sim.tcp[:3, 3] - start
    # Full stick is 0.15 m/s: about 15 cm forward, and not off to the side or down.
    assert 0.12 <= moved[0] <= 0.16
    assert abs(moved[1]) < 0.01
    assert abs(moved[2]) < 0.01


deltas = st.one_of(
    st.floats(-100.0, 100.0),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300]),
)


@FAST
@given(st.lists(st.tuples(deltas, deltas), min_size=1, max_size=40))
def test_grip_force_and_pressure_setpoints_stay_clamped(steps: list[tuple[float, float]]) -> None:
    sim, ctl = _setup("human")
    env = ctl.config.envelope
    for d_force, d_pressure in steps:
        cmd = OperatorCommand(np.zeros(3), False, d_force_n=d_force, d_pressure_psi=d_pressure)
        robot_cmd, rec = ctl.tick(sim.state(), cmd)
        lo_f, hi_f = env.grip_force_range_n
        lo_p, hi_p = env.pressure_range_psi
        assert lo_f <= robot_cmd.grip_force_n <= hi_f
        assert lo_p <= robot_cmd.pressure_setpoint_psi <= hi_p
        assert rec.pressure_setpoint_psi == robot_cmd.pressure_setpoint_psi
        sim.apply(robot_cmd)  # the simulator refuses any non-finite setpoint
        sim.step()


def test_bumpers_step_the_pad_pressure_and_triggers_ramp_the_grip() -> None:
    sim, ctl = _setup("human")
    mapping = InputMapping()
    neutral = GamepadSnapshot.neutral()
    lb = _snapshot(pressed=(4,))
    for _ in range(10):  # ten LB presses: 2 psi each, stopping at full vacuum
        ctl.tick(sim.state(), mapping.map(lb, neutral, 0.01))
        ctl.tick(sim.state(), mapping.map(neutral, lb, 0.01))
    assert ctl.pressure_setpoint_psi == -13.0
    rt = _snapshot(pressed=(7,))
    force_before = ctl.force_setpoint_n
    for _ in range(100):  # one second of full right trigger: +40 N, capped at 70 N
        ctl.tick(sim.state(), mapping.map(rt, rt, 0.01))
    assert ctl.force_setpoint_n == pytest.approx(min(70.0, force_before + 40.0))


def _trace(seed: int) -> tuple[list[TickRecord], list[RobotCommand], FloatArray]:
    rng = np.random.default_rng(seed)
    sim, ctl = _setup("shared", alpha=0.4)
    records, commands = [], []
    for i in range(120):
        v = rng.uniform(-0.1, 0.1, 3) if i % 40 < 30 else np.zeros(3)
        cmd = OperatorCommand(v, bool(np.any(v)), d_force_n=float(rng.normal()))
        robot_cmd, rec = ctl.tick(sim.state(), cmd)
        sim.apply(robot_cmd)
        sim.step()
        records.append(rec)
        commands.append(robot_cmd)
    return records, commands, sim.q.copy()


def test_controller_tick_is_deterministic() -> None:
    rec_a, cmd_a, q_a = _trace(5)
    rec_b, cmd_b, q_b = _trace(5)
    np.testing.assert_array_equal(q_a, q_b)
    for ra, rb, ca, cb in zip(rec_a, rec_b, cmd_a, cmd_b, strict=True):
        for f in dataclasses.fields(TickRecord):
            va, vb = getattr(ra, f.name), getattr(rb, f.name)
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, vb)
            else:
                assert va == vb, f.name
        np.testing.assert_array_equal(ca.dq_radps, cb.dq_radps)
        assert (ca.grip_force_n, ca.pressure_setpoint_psi, ca.finger) == (
            cb.grip_force_n,
            cb.pressure_setpoint_psi,
            cb.finger,
        )


def test_absurd_operator_velocity_does_not_poison_the_belief() -> None:
    sim, ctl = _setup("shared")
    ctl.tick(sim.state(), OperatorCommand(np.array([1e300, 0.0, 0.0]), True))
    _, rec = ctl.tick(sim.state(), OperatorCommand(np.array([0.05, 0.0, 0.0]), True))
    assert np.all(np.isfinite(rec.belief))
    assert rec.belief.sum() == pytest.approx(1.0)
    assert rec.a[0] > 0.0


def test_objects_leaving_the_table_leave_the_hypotheses() -> None:
    sim, ctl = _setup("shared")
    assert len(ctl.object_names) == 15
    sim.clear_object("Washer")
    ctl.set_objects(sim.object_views())
    assert "Washer" not in ctl.object_names and len(ctl.object_names) == 14
    assert ctl.belief.shape == (14, 3)
    assert ctl.belief.sum() == pytest.approx(1.0)


def test_the_empty_record_has_the_shape_and_types_of_a_real_tick() -> None:
    sim, ctl = _setup("shared")
    _command, real = ctl.tick(sim.state(), OperatorCommand(np.zeros(3), False))
    empty = TickRecord.empty()
    for f in dataclasses.fields(TickRecord):
        mine, theirs = getattr(empty, f.name), getattr(real, f.name)
        assert type(mine) is type(theirs) or isinstance(theirs, np.bool_), f.name
        if f.name not in ("belief", "objects"):
            assert np.shape(mine) == np.shape(theirs), f.name
    # No objects: a belief with no rows but the grasp frames' columns, and nothing inferred.
    assert empty.belief.shape == (0, len(real.grasps)) and empty.inferred() is None
    assert empty.top_hypotheses() == [] and empty.mode == "human" and empty.alpha == 1.0
    # At rest at home with the hand open: the grasp frames sit where the kinematics puts them.
    np.testing.assert_allclose(empty.ee_m, empty.grasp_pos_m[0])
    assert empty.gripper_width_m == pytest.approx(0.08)
    # Every call is a new record: changing one's arrays cannot change another's.
    assert TickRecord.empty().q_rad is not empty.q_rad


@pytest.mark.parametrize(
    ("field", "value"),
    [("forget_rate", -0.1), ("forget_rate", 1.5), ("forget_rate", float("nan")),
     ("belief_floor", -1e-6), ("belief_floor", float("inf"))],
)  # fmt: skip
def test_belief_settings_out_of_range_are_refused_when_configured(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        ControllerConfig(**{field: value})  # type: ignore[arg-type]


def test_a_belief_floor_above_one_over_the_hypotheses_is_refused_with_the_objects() -> None:
    sim = Simulator(SPECS, LAYOUT)
    ctl = Controller(ControllerConfig(belief_floor=0.02))  # 15 objects x 3 grasps: 1/45 = 0.022
    ctl.set_objects(sim.object_views())
    ctl = Controller(ControllerConfig(belief_floor=0.03))
    with pytest.raises(ValueError, match="belief_floor"):
        ctl.set_objects(sim.object_views())
    assert ctl.object_names == ()


@given(
    st.integers(1, 15).flatmap(
        lambda n: st.tuples(
            hnp.arrays(
                np.float64, (n, 3, 3), elements=st.floats(-2.0, 2.0) | st.just(float("nan"))
            ),
            hnp.arrays(np.float64, (3, 3), elements=st.floats(-2.0, 2.0)),
        )
    )
)
@settings(max_examples=200, deadline=None)
def test_the_nearest_target_check_is_numpys_sum_of_squares(
    arrays: tuple[FloatArray, FloatArray],
) -> None:
    """The "near an object" check in plain floats gives np.sum((targets − pos)², axis=-1).min()
    to the bit (the controller used that expression; a NaN wins, as in numpy)."""
    from riso_control.controller import _nearest_sq_m2

    targets, frames = arrays
    want = float(np.min(np.sum((targets - frames) ** 2, axis=-1)))
    got = _nearest_sq_m2(targets.reshape(-1, 3).tolist(), frames.tolist())
    assert got == want or (np.isnan(got) and np.isnan(want))
