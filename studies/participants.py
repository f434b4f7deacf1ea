"""Simulated participants: teleoperators that drive the joystick the way people do.

A simulated operator sees the scene (with a reaction delay and imperfect perception, depth worst),
chooses its next object, intends the protocol's grasp for it, and moves the chosen grasp frame
there through the same W3C snapshot and input mapping a real gamepad uses. Its hand works in
*bursts*: it looks, judges the error it perceives, pushes one stick axis (sometimes two or three)
for a short, variable time with a partial or full deflection, lets go, and looks again. It reads
what the robot does: while the grasp frame is already moving toward where it wants it (under
shared control the robot acts on its own), it keeps its hands off and only corrects once the error
it sees exceeds its threshold and is not shrinking. While a thumb presses a bumper, the stick under
it drifts. It presses the bumpers one press at a time to step the pad pressure, preloads a pad
before it switches it, closes and opens the fingers with A and B, retries an attempt that did not
lift and gives up after a while. It never decides whether a grasp works: the simulator's physics
does.

Skill parameters are drawn per participant around a *population* (`Population`), whose central
values are fitted to people's joystick statistics and the paper's Human-condition success by
``riso calibrate-operator`` (see ``studies/calibration.py``) and frozen in
``studies/riso_2023/operator_model.json``. Nothing is fitted to the Shared condition.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, fields, replace
from enum import Enum, auto
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from riso_control import _native
from riso_control import input_mapping as im
from riso_control._floats import ZERO3, frozen3
from riso_control.catalog import ObjectSpec
from riso_control.input_mapping import GamepadSnapshot
from riso_control.records import ObjectView
from riso_control.scene import SceneGeometry
from riso_control.sim.world import Simulator
from riso_control.station import Station

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Skill:
    """One participant's motor and perceptual skill. Lengths in metres, times in seconds."""

    reaction_delay_s: float
    #: Stick deflection per metre of remaining error (a proportional hand).
    gain_per_m: float
    #: Standard deviation of the stick's motor noise (correlated over ``noise_tau_s``).
    motor_noise: float
    noise_tau_s: float
    #: Per-attempt error in the perceived object position: across (y) and in depth (x).
    perception_y_sd_m: float
    perception_x_sd_m: float
    #: Systematic error in judging heights.
    depth_bias_m: float
    #: When the operator deems the gripper "there".
    tolerance_m: float
    #: How far the operator presses a pad into an object before switching it.
    preload_m: float
    press_interval_s: float
    cruise_height_m: float
    attempts: int
    #: The smallest push beyond the deadband a person makes to finish a move.
    min_push: float = 0.2
    #: How long the operator tries to get hold of one object before giving up on it [s].
    patience_s: float = 45.0
    #: Median length of one push on the sticks, and the log-normal spread of its length [s].
    burst_median_s: float = 0.4
    burst_sigma: float = 1.0
    #: Median look-and-judge pause between pushes, and its log-normal spread [s].
    pause_median_s: float = 0.4
    pause_sigma: float = 1.0
    #: Chance of pushing a further axis in the same burst when that axis's error is also large.
    extra_axis_p: float = 0.3
    #: Chance that a push goes to full deflection when the error calls for it; otherwise the hand
    #: stops at ``partial_push`` (people often drive at part deflection).
    full_push_p: float = 0.5
    partial_push: float = 0.6
    #: Standard deviation of the stick drift while a thumb presses a bumper (0-1 stick units).
    drift_sd: float = 0.1
    #: The operator keeps its hands off while the frame moves toward its goal at least this fast
    #: [m/s] and within ``trust_angle_rad`` of the direction it wants.
    trust_speed_mps: float = 0.02
    trust_angle_rad: float = 0.6


#: The :class:`Population` fields that ``riso calibrate-operator`` fits (a module constant: a
#: compiled dataclass, riso_control/_native.py, would take a class constant for a field).
FITTED: tuple[str, ...] = (
    "burst_median_s",
    "pause_median_s",
    "gain_per_m",
    "extra_axis_p",
    "full_push_p",
    "perception_scale",
)


