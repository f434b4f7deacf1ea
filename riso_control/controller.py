"""The per-tick shared-control pipeline, the same for every caller (server loop, study simulator).

state → operator command → belief update → assistance → blend → safety envelope → IK → command,
returning one ``TickRecord`` of everything that went into the command, for logging.

Shared mode comes in two variants (``SHARED_VARIANTS``):

* ``"paper"`` (the default), as the RISO paper ran it: a = α·a_H + (1 − α)·a_R at every tick
  while the operator's input is fresh, so a released stick lets the robot carry on toward what
  it infers. Near the inferred grasp frame's target (within ``grasp_phase_radius_m``) the
  robot's reach toward the belief-weighted targets gives way to its grasp phase: it finishes
  the horizontal alignment of the chosen pad (or the fingers) with the target, holds it while
  the operator changes the pad pressure, and for a pad regulates the contact force along z to a
  setpoint from the measured external wrench, until lift-off. While an object is carried the
  operator drives alone (α = 1): the belief covers the objects on the table, and pulling toward
  them would fight the carry to the bin.
* ``"conservative"``: the system's behaviour before, kept for comparison: the robot assists
  only while the stick is deflected (it never moves on its own), pads aim 1 cm above the
  object, and assistance stops once a grasp is engaged (fingers closed or pads gripping).

Stale input (``OperatorCommand.fresh`` false: the watchdog, a hidden tab, a lost pad) and the
e-stop stop everything in both variants.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from riso_control import _native, intent, kinematics
from riso_control._floats import ZERO3, ZERO7, finite, frozen3
from riso_control.input_mapping import OperatorCommand
from riso_control.physics import HandParams, PadParams
from riso_control.records import FingerAction, ObjectView, RobotCommand, RobotState
from riso_control.safety import EnvelopeFlags, SafetyEnvelope
from riso_control.scene import SceneGeometry

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]
Mode = Literal["human", "shared"]
GRASP_NAMES: tuple[str, ...] = ("rigid", "soft_1", "soft_2")
_N_GRASPS = len(GRASP_NAMES)
GRASP_KINDS: tuple[str, ...] = ("rigid", "soft", "soft")


_KIND_PRIOR: dict[str, tuple[float, ...]] = {"rigid": (0.8, 0.1, 0.1), "soft": (0.1, 0.45, 0.45)}

SharedVariant = Literal["paper", "conservative"]
#: What each Shared variant sets; every other field keeps its default.
SHARED_VARIANTS: dict[str, dict[str, object]] = {
    "paper": {
        "assist_only_with_input": False,
        "assist_while_holding": False,
        "grasp_assist": True,
        "pad_hover_m": 0.0,
    },
    "conservative": {
        "assist_only_with_input": True,
        "assist_while_holding": False,
        "grasp_assist": False,
        "pad_hover_m": 0.01,
    },
}
AssistPhase = Literal["off", "reach", "near", "grasp", "carry"]


#: The study scene the defaults come from (``riso_control.scene``).
_SCENE = SceneGeometry()


@dataclass(frozen=True)
class ControllerConfig:
    """How the robot shares control. Defaults are the paper's Shared mode (variant ``"paper"``).

    ``beta`` is the rationality in 1/m² applied per tick at ``dt_s``; ``alpha`` the operator's
    share in Shared mode (Human mode always uses α = 1); ``assist_gain_per_s`` turns the robot's
    displacement a_R [m] into a velocity [m/s] so that it blends with the operator's.

    Sources: the blend, Eq. 5-8 and the grasp phase's three behaviours are the paper's; the
    force law (gain 0.002 m/s per N, setpoint 15 N) and the 5 cm radius within which the
    belief-weighted reach stops are the authors' lab code. α = 0.5 and β = 100 are NOT given by
    the paper: they are ours (α: an even split that the operator can always overpower; β: the
    belief settles on an object within about a second of steady motion at 100 Hz). Every other
    number is ours, with its reason beside it.
    """

    mode: Mode = "shared"
    alpha: float = 0.5
    arbitration: Literal["fixed", "confidence"] = "fixed"
    beta: float = 100.0
    assist_mode: intent.AssistMode = "mean"
    assist_gain_per_s: float = 1.5
    #: The robot's top speed. Kept below α/(1−α) times the operator's top speed (0.15 m/s in
    #: the default mapping, 0.10 m/s vertically) so that the operator can always overpower it.
    assist_max_speed_mps: float = 0.08
    #: Optionally also cap the robot's speed at the operator's current speed times this factor.
    assist_speed_match: float | None = None
    #: Conservative variant: assist only while the stick is deflected, so the robot never
    #: moves on its own. The paper's mode (False) blends at every tick of fresh input.
    assist_only_with_input: bool = False
    #: Keep pulling toward the table's objects while a grasp is engaged (fingers closed on
    #: something, or pads gripping). False: with ``grasp_assist`` the grasp phase runs until
    #: lift-off and then the operator carries alone (α = 1); without it (conservative) all
    #: assistance stops once the grasp is engaged.
    assist_while_holding: bool = False
    #: The paper's grasp phase near the inferred target: (a) finish the horizontal alignment,
    #: (b) hold it while the pressure changes, (c) regulate the pad's contact force along z.
    grasp_assist: bool = True
    #: The grasp phase starts when the inferred grasp frame is this close to its target [m]
    #: (the authors' code gives no belief-weighted assistance within 5 cm of an object), and
    #: ends beyond it plus ``grasp_phase_hysteresis_m`` (ours: 2 cm, so that the operator's
    #: noise at the edge does not toggle it).
    grasp_phase_radius_m: float = 0.05
    grasp_phase_hysteresis_m: float = 0.02
    #: Once the chosen pad or the fingers touch (the wrench reads at least this upward force
    #: [N]) or the grasp is engaged, the grasp phase keeps its hypothesis: the operator's hand
    #: drifting while a thumb presses a bumper is not a change of mind, though by Eq. 6 it would
    #: count as one whenever it points toward another hypothesis (ours: 1 N is above a Franka's
    #: wrench-estimate noise and below the pad foam's first millimetre).
    grasp_contact_latch_n: float = 1.0
    #: Gain of the grasp phase's horizontal alignment and hold [1/s] (ours: a 0.25 s time
    #: constant settles the last centimetre within an operator's pause, and at α = 0.5 holds a
    #: 5 mm/s drift of the operator's hand to about 1.3 mm).
    align_gain_per_s: float = 4.0
    #: The pad's contact-force law along z: v_z = gain · (F_up − setpoint), F_up the measured
    #: upward contact force (the external wrench's z, positive when pressing down). The authors'
    #: code: v_z = −0.002·(F_z + 15 N) with their F_z = −F_up, in m/s and N.
    contact_force_setpoint_n: float = 15.0
    contact_force_gain_mps_per_n: float = 0.002
    #: Cap on the force law's speed [m/s] (ours: 0.03 m/s is the authors' law at zero force,
    #: its approach speed; the cap keeps a large force error from jerking the arm up).
    contact_force_max_speed_mps: float = 0.03
    #: α gating, as the lab's code had it: the robot's share is 0 until the most likely
    #: object's belief exceeds 1/N + margin, N the objects on the table (the belief summed over
    #: grasp types: the grasp prior would otherwise decide the gate, not the evidence).
    alpha_gating: bool = False
    alpha_gate_margin: float = 0.2
    grip_threshold_psi: float = PadParams().grip_threshold_psi
    forget_rate: float = 0.002
    belief_floor: float = 1e-6
    #: Prior weight of each grasp type (rigid, soft_1, soft_2) for objects of unknown kind.
    grasp_prior: tuple[float, ...] = (1.0, 1.0, 1.0)
    #: Prior weights for objects the catalog marks rigid or soft (the paper's tunable prior b⁰,
    #: favouring the grasp an object usually needs). ``None`` uses ``grasp_prior`` for all.
    kind_prior: dict[str, tuple[float, ...]] | None = field(default_factory=lambda: _KIND_PRIOR)
    #: Height of a pad's target above the object's top face [m]: 0, the pad's target is contact
    #: (the conservative variant hovers 1 cm above and leaves the preload to the operator).
    pad_hover_m: float = 0.0
    orientation_gain_per_s: float = 2.0
    dt_s: float = 0.01
    envelope: SafetyEnvelope = SafetyEnvelope()
    ik: kinematics.IKConfig = kinematics.IKConfig()
    pads: kinematics.PadGeometry = kinematics.PadGeometry()
    #: Where the metrics count "over the table" [m], base frame: (x_min, x_max, y_min, y_max).
    table_xy_m: tuple[float, float, float, float] = _SCENE.table.as_tuple()

    @classmethod
    def preset(cls, variant: str, **changes: object) -> ControllerConfig:
        """A Shared variant (``"paper"`` or ``"conservative"``) with any further changes.

        Raises:
            ValueError: for an unknown variant or a bad value.
        """
        if variant not in SHARED_VARIANTS:
            raise ValueError(
                f"shared variant must be one of {sorted(SHARED_VARIANTS)}, got {variant!r}"
            )
        return cls(**{**SHARED_VARIANTS[variant], **changes})  # type: ignore[arg-type]

    @classmethod
    def conservative(cls, **changes: object) -> ControllerConfig:
        """The Shared mode this system had before the paper's: see the module docstring."""
        return cls.preset("conservative", **changes)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.alpha) and 0.0 <= self.alpha <= 1.0):
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if not (math.isfinite(self.beta) and self.beta >= 0.0):
            raise ValueError(f"beta must be ≥ 0, got {self.beta}")
        if self.mode not in ("human", "shared"):
            raise ValueError(f"mode must be 'human' or 'shared', got {self.mode!r}")
        if len(self.grasp_prior) != 1 + self.pads.count:
            raise ValueError("grasp_prior needs one weight per grasp type")
        positive = {
            "grasp_phase_radius_m": self.grasp_phase_radius_m,
            "grasp_contact_latch_n": self.grasp_contact_latch_n,
            "align_gain_per_s": self.align_gain_per_s,
            "contact_force_gain_mps_per_n": self.contact_force_gain_mps_per_n,
            "contact_force_max_speed_mps": self.contact_force_max_speed_mps,
            "assist_gain_per_s": self.assist_gain_per_s,
            "assist_max_speed_mps": self.assist_max_speed_mps,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be > 0, got {value}")
        if not (
            math.isfinite(self.grasp_phase_hysteresis_m) and self.grasp_phase_hysteresis_m >= 0
        ):
            raise ValueError(
                f"grasp_phase_hysteresis_m must be ≥ 0, got {self.grasp_phase_hysteresis_m}"
            )
        if not (math.isfinite(self.pad_hover_m) and 0.0 <= self.pad_hover_m <= 0.05):
            raise ValueError(f"pad_hover_m must be in [0, 0.05] m, got {self.pad_hover_m}")
        guard = self.envelope.max_down_force_n
        setpoint = self.contact_force_setpoint_n
        if not (
            math.isfinite(setpoint)
            and setpoint > 0.0
            and (setpoint < guard or not self.grasp_assist)
        ):
            raise ValueError(
                f"contact_force_setpoint_n must be > 0 and below the envelope's "
                f"max_down_force_n ({guard} N), got {self.contact_force_setpoint_n}"
            )
        if not (math.isfinite(self.alpha_gate_margin) and 0.0 <= self.alpha_gate_margin < 1.0):
            raise ValueError(f"alpha_gate_margin must be in [0, 1), got {self.alpha_gate_margin}")
        # (The belief's per-tick relaxation does not check these itself.)
        if not (math.isfinite(self.forget_rate) and 0.0 <= self.forget_rate <= 1.0):
            raise ValueError(f"forget_rate must be in [0, 1], got {self.forget_rate}")
        if not (math.isfinite(self.belief_floor) and self.belief_floor >= 0.0):
            raise ValueError(f"belief_floor must be ≥ 0, got {self.belief_floor}")

    def within_limits(self, max_speed_mps: float, max_rotation_radps: float) -> ControllerConfig:
        """These settings tightened to a rig's own limits (``rig.toml`` ``[robot]``).

        A rig can only make the controller slower, never faster: the TCP speed cap (and the
        robot's share of it) is the lower of the two, and the orientation correction is capped
        so that it never asks for more than the rig's rotation limit.

        Args:
            max_speed_mps: the rig's TCP speed limit [m/s].
            max_rotation_radps: the rig's TCP rotation limit [rad/s].
        """
        speed = min(self.envelope.max_speed_mps, max_speed_mps)
        envelope = replace(self.envelope, max_speed_mps=speed)
        # The orientation hold turns small errors at this gain; bound it by the rig's rotation
        # limit for a 0.25 rad error (far more than the hold ever sees).
        gain = min(self.orientation_gain_per_s, max_rotation_radps / 0.25)
        return replace(
            self,
            envelope=envelope,
            assist_max_speed_mps=min(self.assist_max_speed_mps, speed),
            orientation_gain_per_s=gain,
        )


@dataclass(frozen=True, init=False)
class TickRecord:
    """Everything one tick used and decided. Base frame, SI units, psi.

    The one schema of a tick: the station wraps it (``StationTick``), the loop publishes it, the
    3D view draws it, a sample stores it (``server.db.sample_writer.SampleRow.from_tick``) and a
    replay rebuilds it from the sample (``SampleRow.to_record``). A new field goes here, with
    its "no run yet" value in :meth:`empty`; a same-named ``SampleRow`` field (and its column)
    stores it.
    """

    t_s: float
    q_rad: FloatArray
    ee_m: FloatArray
    grasp_pos_m: FloatArray
    a_h: FloatArray
    a_r: FloatArray
    a: FloatArray
    alpha: float
    belief: FloatArray
    objects: tuple[str, ...]
    grasps: tuple[str, ...]
    force_n: float
    pressure_psi: float
    pressure_setpoint_psi: float
    gripper_width_m: float
    input_active: bool
    over_table: bool
    estop: bool
    mode: Mode
    dq_radps: FloatArray
    flags: EnvelopeFlags = field(default_factory=EnvelopeFlags)
    #: What the robot's share was doing: "off" (Human mode, or a grasp engaged away from the
    #: inferred target), "reach" (Eq. 8 toward the belief), "near" (within the grasp-phase
    #: radius of an object that is not the inferred one: no assistance), "grasp" (align, hold,
    #: contact force) or "carry" (after lift-off: the operator alone).
    assist_phase: AssistPhase = "off"
    #: The upward contact force [N] the tick read from the external wrench.
    contact_force_n: float = 0.0

    # An explicit __init__ (the dataclass's own is not generated): compiled, it sets the fields
    # directly, where the generated one stays interpreted (riso_control/_native.py).
    def __init__(
        self,
        t_s: float,
        q_rad: FloatArray,
        ee_m: FloatArray,
        grasp_pos_m: FloatArray,
        a_h: FloatArray,
        a_r: FloatArray,
        a: FloatArray,
        alpha: float,
        belief: FloatArray,
        objects: tuple[str, ...],
        grasps: tuple[str, ...],
        force_n: float,
        pressure_psi: float,
        pressure_setpoint_psi: float,
        gripper_width_m: float,
        input_active: bool,
        over_table: bool,
        estop: bool,
        mode: Mode,
        dq_radps: FloatArray,
        flags: EnvelopeFlags | None = None,
        assist_phase: AssistPhase = "off",
        contact_force_n: float = 0.0,
    ) -> None:
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "q_rad", q_rad)
        object.__setattr__(self, "ee_m", ee_m)
        object.__setattr__(self, "grasp_pos_m", grasp_pos_m)
        object.__setattr__(self, "a_h", a_h)
        object.__setattr__(self, "a_r", a_r)
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "belief", belief)
        object.__setattr__(self, "objects", objects)
        object.__setattr__(self, "grasps", grasps)
        object.__setattr__(self, "force_n", force_n)
        object.__setattr__(self, "pressure_psi", pressure_psi)
        object.__setattr__(self, "pressure_setpoint_psi", pressure_setpoint_psi)
        object.__setattr__(self, "gripper_width_m", gripper_width_m)
        object.__setattr__(self, "input_active", input_active)
        object.__setattr__(self, "over_table", over_table)
        object.__setattr__(self, "estop", estop)
        object.__setattr__(self, "mode", mode)
        object.__setattr__(self, "dq_radps", dq_radps)
        object.__setattr__(self, "flags", EnvelopeFlags() if flags is None else flags)
        object.__setattr__(self, "assist_phase", assist_phase)
        object.__setattr__(self, "contact_force_n", contact_force_n)

    def top_hypotheses(self, k: int = 3) -> list[tuple[str, str, float]]:
        """The k most likely (object, grasp, probability)."""
        if self.belief.size == 0:
            return []
        flat = np.argsort(self.belief, axis=None)[::-1][:k]
        out = []
        for idx in flat:
            o, g = np.unravel_index(int(idx), self.belief.shape)
            out.append((self.objects[o], self.grasps[g], float(self.belief[o, g])))
        return out

    def inferred(self) -> tuple[str, str] | None:
        """The most likely (object, grasp), or None with no objects."""
        if self.belief.size == 0:
            return None
        o, g = divmod(int(self.belief.argmax()), self.belief.shape[1])
        return (self.objects[o], self.grasps[g])

    @classmethod
    def empty(
        cls,
        *,
        q_rad: npt.ArrayLike = kinematics.Q_HOME_RAD,
        gripper_width_m: float = HandParams().max_width_m,
        grasps: tuple[str, ...] = GRASP_NAMES,
        pads: kinematics.PadGeometry = kinematics.PadGeometry(),
    ) -> TickRecord:
        """The record of "no run yet": the arm still at ``q_rad`` (home by default) with the hand
        open, no objects (so an empty belief, shape (0, G)), no input, no assistance (Human
        mode, α = 1), no grip force or pressure commanded, nothing latched, and nothing that
        counts toward the metrics (``input_active`` and ``over_table`` false).

        A replayed tick (``SampleRow.to_record``) keeps these values in the fields its sample
        does not store.

        Args:
            q_rad: joint angles, shape (7,) [rad].
            gripper_width_m: the finger opening [m].
            grasps: the grasp frames' names (the belief's columns).
            pads: where the pads sit on the hand, for the grasp frames' positions.
        """
        q = np.array(q_rad, dtype=np.float64).reshape(7)
        tcp = kinematics.tcp_pose(q)
        return cls(
            t_s=0.0,
            q_rad=q,
            ee_m=tcp[:3, 3].copy(),
            grasp_pos_m=kinematics.grasp_frame_positions(tcp, gripper_width_m, pads),
            a_h=np.zeros(3),
            a_r=np.zeros(3),
            a=np.zeros(3),
            alpha=1.0,
            belief=np.zeros((0, len(grasps))),
            objects=(),
            grasps=grasps,
            force_n=0.0,
            pressure_psi=0.0,
            pressure_setpoint_psi=0.0,
            gripper_width_m=float(gripper_width_m),
            input_active=False,
            over_table=False,
            estop=False,
            mode="human",
            dq_radps=np.zeros(7),
        )


