"""The per-tick shared-control pipeline, the same for every caller (server loop, study simulator).

state → operator command → belief update → assistance → blend → safety envelope → IK → command,
returning one ``TickRecord`` of everything that went into the command, for logging.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from riso_control import intent, kinematics
from riso_control.input_mapping import OperatorCommand
from riso_control.physics import PadParams
from riso_control.records import FingerAction, ObjectView, RobotCommand, RobotState
from riso_control.safety import EnvelopeFlags, SafetyEnvelope

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]
Mode = Literal["human", "shared"]
GRASP_NAMES: tuple[str, ...] = ("rigid", "soft_1", "soft_2")
GRASP_KINDS: tuple[str, ...] = ("rigid", "soft", "soft")


_KIND_PRIOR: dict[str, tuple[float, ...]] = {"rigid": (0.8, 0.1, 0.1), "soft": (0.1, 0.45, 0.45)}


@dataclass(frozen=True)
class ControllerConfig:
    """How the robot shares control. Defaults are the paper's algorithm with our tuning.

    ``beta`` is the rationality in 1/m² applied per tick at ``dt_s``; ``alpha`` the operator's
    share in Shared mode (Human mode always uses α = 1); ``assist_gain_per_s`` turns the robot's
    displacement a_R [m] into a velocity [m/s] so that it blends with the operator's.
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
    #: Assist only while the operator gives input: the robot never moves on its own, and stops
    #: when the operator lets go of the sticks.
    assist_only_with_input: bool = True
    #: Once the operator has engaged a grasp (fingers closed on something, or the pads switched
    #: to grip), reaching is over: the robot stops pulling toward the objects on the table and
    #: the operator carries the object alone (α = 1) until it is released.
    assist_while_holding: bool = False
    grip_threshold_psi: float = PadParams().grip_threshold_psi
    forget_rate: float = 0.002
    belief_floor: float = 1e-6
    #: Prior weight of each grasp type (rigid, soft_1, soft_2) for objects of unknown kind.
    grasp_prior: tuple[float, ...] = (1.0, 1.0, 1.0)
    #: Prior weights for objects the catalog marks rigid or soft (the paper's tunable prior b⁰,
    #: favouring the grasp an object usually needs). ``None`` uses ``grasp_prior`` for all.
    kind_prior: dict[str, tuple[float, ...]] | None = field(default_factory=lambda: _KIND_PRIOR)
    pad_hover_m: float = 0.01
    orientation_gain_per_s: float = 2.0
    dt_s: float = 0.01
    envelope: SafetyEnvelope = SafetyEnvelope()
    ik: kinematics.IKConfig = kinematics.IKConfig()
    pads: kinematics.PadGeometry = kinematics.PadGeometry()
    #: Where the metrics count "over the table" [m], base frame: (x_min, x_max, y_min, y_max).
    table_xy_m: tuple[float, float, float, float] = (0.20, 0.80, -0.40, 0.40)

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if not (math.isfinite(self.beta) and self.beta >= 0.0):
            raise ValueError(f"beta must be ≥ 0, got {self.beta}")
        if self.mode not in ("human", "shared"):
            raise ValueError(f"mode must be 'human' or 'shared', got {self.mode!r}")
        if len(self.grasp_prior) != 1 + self.pads.count:
            raise ValueError("grasp_prior needs one weight per grasp type")


@dataclass(frozen=True)
class TickRecord:
    """Everything one tick used and decided. Base frame, SI units, psi."""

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