@dataclass(frozen=True)
class Population:
    """The central values of the participants' skill, and how much participants differ.

    The first six fields are the model's free parameters, fitted on the Human condition by
    ``riso calibrate-operator``; ``perception_scale`` multiplies every perception error. The
    rest are ours (see each comment), fixed because the Human data cannot identify them.
    """

    #: Defaults are our prior guesses (the fit's starting point), not fitted values.
    burst_median_s: float = 0.4
    pause_median_s: float = 0.3
    gain_per_m: float = 12.0
    extra_axis_p: float = 0.5
    full_push_p: float = 0.5
    perception_scale: float = 1.0
    #: Ours, from the data: the spread of burst and pause lengths (log-normal σ). The data give
    #: medians, not the tails, but imply the means: active share × 60 / bursts per minute
    #: = 1.28 s per burst against a 0.4 s median, (1 − 0.49) × 60 / 23 = 1.33 s per pause
    #: against 0.4 s; mean/median = exp(σ²/2) ≈ 3.2 gives σ ≈ 1.5.
    burst_sigma: float = 1.5
    pause_sigma: float = 1.5
    #: Ours: how much one participant's parameters differ from the population's central value
    #: (log-normal σ, about ±25 %), an assumption about a novice cohort.
    between_sd: float = 0.25
    #: Ours: the stick drift under a thumb pressing a bumper; not in the data (they do not say
    #: which samples had a bumper pressed).
    drift_sd: float = 0.1
    #: Ours: when the operator trusts the robot's own motion. Not identifiable from Human data
    #: (the robot never moves on its own there); chosen, not tuned: 2 cm/s is clearly visible
    #: motion, 0.6 rad ≈ 35° is "heading roughly where I want".
    trust_speed_mps: float = 0.02
    trust_angle_rad: float = 0.6

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @staticmethod
    def from_dict(data: dict[str, Any]) -> Population:
        known = {f.name for f in fields(Population)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"operator model: unknown population parameters {sorted(unknown)}")
        values = {k: float(v) for k, v in data.items()}
        pop = replace(Population(), **values)
        pop.validate()
        return pop

    def validate(self) -> None:
        positive = ("burst_median_s", "pause_median_s", "gain_per_m", "perception_scale")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"operator model: {name} must be > 0")
        for name in ("extra_axis_p", "full_push_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"operator model: {name} must be in [0, 1]")


OPERATOR_MODEL_FILE = "riso_2023/operator_model.json"


def load_population(path: str | Path | None = None) -> Population:
    """The population of an operator-model file (default: the committed riso-2023 fit).

    Raises:
        ValueError: the file is malformed or its parameters are out of range.
    """
    if path is None:
        return _default_population()
    return _population_from_text(Path(path).read_text("utf-8"))


@cache
def _default_population() -> Population:
    text = resources.files("studies").joinpath(OPERATOR_MODEL_FILE).read_text("utf-8")
    return _population_from_text(text)


def _population_from_text(text: str) -> Population:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"operator model is not valid JSON: {exc}") from exc
    params = data.get("population") if isinstance(data, dict) else None
    if not isinstance(params, dict):
        raise ValueError("operator model: needs a 'population' object")
    return Population.from_dict(params)


def draw_skill(rng: np.random.Generator, population: Population | None = None) -> Skill:
    """Draw a participant around ``population`` (default: the committed riso-2023 fit).

    Ranges of the parameters that are not fitted are our assumptions about novice gamepad
    operators; the fitted ones vary log-normally by ``population.between_sd``.
    """
    pop = population if population is not None else load_population()

    def around(centre: float) -> float:
        return centre * float(np.exp(rng.normal(0.0, pop.between_sd)))

    ps = pop.perception_scale
    return Skill(
        reaction_delay_s=float(rng.uniform(0.15, 0.35)),
        gain_per_m=around(pop.gain_per_m),
        motor_noise=float(rng.uniform(0.03, 0.12)),
        noise_tau_s=float(rng.uniform(0.2, 0.5)),
        perception_y_sd_m=ps * float(rng.uniform(0.002, 0.008)),
        perception_x_sd_m=ps * float(rng.uniform(0.004, 0.016)),
        depth_bias_m=ps * float(rng.normal(0.0, 0.002)),
        tolerance_m=float(rng.uniform(0.003, 0.008)),
        preload_m=float(rng.uniform(0.0015, 0.005)),
        press_interval_s=float(rng.uniform(0.12, 0.30)),
        cruise_height_m=float(rng.uniform(0.06, 0.12)),
        attempts=int(rng.integers(2, 4)),
        min_push=float(rng.uniform(0.12, 0.3)),
        patience_s=float(rng.uniform(40.0, 60.0)),
        burst_median_s=around(pop.burst_median_s),
        burst_sigma=pop.burst_sigma,
        pause_median_s=around(pop.pause_median_s),
        pause_sigma=pop.pause_sigma,
        extra_axis_p=min(1.0, around(pop.extra_axis_p)),
        full_push_p=min(1.0, around(pop.full_push_p)),
        partial_push=float(rng.uniform(0.4, 0.75)),
        drift_sd=pop.drift_sd,
        trust_speed_mps=pop.trust_speed_mps,
        trust_angle_rad=pop.trust_angle_rad,
    )


def _all_within(values: FloatArray, bounds: FloatArray | float) -> bool:
    """``np.all(np.abs(values) < bounds)``, in plain floats.

    The simulated operator asks this of a 2- or 3-vector at every snapshot; numpy's reductions
    cost far more than the comparisons on so few numbers. NaN is never within, as in numpy.
    """
    # (Typed lists: .tolist() is Any to mypyc, which would box every comparison.)
    limits: list[float] = (
        bounds.tolist() if isinstance(bounds, np.ndarray) else [bounds] * len(values)
    )
    vals: list[float] = values.tolist()
    if len(vals) != len(limits):
        raise ValueError(f"{len(vals)} values against {len(limits)} bounds")
    return all(abs(vals[k]) < limits[k] for k in range(len(vals)))


