"""The one input mapping: press counts from the console, level edges from the local pad."""

from __future__ import annotations

import pytest

from riso_control.input_mapping import (
    BUTTON_A,
    BUTTON_LB,
    BUTTON_RB,
    BUTTON_START,
    N_AXES,
    N_BUTTONS,
    GamepadSnapshot,
    InputMapping,
    SnapshotError,
)

NEUTRAL = (0.0,) * N_AXES


def _counts(**by_button: int) -> tuple[int, ...]:
    index = {"a": BUTTON_A, "lb": BUTTON_LB, "rb": BUTTON_RB, "start": BUTTON_START}
    out = [0] * N_BUTTONS
    for name, n in by_button.items():
        out[index[name]] = n
    return tuple(out)


def test_press_counts_step_the_pressure_once_per_press_with_no_level_showing() -> None:
    mapping = InputMapping()
    released = (0.0,) * N_BUTTONS
    snap = GamepadSnapshot(NEUTRAL, released, _counts(lb=3))
    cmd = mapping.map(snap, GamepadSnapshot.neutral(), 0.01)
    assert cmd.d_pressure_psi == pytest.approx(-3 * mapping.pressure_step_psi)
    both = mapping.map(GamepadSnapshot(NEUTRAL, released, _counts(lb=1, rb=2)), None, 0.01)
    assert both.d_pressure_psi == pytest.approx(mapping.pressure_step_psi)


def test_with_counts_a_held_button_is_not_pressed_again() -> None:
    mapping = InputMapping()
    held = tuple(1.0 if i == BUTTON_A else 0.0 for i in range(N_BUTTONS))
    cmd = mapping.map(GamepadSnapshot(NEUTRAL, held, _counts()), GamepadSnapshot.neutral(), 0.01)
    assert not cmd.close


def test_a_start_tap_between_snapshots_still_stops_the_arm() -> None:
    cmd = InputMapping().map(
        GamepadSnapshot(NEUTRAL, (0.0,) * N_BUTTONS, _counts(start=1)), None, 0.01
    )
    assert cmd.estop


def test_without_counts_a_press_is_a_level_edge() -> None:
    mapping = InputMapping()
    lb = tuple(1.0 if i == BUTTON_LB else 0.0 for i in range(N_BUTTONS))
    first = mapping.map(GamepadSnapshot(NEUTRAL, lb), GamepadSnapshot.neutral(), 0.01)
    again = mapping.map(GamepadSnapshot(NEUTRAL, lb), GamepadSnapshot(NEUTRAL, lb), 0.01)
    assert first.d_pressure_psi == -mapping.pressure_step_psi and again.d_pressure_psi == 0.0


@pytest.mark.parametrize(
    "presses", [[0] * 16, [0] * 18, [-1] + [0] * 16, [True] + [0] * 16, [0.5] + [0] * 16]
)
def test_bad_press_counts_are_refused(presses: list[object]) -> None:
    with pytest.raises(SnapshotError):
        GamepadSnapshot.parse(list(NEUTRAL), [0.0] * N_BUTTONS, presses)
