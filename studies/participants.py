"""Simulated participants: noisily-optimal teleoperators that drive the joystick.

A simulated operator sees the scene (with a reaction delay and imperfect perception, depth worst),
chooses its next object, intends the protocol's grasp for it, and moves the chosen grasp frame
there with a proportional hand on the sticks, through the same W3C snapshot and input mapping a
real gamepad uses. It presses the bumpers one press at a time to step the pad pressure, preloads a
pad before it switches it, closes and opens the fingers with A and B, and retries an attempt that
did not lift. It never decides whether a grasp works: the simulator's physics does.

Skill parameters are drawn per participant, so participants differ. None of them were tuned to
reproduce the paper's results.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum, auto

import numpy as np
import numpy.typing as npt

from riso_control import input_mapping as im
from riso_control.input_mapping import GamepadSnapshot
from riso_control.records import ObjectView
from riso_control.sim.world import SceneGeometry, Simulator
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

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


def draw_skill(rng: np.random.Generator) -> Skill:
    """Draw a participant. Ranges are our assumptions about novice gamepad operators."""
    return Skill(
        reaction_delay_s=float(rng.uniform(0.15, 0.35)),
        gain_per_m=float(rng.uniform(12.0, 25.0)),
        motor_noise=float(rng.uniform(0.03, 0.12)),
        noise_tau_s=float(rng.uniform(0.2, 0.5)),
        perception_y_sd_m=float(rng.uniform(0.002, 0.008)),
        perception_x_sd_m=float(rng.uniform(0.004, 0.016)),
        depth_bias_m=float(rng.normal(0.0, 0.002)),
        tolerance_m=float(rng.uniform(0.003, 0.008)),
        preload_m=float(rng.uniform(0.0015, 0.005)),
        press_interval_s=float(rng.uniform(0.12, 0.30)),
        cruise_height_m=float(rng.uniform(0.06, 0.12)),
        attempts=int(rng.integers(2, 4)),
        min_push=float(rng.uniform(0.12, 0.3)),
        patience_s=float(rng.uniform(30.0, 50.0)),
    )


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
        self._stall_ref_t = 0.0
        self._integral = [0.0, 0.0, 0.0]
        self._extra_preload_m = 0.0
        self._switched_pad = False
        self._attempted: set[str] = set()
        self._last_width = 0.0
        self._pressed_close = False
        self._clearance_z = 0.0
        self._object_t0 = 0.0
        self._last_snapshot: GamepadSnapshot | None = None
        self._next_snapshot_t = 0.0
        self.gave_up: list[str] = []

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    # --- perception ----------------------------------------------------------------------------
    def _sim(self, station: Station) -> Simulator:
        sim = getattr(station.backend, "sim", None)
        if not isinstance(sim, Simulator):
            raise TypeError("a simulated operator needs the simulator backend")
        return sim

    def _seen_grasp_pos(self, station: Station, dt_s: float) -> FloatArray:
        """Grasp frame positions as the operator sees them: ``reaction_delay_s`` ago."""
        sim = self._sim(station)
        self._history.append((sim.t_s, sim.grasp_positions.copy()))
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
    def _stick_toward(self, error_m: FloatArray, dt_s: float) -> FloatArray:
        """Stick deflections (base-frame x, y, z, each in -1..1) that reduce the error.

        Plain floats: three components are cheaper in Python than in numpy, and this runs
        every tick of every simulated run.
        """
        s = self.skill
        floor = self.mapping.deadband + s.min_push
        a = math.exp(-dt_s / s.noise_tau_s)
        b = math.sqrt(1 - a * a)
        noise = self.rng.normal(0.0, s.motor_noise, 3).tolist()
        out = [0.0, 0.0, 0.0]
        for k, e in enumerate(error_m.tolist()):
            # A person who sees the hand not getting there pushes harder: integral action.
            i_k = min(max(self._integral[k] + e * dt_s, -0.05), 0.05)
            self._integral[k] = i_k
            # Motor noise: an Ornstein-Uhlenbeck process, felt only while the hand is pushing.
            n_k = a * self._noise[k] + b * noise[k]
            self._noise[k] = n_k
            if abs(e) <= s.tolerance_m:
                continue
            stick = min(max(s.gain_per_m * e + 15.0 * i_k, -1.0), 1.0)
            # Below the deadband nothing moves, so a person pushes a little harder to finish.
            if abs(stick) < floor:
                stick = math.copysign(floor, e)
            out[k] = min(max(stick + n_k, -1.0), 1.0)
        return np.array(out)

    def _press(self, button: int) -> None:
        if self._button is None and self._gap_ticks <= 0:
            self._button = button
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
        self._stall_ref_t = t_s
        self._integral = [0.0, 0.0, 0.0]

    def _choose(self, station: Station, pos: FloatArray, t_s: float) -> None:
        remaining = [o for o in station.remaining_objects if o.name not in self._attempted]
        if not remaining:
            self._enter(Phase.DONE, t_s)
            return
        tcp = pos[0]
        obj = min(remaining, key=lambda o: float(np.hypot(*(o.centre_m[:2] - tcp[:2]))))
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

    def _stalled(self, z: float, t: float) -> bool:
        """The hand has stopped going down for half a second (beyond the reaction delay)."""
        if t - self._stall_ref_t < 0.5 + self.skill.reaction_delay_s:
            if z < self._stall_ref_z - 0.0005 or self._stall_ref_z == math.inf:
                self._stall_ref_z = (
                    min(self._stall_ref_z, z) if self._stall_ref_z != math.inf else z
                )
            return False
        stalled = self._stall_ref_z - z < 0.0005
        self._stall_ref_z = z
        self._stall_ref_t = t
        return stalled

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
        stick = np.zeros(3)
        frame_pos = pos[self._frame]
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
            err = self._approach_target() - frame_pos
            # Rise first when low, then travel: people avoid sweeping through other objects.
            if frame_pos[2] < self._approach_target()[2] - 0.03:
                err[:2] *= 0.3
            stick = self._stick_toward(err, dt)
            if np.all(np.abs(err) < 2.5 * self.skill.tolerance_m):
                self._enter(Phase.DESCEND, t)
            elif self._stalled(float(frame_pos[2]), t) and float(station.state.wrench_ext[2]) > 2.0:
                # Resting on something on the way: lift over it.
                self._clearance_z = float(frame_pos[2]) + 0.05
        elif phase is Phase.DESCEND:
            err = self._grasp_target() - frame_pos
            stick = self._stick_toward(err, dt)
            stalled = self._stalled(float(frame_pos[2]), t)
            # The operator sees the hand resting on something (the pad squashes, the arm stops).
            touching = float(station.state.wrench_ext[2]) > 2.0
            if np.all(np.abs(err) < self.skill.tolerance_m) or (stalled and err[2] > -0.004):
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
            stick = self._stick_toward(err, dt)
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
            stick = self._stick_toward(err, dt)
            if not held and t - self._phase_t0 > self.skill.reaction_delay_s:
                self._enter(Phase.SETTLE, t)
            elif np.all(np.abs(err[:2]) < 0.04):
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
        buttons = self._buttons(dt)
        # Base-frame stick → gamepad axes: left stick forward = +x, right = −y; right up = +z.
        axes = (float(-stick[1]), float(-stick[0]), 0.0, float(-stick[2]))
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
        self.gave_up.append(obj.name)
        station.give_up("blocked", object_name=obj.name)
        self._enter(Phase.SETTLE, t)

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