class Controller:
    """Holds the belief, the gripper setpoints and the e-stop latch between ticks."""

    def __init__(self, config: ControllerConfig = ControllerConfig()) -> None:
        self.config = config
        self.force_setpoint_n = 20.0
        self.pressure_setpoint_psi = 0.0
        self.estop = False
        self._names: tuple[str, ...] = ()
        self._targets = np.zeros((0, len(GRASP_NAMES), 3))
        self._prior = np.zeros((0, len(GRASP_NAMES)))
        self.belief = np.zeros((0, len(GRASP_NAMES)))
        self._goal_rot = kinematics.tcp_pose(kinematics.Q_HOME_RAD)[:3, :3]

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
        self._names = names
        if not live:
            self._targets = np.zeros((0, len(GRASP_NAMES), 3))
            self._prior = np.zeros((0, len(GRASP_NAMES)))
            self.belief = self._prior.copy()
            return
        centres = np.array([o.centre_m for o in live])
        heights = np.array([o.height_m for o in live])
        self._targets = intent.grasp_targets(
            centres, heights, GRASP_KINDS, pad_hover_m=self.config.pad_hover_m
        )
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
        hx, hy, hz = (
            min(max(c, -cap_h), cap_h) if math.isfinite(c) else 0.0
            for c in np.asarray(cmd.velocity_mps, dtype=np.float64).reshape(3).tolist()
        )
        h_speed = math.sqrt(hx * hx + hy * hy + hz * hz)
        if h_speed > cap_h:
            k = cap_h / h_speed
            hx, hy, hz, h_speed = hx * k, hy * k, hz * k, cap_h
        a_h = np.array([hx, hy, hz])
        active = cmd.active and not self.estop
        has_objects = self.belief.size > 0
        if active and has_objects:
            nxt = grasp_pos + a_h * dt
            post = intent.posterior_unchecked(self.belief, self._targets, grasp_pos, nxt, cfg.beta)
            if np.isfinite(post).all():
                self.belief = intent.relax_belief(
                    post, self._prior, forget_rate=cfg.forget_rate, floor=cfg.belief_floor
                )
        holding = state.grasped or self.pressure_setpoint_psi < cfg.grip_threshold_psi
        assisting = cfg.mode == "shared" and (cfg.assist_while_holding or not holding)
        if has_objects and assisting:
            displacement = intent.assist_unchecked(
                self.belief, self._targets, grasp_pos, cfg.assist_mode
            )
            a_r = cfg.assist_gain_per_s * displacement
            speed = math.sqrt(float(a_r @ a_r))
            cap = cfg.assist_max_speed_mps
            if cfg.assist_speed_match is not None:
                cap = min(cap, cfg.assist_speed_match * h_speed)
            if speed > cap:
                a_r *= cap / speed
        else:
            a_r = np.zeros(3)
        if not assisting:
            alpha = 1.0
        elif cfg.arbitration == "confidence" and has_objects:
            alpha = intent.confidence_alpha(self.belief, alpha_max=1.0, alpha_min=cfg.alpha)
        else:
            alpha = cfg.alpha
        if active or not cfg.assist_only_with_input:
            a = alpha * a_h + (1.0 - alpha) * a_r
        else:
            a = np.zeros(3)
        if self.estop:
            a = np.zeros(3)
        # Direct gripper control: f ← f + Δf, P ← P + ΔP, clamped to the hardware's ranges.
        # A non-finite step is ignored rather than clamped: it must not drop a held object.
        if not self.estop and math.isfinite(cmd.d_force_n):
            self.force_setpoint_n = env.clamp_force(self.force_setpoint_n + cmd.d_force_n)
        if not self.estop and math.isfinite(cmd.d_pressure_psi):
            self.pressure_setpoint_psi = env.clamp_pressure(
                self.pressure_setpoint_psi + cmd.d_pressure_psi
            )
        finger: FingerAction = "hold"
        if cmd.close and not self.estop:
            finger = "close"
        elif cmd.open and not self.estop:
            finger = "open"
        v, flags = env.limit_velocity(a, grasp_pos, float(state.wrench_ext[2]), dt)
        if self.estop or (not active and not (v[0] or v[1] or v[2])):
            # Hold still: no drift from the orientation or posture terms while idle.
            dq = np.zeros(7)
        else:
            omega = cfg.orientation_gain_per_s * kinematics.rotation_error(
                tcp[:3, :3], self._goal_rot
            )
            dq = kinematics.dls_ik(state.q_rad, jac, np.concatenate([v, omega]), dt, cfg.ik)
        ee = tcp[:3, 3].copy()
        tx0, tx1, ty0, ty1 = cfg.table_xy_m
        over_table = tx0 <= ee[0] <= tx1 and ty0 <= ee[1] <= ty1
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
        )
        return command, record


def _replace(config: ControllerConfig, **changes: object) -> ControllerConfig:
    from dataclasses import replace

    return replace(config, **changes)  # type: ignore[arg-type]