class Phase(Enum):
    CHOOSE = auto()
    OPEN_FINGERS = auto()
    APPROACH = auto()
    DESCEND = auto()
    SWITCH_ON = auto()
    CLOSE = auto()
    LIFT = auto()
    TRANSPORT = auto()
    RELEASE = auto()
    SWITCH_OFF = auto()
    SETTLE = auto()
    DONE = auto()


class SimulatedOperator:
    """Produces one gamepad snapshot per tick for a station whose backend is the simulator."""

    def __init__(
        self,
        skill: Skill,
        grasps: dict[str, str],
        rng: np.random.Generator,
        *,
        scene: SceneGeometry = SceneGeometry(),
        mapping: im.InputMapping | None = None,
        snapshot_hz: float = 60.0,
    ) -> None:
        self.skill = skill
        self.snapshot_hz = snapshot_hz
        self.grasps = grasps
        self.rng = rng
        self.scene = scene
        self.mapping = mapping or im.InputMapping()
        self.phase = Phase.CHOOSE
        self._history: deque[tuple[float, FloatArray]] = deque()
        self._noise = [0.0, 0.0, 0.0]
        self._target_obj: ObjectView | None = None
        self._frame = 0
        self._perceived = np.zeros(3)
        self._attempt = 0
        self._phase_t0 = 0.0
        self._button: int | None = None
        self._button_ticks = 0
        self._gap_ticks = 0
        self._stall_ref_z = math.inf
        self._integral = [0.0, 0.0, 0.0]
        self._extra_preload_m = 0.0
        self._switched_pad = False
        self._attempted: set[str] = set()
        #: Objects put off because another object was in the hand's way.
        self._deferred: set[str] = set()
        self._last_width = 0.0
        self._pressed_close = False
        self._clearance_z = 0.0
        self._object_t0 = 0.0
        self._last_snapshot: GamepadSnapshot | None = None
        self._next_snapshot_t = 0.0
        self._burst_axes: tuple[int, ...] = ()
        self._burst_end_t = 0.0
        self._burst_cap = 1.0
        self._pause_end_t = 0.0
        #: The error (per axis, absolute) the operator saw when its current pause began; None
        #: outside a pause or before its first look.
        self._pause_ref_err: list[float] | None = None
        self._seen_prev: tuple[float, list[float]] | None = None
        self._seen_vel = [0.0, 0.0, 0.0]
        self._drift = [0.0, 0.0, 0.0]
        self._push_down_s = 0.0
        self._last_push_t = -math.inf
        self._specs: dict[str, ObjectSpec] = {}  # filled on first sight of the simulator
        self.gave_up: list[str] = []

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    # --- perception ----------------------------------------------------------------------------
    def _sim(self, station: Station) -> Simulator:
        sim = getattr(station.backend, "sim", None)
        if not isinstance(sim, Simulator):
            raise TypeError("a simulated operator needs the simulator backend")
        if not self._specs:
            # What the operator knows by looking at the objects: their shapes and sizes.
            self._specs = {o.spec.name: o.spec for o in sim.objects}
        return sim

    def _seen_grasp_pos(self, station: Station, dt_s: float) -> FloatArray:
        """Grasp frame positions as the operator sees them: ``reaction_delay_s`` ago."""
        sim = self._sim(station)
        # Uncopied: the simulator replaces its grasp positions each step, never writes into them.
        self._history.append((sim.t_s, sim.grasp_positions))
        # Keep the newest view that is at least the reaction delay old (or the oldest there is).
        while (
            len(self._history) > 1 and self._history[1][0] <= sim.t_s - self.skill.reaction_delay_s
        ):
            self._history.popleft()
        return self._history[0][1]

    def _perceive(self, obj: ObjectView, scale: float = 1.0) -> FloatArray:
        s = self.skill
        err = np.array(
            [
                self.rng.normal(0.0, s.perception_x_sd_m * scale),
                self.rng.normal(0.0, s.perception_y_sd_m * scale),
                s.depth_bias_m + self.rng.normal(0.0, 0.002 * scale),
            ]
        )
        top = obj.centre_m + np.array([0.0, 0.0, 0.5 * obj.height_m])
        result: FloatArray = top + err
        return result

    # --- hands ---------------------------------------------------------------------------------
    def _robot_helping(self, error_m: FloatArray, t_s: float) -> bool:
        """The frame is already moving where the operator wants it, fast enough: hands off.

        Under teleoperation the frame only moves while the operator pushes, so this matters only
        once the robot acts on its own (shared control). Motion the operator still sees from
        its own last push (its view lags by the reaction delay) is not taken for the robot's.
        """
        s = self.skill
        if t_s - self._last_push_t < s.reaction_delay_s + 0.15:
            return False
        v = self._seen_vel
        speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        if speed < s.trust_speed_mps:
            return False
        err: list[float] = error_m.tolist()
        dist = math.sqrt(err[0] * err[0] + err[1] * err[1] + err[2] * err[2])
        if dist < 1e-9:
            return False
        cos = (v[0] * err[0] + v[1] * err[1] + v[2] * err[2]) / (speed * dist)
        return bool(cos >= math.cos(s.trust_angle_rad))

    def _robot_moving(self, t_s: float) -> bool:
        """The frame the operator watches moves visibly (at least ``trust_speed_mps``) although
        the operator has not pushed for a while, so the motion is the robot's.

        The operator's own last push stays in its view for the reaction delay, and in its
        judgement of speed (smoothed over 0.1 s) for about 0.3 s more: a 0.15 m/s push is still
        seen at 0.04 m/s 0.4 s after release (measured in the simulated Human runs). Ours: 0.5 s
        beyond the reaction delay covers that, so that under teleoperation, where only the
        operator moves the hand, this is never true.
        """
        s = self.skill
        if t_s - self._last_push_t < s.reaction_delay_s + 0.5:
            return False
        v = self._seen_vel
        return v[0] * v[0] + v[1] * v[1] + v[2] * v[2] >= s.trust_speed_mps * s.trust_speed_mps

    def _draw_length(self, median_s: float, sigma: float) -> float:
        # Log-normal: most pushes and pauses are short, a few are long (a long carry, a long look).
        return min(max(median_s * math.exp(sigma * float(self.rng.normal())), 0.05), 8.0)

    def _stick_toward(
        self, error_m: FloatArray, dt_s: float, t_s: float, tolerance_m: FloatArray | None = None
    ) -> FloatArray:
        """Stick deflections (base-frame x, y, z, each in -1..1) that reduce the error, in bursts.

        Between bursts the operator looks: when the error it perceives on some axis exceeds its
        threshold (``tolerance_m``) and the robot is not already taking the frame there, it
        starts a burst on the largest-error axis, adds each further large-error axis with chance
        ``extra_axis_p``, and holds a deflection proportional to the error (capped at full or at
        its partial deflection) until the burst's drawn length ends or the axis is there.

        Plain floats: three components are cheaper in Python than in numpy, and this runs
        every snapshot of every simulated run.
        """
        s = self.skill
        # (Typed lists: .tolist() is Any to mypyc, which would box all the arithmetic below.)
        tol: list[float] = [s.tolerance_m] * 3 if tolerance_m is None else tolerance_m.tolist()
        err: list[float] = error_m.tolist()
        a = math.exp(-dt_s / s.noise_tau_s)
        b = math.sqrt(1 - a * a)
        noise: list[float] = self.rng.normal(0.0, s.motor_noise, 3).tolist()
        for k in range(3):
            # Motor noise: an Ornstein-Uhlenbeck process, felt only while the hand is pushing.
            self._noise[k] = a * self._noise[k] + b * noise[k]
        out = [0.0, 0.0, 0.0]
        if t_s >= self._burst_end_t and self._burst_axes:
            # The push is over: let go and look.
            self._burst_axes = ()
            self._pause_end_t = t_s + self._draw_length(s.pause_median_s, s.pause_sigma)
        if not self._burst_axes:
            if t_s < self._pause_end_t:
                # A look between pushes. The pause lengths come from people driving a robot
                # that stands still while they look; one that takes the hand away meanwhile
                # (shared control toward another object) is seen, and the look ends as soon
                # as the error on some axis has grown past the operator's threshold.
                ref = self._pause_ref_err
                if ref is None:
                    self._pause_ref_err = [abs(e) for e in err]
                    return ZERO3
                if not (
                    self._robot_moving(t_s) and any(abs(err[k]) > ref[k] + tol[k] for k in range(3))
                ):
                    return ZERO3
                self._pause_end_t = t_s
            self._pause_ref_err = None
            large = [k for k in range(3) if abs(err[k]) > tol[k]]
            if not large:
                return ZERO3
            if self._robot_helping(error_m, t_s):
                # The robot is taking it there: look again in a moment.
                self._pause_end_t = t_s + s.reaction_delay_s
                return ZERO3
            large.sort(key=lambda k: -abs(err[k]))
            chosen = [large[0]] + [k for k in large[1:] if self.rng.random() < s.extra_axis_p]
            self._burst_axes = tuple(chosen)
            self._burst_cap = 1.0 if self.rng.random() < s.full_push_p else s.partial_push
            # A push is planned to about cover the error it aims at (a tap for a small one),
            # at the speed its deflection gives; the drawn length is the hand's own rhythm.
            e0 = abs(err[chosen[0]])
            push = min(max(s.gain_per_m * e0, self.mapping.deadband + s.min_push), self._burst_cap)
            top = self.mapping.vertical_speed_mps if chosen[0] == 2 else self.mapping.max_speed_mps
            speed = top * (push - self.mapping.deadband) / (1.0 - self.mapping.deadband)
            planned = 0.05 + 1.5 * e0 / max(speed, 1e-3)
            drawn = self._draw_length(s.burst_median_s, s.burst_sigma)
            self._burst_end_t = t_s + min(drawn, planned)
            self._integral = [0.0, 0.0, 0.0]
        floor = self.mapping.deadband + s.min_push
        cap = self._burst_cap
        pushing = False
        for k in self._burst_axes:
            e = err[k]
            # A person who sees the hand not getting there pushes harder: integral action.
            i_k = min(max(self._integral[k] + e * dt_s, -0.05), 0.05)
            self._integral[k] = i_k
            if abs(e) <= 0.5 * tol[k]:
                continue
            stick = min(max(s.gain_per_m * e + 15.0 * i_k, -cap), cap)
            # Below the deadband nothing moves, so a person pushes a little harder to finish.
            if abs(stick) < floor:
                stick = math.copysign(floor, e)
            out[k] = min(max(stick + self._noise[k], -1.0), 1.0)
            pushing = True
        if pushing:
            self._last_push_t = t_s
        else:
            # The pushed axes are there. With time left in the push, the thumb slides on to the
            # axis that is now furthest off (one continuous burst); otherwise it lets go.
            rest = [k for k in range(3) if abs(err[k]) > tol[k] and k not in self._burst_axes]
            if rest and t_s < self._burst_end_t:
                self._burst_axes = (max(rest, key=lambda k: abs(err[k])),)
            else:
                self._burst_end_t = t_s
        return frozen3(out[0], out[1], out[2])

    def _update_seen_velocity(self, frame_pos: FloatArray, t_s: float) -> None:
        """Smoothed velocity of the (delayed) frame the operator watches [m/s], base frame."""
        # (Typed: .tolist() is Any to mypyc; the differences below are the array's, in floats.)
        now: list[float] = frame_pos.tolist()
        prev = self._seen_prev
        self._seen_prev = (t_s, now)
        if prev is None or t_s <= prev[0]:
            return
        dt = t_s - prev[0]
        # A person judges motion over about a tenth of a second.
        k = min(1.0, dt / 0.1)
        before = prev[1]
        for i in range(3):
            self._seen_vel[i] += k * ((now[i] - before[i]) / dt - self._seen_vel[i])

    def _press(self, button: int) -> None:
        if self._button is None and self._gap_ticks <= 0:
            self._button = button
            # LB and the left stick (x, y) share a hand, as RB and the right stick (z) do.
            sd = self.skill.drift_sd
            left = button == im.BUTTON_LB
            right = button == im.BUTTON_RB
            self._drift = [
                float(self.rng.normal(0.0, sd)) if left else 0.0,
                float(self.rng.normal(0.0, sd)) if left else 0.0,
                float(self.rng.normal(0.0, sd)) if right else 0.0,
            ]
            # Held for about 0.1 s, as a thumb presses a bumper.
            self._button_ticks = max(1, round(0.1 * self.snapshot_hz))

    def _buttons(self, dt_s: float) -> tuple[float, ...]:
        b = [0.0] * im.N_BUTTONS
        if self._button is not None:
            b[self._button] = 1.0
            self._button_ticks -= 1
            if self._button_ticks <= 0:
                self._button = None
                self._gap_ticks = max(1, int(self.skill.press_interval_s / dt_s))
        elif self._gap_ticks > 0:
            self._gap_ticks -= 1
        return tuple(b)

    def _busy_pressing(self) -> bool:
        return self._button is not None or self._gap_ticks > 0

    # --- the policy ----------------------------------------------------------------------------
    def _fingers_moving(self, station: Station) -> bool:
        width = station.state.gripper_width_m
        moving = abs(width - self._last_width) > 1e-5
        self._last_width = width
        return moving

    def _enter(self, phase: Phase, t_s: float) -> None:
        self._pressed_close = False
        self.phase = phase
        self._phase_t0 = t_s
        self._stall_ref_z = math.inf
        self._push_down_s = 0.0
        self._integral = [0.0, 0.0, 0.0]
        # A new sub-goal's error is judged afresh.
        self._pause_ref_err = None
        if self._burst_axes:
            # A new sub-goal: the hand lets go and the operator looks before the next push.
            self._burst_axes = ()
            s = self.skill
            self._pause_end_t = t_s + self._draw_length(s.pause_median_s, s.pause_sigma)

    def _choose(
        self, station: Station, pos: FloatArray, t_s: float, pick: ObjectView | None = None
    ) -> None:
        remaining = [o for o in station.remaining_objects if o.name not in self._attempted]
        if not remaining:
            self._enter(Phase.DONE, t_s)
            return
        tcp = pos[0]
        obj = pick or min(remaining, key=lambda o: float(np.hypot(*(o.centre_m[:2] - tcp[:2]))))
        self._target_obj = obj
        self._attempted.add(obj.name)
        self._attempt = 0
        self._extra_preload_m = 0.0
        self._switched_pad = False
        grasp = self.grasps.get(obj.name, obj.grasp)
        if grasp == "rigid":
            self._frame = 0
        else:
            # The pad nearer the object: less travel.
            d = [float(np.hypot(*(obj.centre_m[:2] - pos[k][:2]))) for k in (1, 2)]
            self._frame = 1 if d[0] <= d[1] else 2
        self._perceived = self._perceive(obj)
        # Parts of the hand reach about 14 cm from the grasp frame (the far pad).
        near = [
            o.centre_m[2] + 0.5 * o.height_m
            for o in remaining
            if float(np.hypot(*(o.centre_m[:2] - obj.centre_m[:2]))) < 0.14
        ]
        self._clearance_z = max(near, default=0.0) + 0.04
        self._object_t0 = t_s
        width = station.state.gripper_width_m
        needs_open = self._frame == 0 and width < 0.079
        self._enter(Phase.OPEN_FINGERS if needs_open else Phase.APPROACH, t_s)

    def _approach_target(self) -> FloatArray:
        obj = self._target_obj
        assert obj is not None
        top = self._perceived
        target = top.copy()
        # Hover above the target, and above anything tall next to it that the hand could hit.
        target[2] = max(top[2] + self.skill.cruise_height_m, self._clearance_z)
        return target

    def _grasp_target(self) -> FloatArray:
        obj = self._target_obj
        assert obj is not None
        top = self._perceived
        target = top.copy()
        if self._frame == 0:
            # Fingertips a little below the top, never into the table.
            target[2] = max(top[2] - min(0.03, 0.6 * obj.height_m), 0.012)
        else:
            target[2] = top[2] - self.skill.preload_m - self._extra_preload_m
        return target

    def _stalled(self, z: float, pushing: bool, dt_s: float) -> bool:
        """The hand has not gone down although the operator pushed for half a second.

        Only time spent pushing counts (plus the reaction delay): a hand that stands still
        during a pause between bursts is not stalled.
        """
        if not pushing:
            return False
        if z < self._stall_ref_z - 0.0005 or self._stall_ref_z == math.inf:
            self._stall_ref_z = z
            self._push_down_s = 0.0
            return False
        self._push_down_s += dt_s
        if self._push_down_s < 0.5 + self.skill.reaction_delay_s:
            return False
        self._stall_ref_z = math.inf
        return True

    def _judge_gaps(self, station: Station, obj: ObjectView) -> None:
        """Centre the fingers by comparing the two finger-to-object gaps.

        Lowering open fingers around an object, people judge whether the two gaps look equal, a
        relative judgement far finer than judging where the object is; we take its error as
        1 mm (ours: about the width of a pencil line at arm's length) times the participant's
        perception scale. Only the along-finger component of the perceived position changes.
        """
        pose = station.state.tcp_pose
        if pose is None:
            return
        ux, uy = float(pose[0, 1]), float(pose[1, 1])
        norm = math.hypot(ux, uy) or 1.0
        ux, uy = ux / norm, uy / norm
        true_xy = obj.centre_m[:2]
        err = self._perceived[:2] - true_xy
        along = float(err[0] * ux + err[1] * uy)
        sd = 0.001 * self.skill.perception_y_sd_m / 0.005
        new_along = float(self.rng.normal(0.0, sd))
        self._perceived[0] += (new_along - along) * ux
        self._perceived[1] += (new_along - along) * uy

    def _rigid_tolerance(self, station: Station) -> FloatArray:
        """Per-axis tolerance for closing the fingers around the target object.

        A person lowering open fingers around an object sees the gap on each side and centres
        the hand to a fraction of it: a tight fit (a 64 mm Lego tower across an 80 mm stroke)
        gets a careful hand, a small object a casual one.
        """
        obj = self._target_obj
        assert obj is not None
        tol = self.skill.tolerance_m
        spec = self._specs.get(obj.name)
        pose = station.state.tcp_pose
        if spec is None or pose is None:
            return np.array([tol, tol, tol])
        axis = math.atan2(float(pose[1, 1]), float(pose[0, 1]))
        along = spec.extent_along_m(axis, obj.yaw_rad)
        across = spec.extent_along_m(axis + 0.5 * math.pi, obj.yaw_rad)
        gap_m = max(0.0, station.state.gripper_width_m - along)
        # Half the gap on each side along the fingers; a quarter of the object across.
        # Never finer than 2.5 mm: about what a hand on a velocity joystick can place.
        tol_along = max(0.0025, gap_m / 4.0)
        tol_across = max(0.0025, 0.25 * across)
        # Axis-aligned stick errors within ±t keep the along/across errors within budget.
        spread = abs(math.cos(axis)) + abs(math.sin(axis))
        t_h = min(tol, tol_along / spread, tol_across / spread)
        return np.array([t_h, t_h, tol])

    def _carry_z(self) -> float:
        # High enough to clear the bin's rim and lift the object well off the table.
        above_bin = self.scene.bin_height_m + self.skill.cruise_height_m + 0.05
        return max(above_bin, float(self._perceived[2]) + 0.06)

    def act(self, station: Station) -> GamepadSnapshot:
        """The snapshot for this tick.

        A new snapshot every ``1 / snapshot_hz`` s, as the browser console sends them at its
        frame rate; the ticks in between apply the last one, as the server loop does.
        """
        sim = self._sim(station)
        if self._last_snapshot is not None and sim.t_s < self._next_snapshot_t:
            return self._last_snapshot
        self._next_snapshot_t = sim.t_s + 1.0 / self.snapshot_hz - 1e-9
        snap = self._decide(station)
        self._last_snapshot = snap
        return snap

    def _decide(self, station: Station) -> GamepadSnapshot:
        sim = self._sim(station)
        # The time between two of this operator's decisions (snapshots).
        dt = 1.0 / self.snapshot_hz
        t = sim.t_s
        pos = self._seen_grasp_pos(station, dt)
        stick = ZERO3  # the stick of a decision is replaced, never written into
        frame_pos = pos[self._frame]
        self._update_seen_velocity(frame_pos, t)
        phase = self.phase
        obj = self._target_obj
        # Is the object the operator is after still where they think it is?
        held = False
        if obj is not None:
            status = sim.status_of(obj.name)
            held = status == "held"
            gone = status is None or status in ("cleared", "in_bin", "dropped")
            if gone and phase not in (Phase.CHOOSE, Phase.SETTLE, Phase.DONE):
                # The trial ended (delivered, dropped or timed out): on to the next one.
                self._enter(Phase.SETTLE, t)
                phase = self.phase
        if (
            obj is not None
            and phase in (Phase.OPEN_FINGERS, Phase.APPROACH, Phase.DESCEND, Phase.SWITCH_ON,
                          Phase.CLOSE, Phase.SWITCH_OFF)
            and t - self._object_t0 > self.skill.patience_s
        ):  # fmt: skip
            # Not got hold of it in all this time: the operator gives up on this object.
            self.gave_up.append(obj.name)
            station.give_up("gave_up", object_name=obj.name)
            self._enter(Phase.SETTLE, t)
            phase = self.phase
        if phase is Phase.CHOOSE:
            self._choose(station, pos, t)
        elif phase is Phase.OPEN_FINGERS:
            if station.state.gripper_width_m >= 0.079:
                self._enter(Phase.APPROACH, t)
            elif not self._busy_pressing() and not self._fingers_moving(station):
                self._press(im.BUTTON_B)
        elif phase is Phase.APPROACH:
            approach = self._approach_target()
            err = approach - frame_pos
            # Rise first when low, then travel: people avoid sweeping through other objects.
            if frame_pos[2] < approach[2] - 0.03:
                err[:2] *= 0.3
            stick = self._stick_toward(err, dt, t)
            pushing = any(c != 0.0 for c in stick.tolist())
            if _all_within(err, 2.5 * self.skill.tolerance_m):
                if self._frame == 0 and obj is not None:
                    # Fingers about to go around it: a close look at where it really is.
                    self._perceived = self._perceive(obj, scale=0.4)
                    self._judge_gaps(station, obj)
                self._enter(Phase.DESCEND, t)
            elif (
                self._stalled(float(frame_pos[2]), pushing, dt)
                and float(station.state.wrench_ext[2]) > 2.0
            ):
                # Resting on something on the way: lift over it.
                self._clearance_z = float(frame_pos[2]) + 0.05
        elif phase is Phase.DESCEND:
            err = self._grasp_target() - frame_pos
            tol = (
                self._rigid_tolerance(station)
                if self._frame == 0
                else np.full(3, self.skill.tolerance_m)
            )
            off_m = zip(err[:2].tolist(), tol[:2].tolist(), strict=True)
            if self._frame == 0 and any(abs(e) > t for e, t in off_m):
                # Centre the open fingers before they go down around the object.
                err[2] = max(err[2], 0.0) if frame_pos[2] < self._perceived[2] + 0.01 else err[2]
            stick = self._stick_toward(err, dt, t, tol)
            stalled = self._stalled(float(frame_pos[2]), bool(stick[2] < 0.0), dt)
            # The operator sees the hand resting on something (the pad squashes, the arm stops).
            touching = float(station.state.wrench_ext[2]) > 2.0
            if _all_within(err, tol) or (stalled and err[2] > -0.004):
                self._enter(Phase.CLOSE if self._frame == 0 else Phase.SWITCH_ON, t)
            elif stalled and touching:
                # Blocked well above the object: something else is under the hand.
                self._blocked(station, t)
        elif phase is Phase.SWITCH_ON:
            if station.controller.pressure_setpoint_psi > -12.9:
                self._press(im.BUTTON_LB)
            elif station.state.pressure_psi < -11.0 and not self._busy_pressing():
                self._enter(Phase.LIFT, t)
        elif phase is Phase.CLOSE:
            if not self._pressed_close:
                self._press(im.BUTTON_A)
                self._pressed_close = self._button == im.BUTTON_A
            if t - self._phase_t0 > 0.5 + self.skill.reaction_delay_s:
                self._enter(Phase.LIFT, t)
        elif phase is Phase.LIFT:
            target = frame_pos.copy()
            target[2] = self._carry_z()
            err = target - frame_pos
            stick = self._stick_toward(err, dt, t)
            lifted_enough = frame_pos[2] > (self._perceived[2] + 0.03)
            if lifted_enough and held:
                self._enter(Phase.TRANSPORT, t)
            elif lifted_enough and not held and t - self._phase_t0 > self.skill.reaction_delay_s:
                self._retry_or_give_up(station, t)
        elif phase is Phase.TRANSPORT:
            bx, by = self.scene.bin.centre
            target = np.array([bx, by, self._carry_z()])
            # The operator steers the held object, not the frame, over the bin.
            err = target - frame_pos
            stick = self._stick_toward(err, dt, t)
            if not held and t - self._phase_t0 > self.skill.reaction_delay_s:
                self._enter(Phase.SETTLE, t)
            elif _all_within(err[:2], 0.04):
                self._enter(Phase.RELEASE, t)
        elif phase is Phase.RELEASE:
            if self._frame == 0:
                self._press(im.BUTTON_B)
                if t - self._phase_t0 > 0.3:
                    self._enter(Phase.SETTLE, t)
            elif station.controller.pressure_setpoint_psi < 2.0:
                self._press(im.BUTTON_RB)
            elif not self._busy_pressing():
                self._enter(Phase.SETTLE, t)
        elif phase is Phase.SWITCH_OFF:
            if station.controller.pressure_setpoint_psi < 2.0:
                self._press(im.BUTTON_RB)
            elif not self._busy_pressing() and t - self._phase_t0 > 0.2:
                self._enter(Phase.APPROACH, t)
        elif phase is Phase.SETTLE:
            # Look at what happened, then go on; vent the pads first if they still grip.
            if self._frame != 0 and station.controller.pressure_setpoint_psi < 0.0:
                self._press(im.BUTTON_RB)
            elif t - self._phase_t0 > self.skill.reaction_delay_s + 0.3:
                self._enter(Phase.CHOOSE, t)
        if self._button is not None:
            # The thumb on a bumper drags the stick under the same hand a little.
            stick = stick + np.array(self._drift)
        buttons = self._buttons(dt)
        # Base-frame stick → gamepad axes: left stick forward = +x, right = −y; right up = +z.
        # (Typed: .tolist() is Any to mypyc.)
        sx, sy, sz = cast(list[float], stick.tolist())
        axes = (-sy, -sx, 0.0, -sz)
        return GamepadSnapshot(axes, buttons)

    def _blocked(self, station: Station, t: float) -> None:
        """The hand sits on another object: try the other pad once, else give up."""
        obj = self._target_obj
        assert obj is not None
        if self._frame != 0 and not self._switched_pad:
            self._switched_pad = True
            self._frame = 3 - self._frame
            self._enter(Phase.APPROACH, t)
            return
        blocker = self._blocker(station)
        if blocker is not None and obj.name not in self._deferred:
            # Something tall beside it is in the hand's way: clear that one first, then come
            # back (the task lets people choose the order).
            self._deferred.add(obj.name)
            self._attempted.discard(obj.name)
            # This attempt ends here (a failed attempt in the record); the object gets another.
            station.give_up("blocked", object_name=obj.name)
            pos = self._sim(station).grasp_positions
            self._choose(station, pos, t, pick=blocker)
            return
        if self._frame == 0 and self._attempt + 1 < self.skill.attempts:
            # A fingertip landed on the object itself: lift, look closely, centre again.
            self._attempt += 1
            self._perceived = self._perceive(obj, scale=0.4)
            self._enter(Phase.APPROACH, t)
            return
        self.gave_up.append(obj.name)
        station.give_up("blocked", object_name=obj.name)
        self._enter(Phase.SETTLE, t)

    def _blocker(self, station: Station) -> ObjectView | None:
        """The other object the hand rests on (a pad or fingertip on its top), if one does."""
        target = self._target_obj
        hand = self._sim(station).grasp_positions.tolist()
        best: tuple[float, ObjectView] | None = None
        for o in station.remaining_objects:
            if target is not None and o.name == target.name:
                continue
            if o.name in self._attempted:
                continue
            spec = self._specs.get(o.name)
            r = spec.footprint_radius_m if spec is not None else 0.03
            top = float(o.centre_m[2]) + 0.5 * o.height_m
            for p in hand:
                d = math.hypot(p[0] - float(o.centre_m[0]), p[1] - float(o.centre_m[1]))
                if top > p[2] - 0.01 and d < r + 0.03 and (best is None or d < best[0]):
                    best = (d, o)
        return best[1] if best is not None else None

    def _retry_or_give_up(self, station: Station, t: float) -> None:
        obj = self._target_obj
        assert obj is not None
        self._attempt += 1
        if self._attempt < self.skill.attempts:
            # Look again, more carefully this time, and press harder.
            self._perceived = self._perceive(obj, scale=0.6)
            self._extra_preload_m += 0.002
            if self._frame == 0:
                self._enter(Phase.OPEN_FINGERS, t)
            else:
                self._enter(Phase.SWITCH_OFF, t)
        else:
            self.gave_up.append(obj.name)
            station.give_up("not_lifted", object_name=obj.name)
            self._enter(Phase.SETTLE, t)


# Compiled (riso_control/_native.py), these need their own pickling.
_native.pickle_by_fields(Skill, Population)
