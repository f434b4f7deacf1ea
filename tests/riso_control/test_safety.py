"""The safety envelope: no command, however absurd, makes the arm fast, leave its box or push on."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from riso_control.catalog import by_name, load_catalog
from riso_control.controller import Controller, ControllerConfig
from riso_control.input_mapping import OperatorCommand
from riso_control.safety import SafetyEnvelope
from riso_control.scene import Placement, random_layout
from riso_control.sim import Simulator

FloatArray = npt.NDArray[np.float64]
ENV = SafetyEnvelope()
LO = np.array([ENV.x_range_m[0], ENV.y_range_m[0], ENV.z_range_m[0]])
HI = np.array([ENV.x_range_m[1], ENV.y_range_m[1], ENV.z_range_m[1]])
DT = 0.01

any_float = st.floats(allow_nan=True, allow_infinity=True)
wild = st.one_of(
    st.floats(-1.0, 1.0),
    st.floats(-1e6, 1e6),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0]),
)
wild_velocity = hnp.arrays(np.float64, (3,), elements=wild)
forces = st.one_of(st.floats(-50.0, 50.0), st.sampled_from([np.nan, np.inf, 12.0, 11.999]))


@st.composite
def frames_in_box(draw: st.DrawFn) -> FloatArray:
    """A rigid frame and two pads 18 cm apart somewhere inside the box."""
    centre = (
        LO
        + np.array([0.1, 0.1, 0.0])
        + draw(hnp.arrays(np.float64, (3,), elements=st.floats(0.0, 1.0)))
        * (HI - LO - np.array([0.2, 0.2, 0.0]))
    )
    frames = np.repeat(centre[np.newaxis], 3, axis=0)
    frames[1, 1] += 0.09
    frames[2, 1] -= 0.09
    return frames


def _inside(points: FloatArray, tol: float = 1e-12) -> bool:
    return bool(np.all(points >= LO - tol) and np.all(points <= HI + tol))


@settings(max_examples=100, deadline=None)
@given(frames_in_box(), st.lists(st.tuples(wild_velocity, forces), min_size=1, max_size=60))
def test_no_command_sequence_leaves_the_envelope(
    frames: FloatArray, commands: list[tuple[FloatArray, float]]
) -> None:
    for v_cmd, force in commands:
        v, flags = ENV.limit_velocity(v_cmd, frames, force, DT)
        assert v.shape == (3,)
        assert np.all(np.isfinite(v))
        assert np.linalg.norm(v) <= ENV.max_speed_mps * (1 + 1e-12)
        if np.isfinite(force) and force >= ENV.max_down_force_n:
            assert v[2] >= 0.0
        assert flags.nonfinite_input == (not np.all(np.isfinite(v_cmd)))
        frames = frames + v * DT
        assert _inside(frames), frames


def test_a_safe_command_passes_unchanged() -> None:
    frames = np.array([[0.5, 0.0, 0.3], [0.5, 0.09, 0.3], [0.5, -0.09, 0.3]])
    v_cmd = np.array([0.1, -0.05, -0.1])
    v, flags = ENV.limit_velocity(v_cmd, frames, 3.0, DT)
    np.testing.assert_array_equal(v, v_cmd)
    assert not (flags.speed_capped or flags.workspace_clipped or flags.force_guard)


def test_speed_cap_keeps_the_direction() -> None:
    frames = np.array([[0.5, 0.0, 0.3]])
    v, flags = ENV.limit_velocity(np.array([3.0, 4.0, 0.0]), frames, 0.0, DT)
    np.testing.assert_allclose(v, [0.15, 0.2, 0.0])
    assert flags.speed_capped


def test_table_stops_downward_motion_but_not_sideways() -> None:
    frames = np.array([[0.5, 0.0, 0.01], [0.5, 0.09, 0.0005], [0.5, -0.09, 0.0005]])
    v, flags = ENV.limit_velocity(np.array([0.1, 0.0, -0.2]), frames, 0.0, DT)
    assert v[0] == pytest.approx(0.1)
    assert v[2] == pytest.approx(-0.05)  # exactly what reaches z = 0 in one tick
    assert flags.workspace_clipped


def test_frame_outside_the_box_may_come_back_but_not_go_further() -> None:
    frames = np.array([[0.9, 0.0, 0.3]])  # beyond x_max = 0.8
    out, _ = ENV.limit_velocity(np.array([0.1, 0.0, 0.0]), frames, 0.0, DT)
    back, _ = ENV.limit_velocity(np.array([-0.1, 0.0, 0.0]), frames, 0.0, DT)
    assert out[0] == 0.0
    assert back[0] == pytest.approx(-0.1)


def test_force_guard_stops_pushing_down_but_lets_the_arm_rise() -> None:
    frames = np.array([[0.5, 0.0, 0.1]])
    limit = ENV.max_down_force_n
    down, flags = ENV.limit_velocity(np.array([0.05, 0.0, -0.1]), frames, limit, DT)
    assert down[2] == 0.0 and down[0] == pytest.approx(0.05) and flags.force_guard
    up, flags = ENV.limit_velocity(np.array([0.0, 0.0, 0.1]), frames, 50.0, DT)
    assert up[2] == pytest.approx(0.1) and not flags.force_guard
    below, _ = ENV.limit_velocity(np.array([0.0, 0.0, -0.1]), frames, limit - 0.1, DT)
    assert below[2] == pytest.approx(-0.1)


@settings(max_examples=100, deadline=None)
@given(any_float, any_float)
def test_force_and_pressure_clamps_stay_in_range(force: float, pressure: float) -> None:
    f = ENV.clamp_force(force)
    p = ENV.clamp_pressure(pressure)
    assert 0.0 <= f <= 70.0
    assert -13.0 <= p <= 2.9
    if not np.isfinite(pressure):
        assert p == 0.0  # neither gripping nor blowing off


# --- the whole loop: controller + simulator -------------------------------------------------

SPECS = load_catalog()
LAYOUT = random_layout(SPECS, 3)
stick = st.one_of(
    hnp.arrays(np.float64, (3,), elements=st.floats(-2.0, 2.0)),
    hnp.arrays(np.float64, (3,), elements=wild),
)


@settings(max_examples=25, deadline=None)
@given(
    st.sampled_from(["human", "shared"]),
    st.lists(st.tuples(stick, st.integers(1, 40)), min_size=1, max_size=12),
)
def test_arm_stays_in_the_box_and_under_the_speed_cap_whatever_the_operator_does(
    mode: str, segments: list[tuple[FloatArray, int]]
) -> None:
    sim = Simulator(SPECS, LAYOUT)
    ctl = Controller(ControllerConfig(mode=mode))  # type: ignore[arg-type]
    ctl.set_objects(sim.object_views())
    for velocity, ticks in segments:
        for _ in range(ticks):
            before = sim.tcp[:3, 3].copy()
            cmd, rec = ctl.tick(sim.state(), OperatorCommand(velocity, True))
            assert np.all(np.isfinite(cmd.dq_radps))
            assert np.linalg.norm(rec.a) <= ENV.max_speed_mps * (1 + 1e-12)
            sim.apply(cmd)
            sim.step()
            assert _inside(sim.grasp_positions, tol=1e-4), sim.grasp_positions
            speed = np.linalg.norm(sim.tcp[:3, 3] - before) / DT
            assert speed <= 1.2 * ENV.max_speed_mps


def test_pressing_down_on_an_object_stops_at_the_force_limit() -> None:
    block = by_name(SPECS)["Wooden Block"]
    sim = Simulator((block,), [Placement(block.name, 0.307, -0.09, 0.0)])  # under soft_1
    ctl = Controller(ControllerConfig(mode="human"))
    ctl.set_objects(sim.object_views())
    down = OperatorCommand(np.array([0.0, 0.0, -0.1]), True)
    forces = []
    for _ in range(700):
        cmd, _rec = ctl.tick(sim.state(), down)
        sim.apply(cmd)
        sim.step()
        forces.append(float(sim.state().wrench_ext[2]))
    # soft_1 came down on the block's top (25 mm) and the arm stopped pushing at the guard.
    assert sim.grasp_positions[1, 2] < block.height_m
    assert max(forces) >= ENV.max_down_force_n
    assert max(forces) <= ENV.max_down_force_n + 6.0
    z_now = sim.grasp_positions[1, 2]
    for _ in range(50):
        cmd, _rec = ctl.tick(sim.state(), down)
        sim.apply(cmd)
        sim.step()
    assert sim.grasp_positions[1, 2] >= z_now - 1e-4


def test_force_guard_holds_the_pad_still() -> None:
    block = by_name(SPECS)["Wooden Block"]
    sim = Simulator((block,), [Placement(block.name, 0.307, -0.09, 0.0)])  # under soft_1
    ctl = Controller(ControllerConfig(mode="human"))
    ctl.set_objects(sim.object_views())
    down = OperatorCommand(np.array([0.0, 0.0, -0.1]), True)
    heights = []
    for _ in range(700):
        cmd, _rec = ctl.tick(sim.state(), down)
        sim.apply(cmd)
        sim.step()
        heights.append(float(sim.grasp_positions[1, 2]))
    assert max(heights[-100:]) - min(heights[-100:]) < 5e-4


@given(
    hnp.arrays(np.float64, st.tuples(st.integers(1, 4), st.just(3)), elements=any_float),
)
@settings(max_examples=300, deadline=None)
def test_the_envelopes_frame_bounds_are_numpys_reductions(points: FloatArray) -> None:
    """The box check's largest and smallest x, y, z in plain floats are np.maximum.reduce's and
    np.minimum.reduce's, a NaN included (it wins, as in numpy). Of a 0.0 and a -0.0 either may
    come out (numpy's SIMD reductions do not say which); the box check subtracts them from its
    bounds, where the sign of a zero changes no result."""
    from riso_control.safety import _bounds

    got = np.array(_bounds(points.tolist()))
    want = np.concatenate([np.maximum.reduce(points, axis=0), np.minimum.reduce(points, axis=0)])
    np.testing.assert_array_equal(got, want)


@given(any_float)
def test_finite_is_math_isfinite(x: float) -> None:
    import math

    from riso_control._floats import finite

    assert finite(x) is math.isfinite(x)
