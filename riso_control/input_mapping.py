"""The one mapping from a gamepad snapshot to an operator command.

The browser console and the local gamepad driver both produce W3C Gamepad "standard" snapshots
(4 axes, 17 buttons); this module is the only place that gives them meaning, so that a participant
drives the robot the same way whichever device they hold.

Standard layout (W3C Gamepad, "Remapping"): axes 0/1 left stick x/y, 2/3 right stick x/y (y is
+1 when pushed down/toward the operator); buttons 0 A, 1 B, 2 X, 3 Y, 4 LB, 5 RB, 6 LT, 7 RT,
8 Back, 9 Start, 10/11 stick presses, 12-15 d-pad up/down/left/right, 16 Home.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from riso_control import _native
from riso_control._floats import frozen3

FloatArray = npt.NDArray[np.float64]

N_AXES = 4
N_BUTTONS = 17
BUTTON_A, BUTTON_B, BUTTON_X, BUTTON_Y = 0, 1, 2, 3
BUTTON_LB, BUTTON_RB, BUTTON_LT, BUTTON_RT = 4, 5, 6, 7
BUTTON_BACK, BUTTON_START = 8, 9


_RELEASED = (0.0,) * N_BUTTONS


class SnapshotError(ValueError):
    """A gamepad snapshot is malformed: wrong counts, non-numbers, or values out of range."""


@dataclass(frozen=True, init=False)
class GamepadSnapshot:
    """One W3C standard-layout gamepad reading."""

    axes: tuple[float, ...]
    buttons: tuple[float, ...]
    #: Presses (rising edges) per button since the previous snapshot applied, counted by the
    #: source itself, or ``None`` when the source reports levels only. A press and release
    #: that both fall between two snapshots leave ``buttons`` unchanged; the count keeps them,
    #: so a tap is one step however late or sparse the snapshots arrive.
    presses: tuple[int, ...] | None = None

    # An explicit __init__ (the dataclass's own is not generated): compiled, it sets the fields
    # directly, where the generated one stays interpreted (riso_control/_native.py).
    def __init__(
        self,
        axes: tuple[float, ...],
        buttons: tuple[float, ...],
        presses: tuple[int, ...] | None = None,
    ) -> None:
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "buttons", buttons)
        object.__setattr__(self, "presses", presses)

    @staticmethod
    def neutral() -> GamepadSnapshot:
        return GamepadSnapshot((0.0,) * N_AXES, (0.0,) * N_BUTTONS)

    @staticmethod
    def parse(
        axes: Sequence[object],
        buttons: Sequence[object],
        presses: Sequence[object] | None = None,
    ) -> GamepadSnapshot:
        """Validate raw values; raise ``SnapshotError`` (and change nothing) on bad input.

        Args:
            axes: 4 stick values in -1..1.
            buttons: 17 button values in 0..1.
            presses: optional 17 non-negative integer press counts (see ``presses``).
        """
        if len(axes) != N_AXES or len(buttons) != N_BUTTONS:
            raise SnapshotError(f"need {N_AXES} axes and {N_BUTTONS} buttons")
        out_axes: list[float] = []
        for v in axes:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise SnapshotError("axes must be finite numbers")
            if not -1.0 <= v <= 1.0:
                raise SnapshotError("axes must be in -1..1")
            out_axes.append(float(v))
        out_buttons: list[float] = []
        for v in buttons:
            if isinstance(v, bool):
                v = float(v)
            if not isinstance(v, int | float) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
                raise SnapshotError("buttons must be numbers in 0..1")
            out_buttons.append(float(v))
        out_presses: tuple[int, ...] | None = None
        if presses is not None:
            if len(presses) != N_BUTTONS:
                raise SnapshotError(f"need {N_BUTTONS} press counts")
            counts: list[int] = []
            for v in presses:
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise SnapshotError("press counts must be non-negative integers")
                counts.append(v)
            out_presses = tuple(counts)
        return GamepadSnapshot(tuple(out_axes), tuple(out_buttons), out_presses)


@dataclass(frozen=True, init=False)
class OperatorCommand:
    """What the operator asks for in one tick, in SI units (psi for pressure)."""

    #: Commanded end-effector velocity [m/s], base frame.
    velocity_mps: FloatArray
    #: Any stick outside the deadband: the operator is giving input (the paper's input time).
    active: bool
    d_force_n: float = 0.0
    d_pressure_psi: float = 0.0
    close: bool = False
    open: bool = False
    estop: bool = False
    #: The operator's console is connected and this input is fresh. A released stick is fresh
    #: input of zero (the robot may keep assisting); stale or missing input is not (``idle``).
    fresh: bool = True

    # An explicit __init__ (the dataclass's own is not generated): compiled, it sets the fields
    # directly, where the generated one stays interpreted (riso_control/_native.py).
    def __init__(
        self,
        velocity_mps: FloatArray,
        active: bool,
        d_force_n: float = 0.0,
        d_pressure_psi: float = 0.0,
        close: bool = False,
        open: bool = False,
        estop: bool = False,
        fresh: bool = True,
    ) -> None:
        object.__setattr__(self, "velocity_mps", velocity_mps)
        object.__setattr__(self, "active", active)
        object.__setattr__(self, "d_force_n", d_force_n)
        object.__setattr__(self, "d_pressure_psi", d_pressure_psi)
        object.__setattr__(self, "close", close)
        object.__setattr__(self, "open", open)
        object.__setattr__(self, "estop", estop)
        object.__setattr__(self, "fresh", fresh)

    @staticmethod
    def idle() -> OperatorCommand:
        """No live input (stale, hidden tab, lost pad): everything holds still."""
        return OperatorCommand(np.zeros(3), False, fresh=False)


@dataclass(frozen=True)
class InputMapping:
    """Configurable mapping; every field has a unit.

    ``max_speed_mps`` is the speed at full stick; ``deadband`` the stick magnitude below which
    nothing moves (and no input time counts); bumpers step the pad pressure by
    ``pressure_step_psi`` per press (LB down toward grip, RB up toward release, as in the paper);
    triggers change the grip force at up to ``force_rate_nps`` when fully pressed.
    """

    max_speed_mps: float = 0.15
    vertical_speed_mps: float = 0.10
    deadband: float = 0.12
    pressure_step_psi: float = 2.0
    force_rate_nps: float = 40.0
    press_threshold: float = 0.5

    def _shape(self, v: float) -> float:
        # Rescale beyond the deadband so motion starts smoothly from zero at its edge.
        mag = abs(v)
        if mag <= self.deadband:
            return 0.0
        return math.copysign((mag - self.deadband) / (1.0 - self.deadband), v)

    def map(
        self, snap: GamepadSnapshot, previous: GamepadSnapshot | None, dt_s: float
    ) -> OperatorCommand:
        """Turn a snapshot into a command. Buttons act on the press (edge), sticks continuously.

        When the snapshot carries ``presses`` (the browser console latches every edge between
        its sends), those counts are the presses: n bumper taps step the pressure n times even
        if they all fell between two snapshots. Otherwise a press is a level crossing the
        threshold since ``previous`` (the local gamepad driver, read every tick).

        Args:
            snap: this tick's snapshot.
            previous: the snapshot applied at the tick before (None at start).
            dt_s: the tick's period, for the continuous grip-force change.
        """
        ax = snap.axes
        lx, ly, ry = self._shape(ax[0]), self._shape(ax[1]), self._shape(ax[3])
        # Left stick forward (y = −1) moves +x; stick right (x = +1) moves −y (y points left).
        velocity = frozen3(
            -ly * self.max_speed_mps, -lx * self.max_speed_mps, -ry * self.vertical_speed_mps
        )
        active = lx != 0.0 or ly != 0.0 or ry != 0.0
        b = snap.buttons
        counts = snap.presses
        thr = self.press_threshold
        if counts is not None:
            n_rb, n_lb = counts[BUTTON_RB], counts[BUTTON_LB]
            n_a, n_b, n_start = counts[BUTTON_A], counts[BUTTON_B], counts[BUTTON_START]
        else:
            # A press is a level crossing the threshold since the previous snapshot.
            prev = previous.buttons if previous is not None else _RELEASED
            n_rb = int(b[BUTTON_RB] >= thr and prev[BUTTON_RB] < thr)
            n_lb = int(b[BUTTON_LB] >= thr and prev[BUTTON_LB] < thr)
            n_a = int(b[BUTTON_A] >= thr and prev[BUTTON_A] < thr)
            n_b = int(b[BUTTON_B] >= thr and prev[BUTTON_B] < thr)
            n_start = int(b[BUTTON_START] >= thr and prev[BUTTON_START] < thr)
        d_pressure = (n_rb - n_lb) * self.pressure_step_psi
        d_force = (b[BUTTON_RT] - b[BUTTON_LT]) * self.force_rate_nps * dt_s
        return OperatorCommand(
            velocity_mps=velocity,
            active=active,
            d_force_n=d_force,
            d_pressure_psi=d_pressure,
            close=n_a > 0,
            open=n_b > 0,
            # Held or tapped: a Start tap shorter than the send period still stops the arm.
            estop=b[BUTTON_START] >= thr or n_start > 0,
        )


# Compiled (riso_control/_native.py), these need their own pickling.
_native.pickle_by_fields(GamepadSnapshot, OperatorCommand, InputMapping)