class Controller:
    """Holds the belief, the gripper setpoints and the e-stop latch between ticks."""

    def __init__(self, config: ControllerConfig = ControllerConfig()) -> None:
        self.config = config
        self.force_setpoint_n = 20.0
        self.pressure_setpoint_psi = 0.0
        self.estop = False
        self._names: tuple[str, ...] = ()
        self._targets = np.zeros((0, len(GRASP_NAMES), 3))
        # The targets again as rows of floats, (object, grasp) in row-major order, for the
        # per-tick distance checks (a loop over floats costs less than four ufunc calls).
        self._target_rows: list[list[float]] = []
        self._prior = np.zeros((0, len(GRASP_NAMES)))
        self.belief = np.zeros((0, len(GRASP_NAMES)))
        self._goal_rot = kinematics.tcp_pose(kinematics.Q_HOME_RAD)[:3, :3]
        # The grasp phase and the carry after lift-off persist between ticks (hysteresis).
        self._in_grasp = False
        self._carrying = False
        self._grasp_hypothesis: tuple[int, int] | None = None
        # The belief's most likely (object, grasp) and the belief array it was read from: the
        # belief is replaced when it changes, never written in place, so the same array has the
        # same answer (most ticks without input do not step it).
        self._top_of: FloatArray | None = None
        self._top: tuple[int, int] = (0, 0)

    # --- configuration -------------------------------------------------------------------------
    def set_mode(self, mode: Mode) -> None:
        self.config = _replace(self.config, mode=mode)

    def set_objects(self, objects: Sequence[ObjectView]) -> None:
        """Take the objects still on the table as the hypotheses; the belief restarts at the prior.

        Called whenever the set changes (an object was cleared or delivered).
        """
        live = [o for o in objects if o.status == "table"]
        names = tuple(o.name for o in live)
        if names == self._names:
            return
        if self.config.belief_floor * len(live) * len(GRASP_NAMES) > 1.0:
            raise ValueError(
                f"belief_floor {self.config.belief_floor} is above 1/(N·G) for {len(live)} objects"
            )
        self._names = names
        self._in_grasp = False
        self._grasp_hypothesis = None
        if not live:
            self._targets = np.zeros((0, len(GRASP_NAMES), 3))
            self._target_rows = []
            self._prior = np.zeros((0, len(GRASP_NAMES)))
            self.belief = self._prior.copy()
            return
        centres = np.array([o.centre_m for o in live])
        heights = np.array([o.height_m for o in live])
        self._targets = intent.grasp_targets(
            centres, heights, GRASP_KINDS, pad_hover_m=self.config.pad_hover_m
        )
        self._target_rows = self._targets.reshape(-1, 3).tolist()
        kinds = self.config.kind_prior or {}
        rows = np.array([kinds.get(o.grasp, self.config.grasp_prior) for o in live], dtype=float)
        self._prior = rows / rows.sum()
        self.belief = self._prior.copy()

    @property
    def object_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def targets(self) -> FloatArray:
        return self._targets

    def latch_estop(self) -> None:
        self.estop = True

    def reset_estop(self) -> None:
        self.estop = False

    # --- the tick ------------------------------------------------------------------------------
    def tick(self, state: RobotState, cmd: OperatorCommand) -> tuple[RobotCommand, TickRecord]:
        cfg = self.config
        dt = cfg.dt_s
        env = cfg.envelope
        if state.tcp_pose is not None and state.tcp_jacobian is not None:
            tcp, jac = state.tcp_pose, state.tcp_jacobian
        else:
            tcp, jac = kinematics.tcp_jacobian(state.q_rad)
        grasp_pos = kinematics.grasp_frame_positions(tcp, state.gripper_width_m, cfg.pads)
        if cmd.estop:
            self.estop = True
        # Bound the operator's action before anything uses it: an absurd value must not reach
        # the belief (where it would underflow every likelihood) any more than the arm.
        cap_h = env.max_speed_mps
        # Typed lists from .tolist() (which is Any to mypyc) keep the arithmetic below in C
        # doubles instead of boxed Python floats; the numbers are the same.
        h: list[float] = np.asarray(cmd.velocity_mps, dtype=np.float64).reshape(3).tolist()
        hx, hy, hz = h
        hx = min(max(hx, -cap_h), cap_h) if finite(hx) else 0.0
        hy = min(max(hy, -cap_h), cap_h) if finite(hy) else 0.0
        hz = min(max(hz, -cap_h), cap_h) if finite(hz) else 0.0
        h_speed = math.sqrt(hx * hx + hy * hy + hz * hz)
        if h_speed > cap_h:
            k = cap_h / h_speed
            hx, hy, hz, h_speed = hx * k, hy * k, hz * k, cap_h
        a_h = frozen3(hx, hy, hz)
        active = cmd.active and not self.estop
        has_objects = self.belief.size > 0
        if active and has_objects:
            # The posterior after a_H held for one period, then the drift back to the prior; a
            # posterior that is not finite is refused and the belief kept. (intent's
            # step_belief_unchecked, called without its Python frame: every array here is the
            # controller's own float64.)
            stepped, stepped_finite = intent.step_belief_entry(
                self.belief,
                self._targets,
                grasp_pos,
                a_h,
                dt,
                cfg.beta,
                self._prior,
                cfg.forget_rate,
                cfg.belief_floor,
            )
            if stepped_finite:
                self.belief = stepped
        holding = state.grasped or self.pressure_setpoint_psi < cfg.grip_threshold_psi
        force_up = float(state.wrench_ext[2])
        phase: AssistPhase = "off"
        a_r = ZERO3
        gate_open = True
        if cfg.mode == "shared" and has_objects:
            if cfg.alpha_gating:
                # The most likely object (summed over grasp types) against the uniform 1/N.
                marginal = self.belief.sum(axis=1)
                gate_open = float(marginal.max()) > 1.0 / marginal.size + cfg.alpha_gate_margin
            phase, a_r = self._assistance(grasp_pos, a_h, holding, force_up)
        elif cfg.mode == "shared":
            # No hypotheses: nothing to assist with. The conservative variant still applies its
            # α while no grasp is engaged, as it always did.
            self._in_grasp = self._carrying = False
            if not cfg.grasp_assist and (cfg.assist_while_holding or not holding):
                phase = "reach"
        if phase in ("off", "near", "carry") or not gate_open:
            alpha = 1.0
        elif cfg.arbitration == "confidence" and has_objects:
            alpha = intent.confidence_alpha(self.belief, alpha_max=1.0, alpha_min=cfg.alpha)
        else:
            alpha = cfg.alpha
        # Fresh input, even a released stick, lets the robot act (the paper's blend at every
        # tick); stale input and the e-stop stop everything. The conservative variant blends
        # only while the stick is deflected.
        blending = cmd.fresh and not self.estop
        if cfg.assist_only_with_input and not active:
            blending = False
        if blending:
            # a = α·a_H + (1 − α)·a_R, component by component in plain floats (the same
            # operations as on the arrays).
            r: list[float] = a_r.tolist()
            rx, ry, rz = r
            share_r = 1.0 - alpha
            ax, ay, az = (
                alpha * hx + share_r * rx,
                alpha * hy + share_r * ry,
                alpha * hz + share_r * rz,
            )
        else:
            ax = ay = az = 0.0
        # Direct gripper control: f ← f + Δf, P ← P + ΔP, clamped to the hardware's ranges.
        # A non-finite step is ignored rather than clamped: it must not drop a held object.
        if not self.estop and finite(cmd.d_force_n):
            self.force_setpoint_n = env.clamp_force(self.force_setpoint_n + cmd.d_force_n)
        if not self.estop and finite(cmd.d_pressure_psi):
            self.pressure_setpoint_psi = env.clamp_pressure(
                self.pressure_setpoint_psi + cmd.d_pressure_psi
            )
        finger: FingerAction = "hold"
        if cmd.close and not self.estop:
            finger = "close"
        elif cmd.open and not self.estop:
            finger = "open"
        (vx, vy, vz), flags = env.limit_velocity_xyz(ax, ay, az, grasp_pos, force_up, dt)
        v = frozen3(vx, vy, vz)
        if self.estop or not cmd.fresh or (not active and not (vx or vy or vz)):
            # Hold still: no drift from the orientation or posture terms while idle.
            dq = ZERO7
        else:
            # The twist [v; k·e], e the orientation error toward the goal, through the IK.
            dq = kinematics.dls_ik_toward(
                state.q_rad, jac, tcp, self._goal_rot, (vx, vy, vz),
                cfg.orientation_gain_per_s, dt, cfg.ik,
            )  # fmt: skip
        ee = tcp[:3, 3].copy()
        ee_xyz: list[float] = ee.tolist()
        ee_x, ee_y, _ = ee_xyz
        tx0, tx1, ty0, ty1 = cfg.table_xy_m
        over_table = tx0 <= ee_x <= tx1 and ty0 <= ee_y <= ty1
        command = RobotCommand(dq, self.force_setpoint_n, self.pressure_setpoint_psi, finger)
        record = TickRecord(
            t_s=state.t_s,
            q_rad=state.q_rad,
            ee_m=ee,
            grasp_pos_m=grasp_pos,
            a_h=a_h,
            a_r=a_r,
            a=v,
            alpha=alpha,
            # The belief array is replaced each update, never written in place: sharing is safe.
            belief=self.belief,
            objects=self._names,
            grasps=GRASP_NAMES,
            force_n=self.force_setpoint_n,
            pressure_psi=state.pressure_psi,
            pressure_setpoint_psi=self.pressure_setpoint_psi,
            gripper_width_m=state.gripper_width_m,
            input_active=bool(cmd.active),
            over_table=over_table,
            estop=self.estop,
            mode=cfg.mode,
            dq_radps=dq,
            flags=flags,
            assist_phase=phase,
            contact_force_n=force_up,
        )
        return command, record

    def _assistance(
        self, grasp_pos: FloatArray, a_h: FloatArray, holding: bool, force_up_n: float
    ) -> tuple[AssistPhase, FloatArray]:
        """The robot's action a_R [m/s], base frame, shape (3,), and the phase it comes from."""
        cfg = self.config
        if not cfg.grasp_assist:
            # Conservative: reach until a grasp is engaged, then nothing.
            if holding and not cfg.assist_while_holding:
                return "off", ZERO3
            return "reach", self._reach(grasp_pos, a_h)
        if self._carrying and not holding:
            self._carrying = False  # released: reaching starts again
        if self._carrying:
            return "carry", ZERO3
        touching = holding or force_up_n >= cfg.grasp_contact_latch_n
        if self._in_grasp and touching and self._grasp_hypothesis is not None:
            o, g = self._grasp_hypothesis
        else:
            o, g = self._most_likely()
        frames: list[list[float]] = grasp_pos.tolist()
        tx, ty, tz = self._target_rows[o * _N_GRASPS + g]
        fx, fy, fz = frames[g]
        radius = cfg.grasp_phase_radius_m + (
            cfg.grasp_phase_hysteresis_m if self._in_grasp else 0.0
        )
        dx, dy, dz = tx - fx, ty - fy, tz - fz
        self._in_grasp = dx * dx + dy * dy + dz * dz <= radius * radius
        self._grasp_hypothesis = (o, g) if self._in_grasp else None
        if not self._in_grasp:
            if holding and not cfg.assist_while_holding:
                # A grasp engaged away from the inferred target: the operator drives alone.
                return "off", ZERO3
            r2 = cfg.grasp_phase_radius_m**2
            if _nearest_sq_m2(self._target_rows, frames) <= r2:
                # The authors' code gives no assistance within 5 cm of an object: the reach
                # toward the belief must not fight a contact the operator is making.
                return "near", ZERO3
            return "reach", self._reach(grasp_pos, a_h)
        if holding and a_h[2] > 0.0 and not cfg.assist_while_holding:
            # Lift-off: the operator raises what the grasp holds; they carry it alone.
            self._carrying = True
            self._in_grasp = False
            self._grasp_hypothesis = None
            return "carry", ZERO3
        k = cfg.align_gain_per_s
        vx, vy = k * dx, k * dy
        if GRASP_KINDS[g] == "soft":
            # (c) The contact-force law along z (the authors' code), from the measured wrench.
            if finite(force_up_n):
                vz = cfg.contact_force_gain_mps_per_n * (force_up_n - cfg.contact_force_setpoint_n)
                cap_z = cfg.contact_force_max_speed_mps
                vz = min(max(vz, -cap_z), cap_z)
            else:
                vz = 0.0
        else:
            vz = k * dz
        # (a) finish the horizontal alignment, (b) hold it while the pressure changes.
        return "grasp", _capped(vx, vy, vz, cfg.assist_max_speed_mps)

    def _most_likely(self) -> tuple[int, int]:
        """The belief's most likely (object index, grasp index)."""
        belief = self.belief
        if belief is not self._top_of:
            self._top_of = belief
            # The belief is (object, grasp) flattened row by row.
            self._top = divmod(int(belief.argmax()), _N_GRASPS)
        return self._top

    def _reach(self, grasp_pos: FloatArray, a_h: FloatArray) -> FloatArray:
        """Eq. 8 toward the belief-weighted targets, as a velocity [m/s] capped at the robot's
        top speed (and optionally at a multiple of the operator's current speed)."""
        cfg = self.config
        displacement = intent.assist_unchecked(
            self.belief, self._targets, grasp_pos, cfg.assist_mode
        )
        cap = cfg.assist_max_speed_mps
        if cfg.assist_speed_match is not None:
            h: list[float] = a_h.tolist()
            hx, hy, hz = h
            cap = min(cap, cfg.assist_speed_match * math.sqrt(hx * hx + hy * hy + hz * hz))
        # (Typed: .tolist() is Any to mypyc.) The gain times each component, as on the array.
        d: list[float] = displacement.tolist()
        gain = cfg.assist_gain_per_s
        return _capped(gain * d[0], gain * d[1], gain * d[2], cap)


