"""The simulated operator drives like a person: bursts, pauses, hands off while the robot helps."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from riso_control import input_mapping as im
from studies.calibration import StickLog, teleop_stats
from studies.participants import Population, SimulatedOperator, draw_skill
from studies.protocol import load_protocol
from studies.runner import simulate_run


def _operator(seed: int = 0) -> SimulatedOperator:
    skill = draw_skill(np.random.default_rng(seed), Population())
    return SimulatedOperator(skill, {}, np.random.default_rng(seed + 1))


def test_participants_differ_and_a_seed_gives_the_same_participant() -> None:
    pop = Population()
    a = draw_skill(np.random.default_rng(1), pop)
    b = draw_skill(np.random.default_rng(1), pop)
    c = draw_skill(np.random.default_rng(2), pop)
    assert a == b
    assert a != c
    gains = [draw_skill(np.random.default_rng(i), pop).gain_per_m for i in range(50)]
    # Spread around the population's central value, log-normally.
    assert np.median(gains) == pytest.approx(pop.gain_per_m, rel=0.15)
    assert np.std(np.log(gains)) == pytest.approx(pop.between_sd, rel=0.3)


def test_the_hand_pushes_in_a_burst_then_lets_go() -> None:
    op = _operator()
    err = np.array([0.2, 0.0, 0.0])
    dt = 1 / 60
    sticks = [op._stick_toward(err, dt, i * dt) for i in range(600)]
    active = [bool(np.any(s != 0.0)) for s in sticks]
    assert any(active) and not all(active)
    # Only the axis with an error is pushed, never beyond full deflection.
    assert all(s[1] == 0.0 and s[2] == 0.0 for s in sticks)
    assert max(abs(s[0]) for s in sticks) <= 1.0
    # Several separate pushes over ten seconds (the error never shrinks here).
    starts = sum(1 for p, q in itertools.pairwise(active) if q and not p)
    assert starts >= 3


def test_no_push_when_the_error_is_within_the_threshold() -> None:
    op = _operator()
    small = np.full(3, 0.5 * op.skill.tolerance_m)
    assert not any(np.any(op._stick_toward(small, 1 / 60, i / 60) != 0.0) for i in range(200))


def test_hands_off_while_the_robot_takes_the_frame_where_the_operator_wants() -> None:
    err = np.array([0.1, 0.05, 0.0])
    helped = _operator()
    helped._seen_vel = list(0.05 * err / np.linalg.norm(err))
    assert not any(np.any(helped._stick_toward(err, 1 / 60, i / 60) != 0.0) for i in range(120))
    # The robot moving the wrong way: the operator corrects.
    wrong = _operator()
    wrong._seen_vel = [-0.05, 0.0, 0.0]
    assert any(np.any(wrong._stick_toward(err, 1 / 60, i / 60) != 0.0) for i in range(120))


def test_a_look_between_pushes_ends_when_the_robot_takes_the_hand_away() -> None:
    """A pause drawn from people driving a still robot must not outlast the robot driving the
    hand away from where the operator wants it (shared control toward another object)."""
    dt = 1 / 60
    op = _operator()
    err = np.array([0.05, 0.0, 0.0])
    # The operator is in a long look, its last push long past.
    op._last_push_t = -10.0
    op._pause_end_t = 8.0
    assert not np.any(op._stick_toward(err, dt, 0.0) != 0.0)
    # The hand moves away at 5 cm/s: the error grows each look.
    op._seen_vel = [-0.05, 0.0, 0.0]
    pushed_at = None
    for i in range(1, 240):
        grown = err + np.array([0.05 * i * dt, 0.0, 0.0])
        if np.any(op._stick_toward(grown, dt, i * dt) != 0.0):
            pushed_at = i * dt
            break
    # It corrects as soon as the error has grown past its threshold, long before the look ends.
    assert pushed_at is not None and pushed_at < 1.0
    # A hand that stands still (teleoperation) leaves the look alone, even with a large error.
    still = _operator()
    still._last_push_t, still._pause_end_t = -10.0, 8.0
    assert not any(
        np.any(still._stick_toward(err * (1 + i), dt, i * dt) != 0.0) for i in range(240)
    )


def test_the_stick_drifts_under_a_thumb_on_a_bumper() -> None:
    op = _operator(3)
    drifts = []
    for _ in range(40):
        op._button, op._gap_ticks = None, 0
        op._press(im.BUTTON_LB)
        drifts.append(list(op._drift))
    d = np.array(drifts)
    # LB shares the left hand with the x/y stick; the right stick (z) stays still.
    assert np.std(d[:, 0]) > 0.02 and np.std(d[:, 1]) > 0.02
    assert np.all(d[:, 2] == 0.0)


def test_a_human_run_looks_like_bursts_and_pauses() -> None:
    """A minute of a Human run: pushes of part of a second, often on one axis, with pauses.

    One participant's minute varies a lot (the fit's medians are over whole runs), so the bounds
    are what no person's minute would break: never pushing, never letting go, always all axes.
    """
    protocol = load_protocol()
    skill = draw_skill(np.random.default_rng(5), protocol.population())
    log_ = StickLog()
    simulate_run(protocol, "human", skill, 11, on_tick=log_, max_sim_time_s=60.0)
    s = teleop_stats(log_.t_s, log_.axes, log_.ee_m)
    assert 0.15 < s.active_share < 0.85
    assert s.single_axis_share > 0.2
    assert s.all_three_share < 0.4
    assert 0.1 < s.burst_median_s < 2.0
    assert s.pause_median_s > 0.1
    assert 5.0 < s.bursts_per_min < 80.0
