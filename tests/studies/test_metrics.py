"""The paper's run metrics on trajectories whose answers are known by hand."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from studies.metrics import MetricsAccumulator, run_metrics, segment_metrics


def straight_move(
    n_samples: int = 301, length_m: float = 0.3, duration_s: float = 3.0
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """A constant-speed move along x, starting at (0.4, 0, 0.2) m."""
    t_s = np.linspace(0.0, duration_s, n_samples)
    ee_m = np.zeros((n_samples, 3))
    ee_m[:, 0] = 0.4 + np.linspace(0.0, length_m, n_samples)
    ee_m[:, 2] = 0.2
    return t_s, ee_m


def test_straight_move_above_table_is_its_length_per_object() -> None:
    t_s, ee_m = straight_move()
    ones = np.ones(t_s.shape, dtype=bool)
    values = run_metrics(
        t_s=t_s, ee_m=ee_m, input_active=ones, over_table=ones, n_objects=3, n_success=2
    )
    assert values.grasp_distance_m == pytest.approx(0.3 / 3)
    assert values.grasp_time_s == pytest.approx(3.0 / 3)
    assert values.input_time_s == pytest.approx(3.0 / 3)
    assert values.success == pytest.approx(2 / 3)


def test_time_over_the_bin_does_not_count() -> None:
    # Out 0.3 m over the table in 3 s, then 2 s and 0.5 m over the bin, then back over the table.
    t_s = np.array([0.0, 3.0, 5.0, 6.0])
    ee_m = np.array([[0.0, 0.0, 0.2], [0.3, 0.0, 0.2], [0.3, 0.5, 0.2], [0.3, 0.5, 0.4]])
    over_table = np.array([True, False, True, True])
    active = np.ones(4, dtype=bool)
    values = run_metrics(
        t_s=t_s, ee_m=ee_m, input_active=active, over_table=over_table, n_objects=1, n_success=1
    )
    # Intervals 0→1 (3 s, 0.3 m) and 2→3 (1 s, 0.2 m) count; 1→2 starts over the bin.
    assert values.grasp_time_s == pytest.approx(4.0)
    assert values.grasp_distance_m == pytest.approx(0.5)
    assert values.input_time_s == pytest.approx(4.0)


def test_samples_without_input_add_no_input_time() -> None:
    t_s, ee_m = straight_move(n_samples=11, duration_s=10.0)
    over_table = np.ones(11, dtype=bool)
    active = np.zeros(11, dtype=bool)
    active[2:5] = True  # Opens the intervals 2→3, 3→4, 4→5: three seconds.
    values = run_metrics(
        t_s=t_s, ee_m=ee_m, input_active=active, over_table=over_table, n_objects=2, n_success=0
    )
    assert values.input_time_s == pytest.approx(3.0 / 2)
    assert values.grasp_time_s == pytest.approx(10.0 / 2)
    # The arm's path length does not depend on whether the operator is pushing.
    assert values.grasp_distance_m == pytest.approx(0.3 / 2)


def test_input_outside_the_table_is_not_input_time() -> None:
    t_s, ee_m = straight_move(n_samples=5, duration_s=4.0)
    values = segment_metrics(
        t_s=t_s,
        ee_m=ee_m,
        input_active=np.ones(5, dtype=bool),
        over_table=np.zeros(5, dtype=bool),
    )
    assert values.input_time_s == 0.0
    assert values.duration_s == 0.0
    assert values.distance_m == 0.0


def test_trial_segments_add_up_to_the_run() -> None:
    t_s, ee_m = straight_move(n_samples=31)
    rng = np.random.default_rng(3)
    active = rng.random(31) < 0.5
    over = rng.random(31) < 0.7
    whole = segment_metrics(t_s=t_s, ee_m=ee_m, input_active=active, over_table=over)
    # Trials share their boundary sample, as segment_metrics' docstring prescribes.
    parts = [
        segment_metrics(
            t_s=t_s[a : b + 1],
            ee_m=ee_m[a : b + 1],
            input_active=active[a : b + 1],
            over_table=over[a : b + 1],
        )
        for a, b in ((0, 10), (10, 22), (22, 30))
    ]
    assert sum(p.duration_s for p in parts) == pytest.approx(whole.duration_s)
    assert sum(p.distance_m for p in parts) == pytest.approx(whole.distance_m)
    assert sum(p.input_time_s for p in parts) == pytest.approx(whole.input_time_s)


def test_a_single_sample_has_zero_metrics() -> None:
    values = run_metrics(
        t_s=[1.0],
        ee_m=[[0.0, 0.0, 0.0]],
        input_active=[True],
        over_table=[True],
        n_objects=15,
        n_success=0,
    )
    assert (values.grasp_time_s, values.grasp_distance_m, values.input_time_s) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"t_s": np.array([0.0, 2.0, 1.0])}, "non-decreasing"),
        ({"ee_m": np.zeros((3, 2))}, "ee_m must have shape"),
        ({"over_table": np.ones(4, dtype=bool)}, "over_table must have shape"),
        ({"input_active": np.array([0.2, 0.0, 1.0])}, "input_active must be boolean"),
        ({"t_s": np.array([0.0, np.nan, 1.0])}, "finite"),
        ({"n_objects": 0}, "n_objects must be at least 1"),
        ({"n_success": 4}, "n_success must be in"),
    ],
)
def test_malformed_input_is_a_clear_value_error(change: dict[str, object], message: str) -> None:
    kwargs: dict[str, object] = {
        "t_s": np.array([0.0, 1.0, 2.0]),
        "ee_m": np.zeros((3, 3)),
        "input_active": np.ones(3, dtype=bool),
        "over_table": np.ones(3, dtype=bool),
        "n_objects": 3,
        "n_success": 1,
    }
    kwargs.update(change)
    with pytest.raises(ValueError, match=message):
        run_metrics(**kwargs)  # type: ignore[arg-type]


def test_accumulator_agrees_with_run_metrics() -> None:
    rng = np.random.default_rng(7)
    n_samples = 2000
    t_s = np.cumsum(rng.uniform(0.005, 0.015, n_samples))
    ee_m = np.cumsum(rng.normal(0.0, 0.002, (n_samples, 3)), axis=0)
    active = rng.random(n_samples) < 0.6
    over = rng.random(n_samples) < 0.8
    accumulator = MetricsAccumulator()
    for i in range(n_samples):
        accumulator.add(float(t_s[i]), ee_m[i], bool(active[i]), bool(over[i]))
    streamed = accumulator.result(n_objects=15, n_success=11)
    batch = run_metrics(
        t_s=t_s, ee_m=ee_m, input_active=active, over_table=over, n_objects=15, n_success=11
    )
    assert accumulator.n_samples == n_samples
    assert streamed.success == batch.success
    assert streamed.grasp_time_s == pytest.approx(batch.grasp_time_s, rel=1e-9)
    assert streamed.grasp_distance_m == pytest.approx(batch.grasp_distance_m, rel=1e-9)
    assert streamed.input_time_s == pytest.approx(batch.input_time_s, rel=1e-9)
    assert batch.grasp_time_s > 0.0  # The comparison above is not of two zeros.


def test_accumulator_rejects_time_going_backwards_and_keeps_its_totals() -> None:
    accumulator = MetricsAccumulator()
    accumulator.add(0.0, [0.0, 0.0, 0.0], True, True)
    accumulator.add(1.0, [0.1, 0.0, 0.0], True, True)
    with pytest.raises(ValueError, match="non-decreasing"):
        accumulator.add(0.5, [0.2, 0.0, 0.0], True, True)
    with pytest.raises(ValueError, match="shape"):
        accumulator.add(2.0, [0.2, 0.0], True, True)
    accumulator.add(2.0, [0.2, 0.0, 0.0], True, True)
    totals = accumulator.totals()
    assert totals.duration_s == pytest.approx(2.0)
    assert totals.distance_m == pytest.approx(0.2)


@st.composite
def trajectories(
    draw: st.DrawFn,
) -> tuple[
    npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.bool_], npt.NDArray[np.bool_]
]:
    n_samples = draw(st.integers(min_value=0, max_value=60))
    dt_s = draw(
        hnp.arrays(np.float64, n_samples, elements=st.floats(0.0, 1.0, allow_subnormal=False))
    )
    ee_m = draw(
        hnp.arrays(np.float64, (n_samples, 3), elements=st.floats(-2.0, 2.0, allow_subnormal=False))
    )
    active = draw(hnp.arrays(np.bool_, n_samples))
    over = draw(hnp.arrays(np.bool_, n_samples))
    return np.cumsum(dt_s), ee_m, active, over


@settings(max_examples=200, deadline=None)
@given(trajectory=trajectories(), n_objects=st.integers(1, 20))
def test_metrics_are_non_negative_and_input_time_never_exceeds_grasp_time(
    trajectory: tuple[
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
    ],
    n_objects: int,
) -> None:
    t_s, ee_m, active, over = trajectory
    values = run_metrics(
        t_s=t_s,
        ee_m=ee_m,
        input_active=active,
        over_table=over,
        n_objects=n_objects,
        n_success=0,
    )
    assert values.grasp_time_s >= 0.0
    assert values.grasp_distance_m >= 0.0
    assert values.input_time_s >= 0.0
    assert values.grasp_time_s >= values.input_time_s
    total_s = float(t_s[-1] - t_s[0]) if t_s.size else 0.0
    assert values.grasp_time_s * n_objects <= total_s + 1e-9
    assert all(math.isfinite(v) for v in (values.grasp_time_s, values.grasp_distance_m))