def _nearest_sq_m2(target_rows: list[list[float]], frames: list[list[float]]) -> float:
    """The smallest squared distance [m²] from a target to its grasp frame: target row i is
    object i // G, grasp i % G for G frames. The same numbers as np.sum((targets − pos)²,
    axis=-1).min() (the sum runs x, y, z in order; a NaN wins)."""
    n_grasps = len(frames)
    best = math.inf
    for i, (tx, ty, tz) in enumerate(target_rows):
        fx, fy, fz = frames[i % n_grasps]
        dx, dy, dz = tx - fx, ty - fy, tz - fz
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best or d2 != d2:
            best = d2
            if d2 != d2:
                break
    return best


def _capped(x: float, y: float, z: float, cap_mps: float) -> FloatArray:
    """The velocity (x, y, z) [m/s], scaled down to ``cap_mps`` when faster, as a read-only
    array (a record's a_R)."""
    # In plain floats, not np.dot: BLAS picks its kernel by CPU, and the kernels round
    # differently (with or without FMA), so a study would not replay bit for bit elsewhere.
    speed = math.sqrt(x * x + y * y + z * z)
    if speed > cap_mps:
        k = cap_mps / speed
        return frozen3(x * k, y * k, z * k)
    return frozen3(x, y, z)


def _replace(config: ControllerConfig, **changes: object) -> ControllerConfig:
    from dataclasses import replace

    return replace(config, **changes)  # type: ignore[arg-type]


# Compiled (riso_control/_native.py), these need their own pickling.
_native.pickle_by_fields(ControllerConfig, TickRecord)
