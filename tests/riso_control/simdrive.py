"""Drive the simulator the way a controller would: joint velocities from ``kinematics.dls_ik``.

Used by the end-to-end grasp tests, so that they exercise the simulator's own kinematics, contact
and pad physics rather than any shortcut into its internals.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from riso_control import kinematics
from riso_control.catalog import ObjectSpec
from riso_control.records import FingerAction, RobotCommand
from riso_control.scene import Placement
from riso_control.sim import Simulator, WorldEvent

FloatArray = npt.NDArray[np.float64]
GRASP_INDEX = {"rigid": 0, "soft_1": 1, "soft_2": 2}


@dataclass
class Driver:
    """A position servo on one grasp frame, with the hand held pointing down."""

    sim: Simulator
    pressure_setpoint_psi: float = 0.0
    grip_force_n: float = 0.0
    finger: FingerAction = "hold"
    events: list[WorldEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._goal_rot = kinematics.tcp_pose(kinematics.Q_HOME_RAD)[:3, :3]

    def step(self, dq: FloatArray | None = None) -> None:
        cmd = RobotCommand(
            np.zeros(7) if dq is None else dq,
            self.grip_force_n,
            self.pressure_setpoint_psi,
            self.finger,
        )
        self.sim.apply(cmd)
        self.events.extend(self.sim.step())

    def wait(self, seconds: float) -> None:
        for _ in range(round(seconds / self.sim.config.dt_s)):
            self.step()

    def move(
        self,
        frame: str,
        target_m: tuple[float, float, float],
        *,
        speed_mps: float = 0.1,
        tol_m: float = 2e-4,
        max_s: float = 10.0,
    ) -> None:
        """Servo grasp frame ``frame`` to ``target_m`` (base frame), then stop."""
        dt = self.sim.config.dt_s
        k = GRASP_INDEX[frame]
        target = np.asarray(target_m, dtype=np.float64)
        for _ in range(round(max_s / dt)):
            err = target - self.sim.grasp_positions[k]
            if float(np.linalg.norm(err)) <= tol_m:
                self.step()
                return
            v = err / dt * 0.5  # close half the gap per tick, at most speed_mps
            speed = float(np.linalg.norm(v))
            if speed > speed_mps:
                v *= speed_mps / speed
            tcp, jac = kinematics.tcp_jacobian(self.sim.q)
            omega = 2.0 * kinematics.rotation_error(tcp[:3, :3], self._goal_rot)
            # The grasp frame is rigidly attached: its linear velocity is the TCP's plus ω × r.
            r = self.sim.grasp_positions[k] - tcp[:3, 3]
            v_tcp = v - np.cross(omega, r)
            dq = kinematics.dls_ik(self.sim.q, jac, np.concatenate([v_tcp, omega]), dt)
            self.step(dq)
        raise AssertionError(
            f"could not bring {frame} to {target_m}: at {self.sim.grasp_positions[k]}"
        )

    def lifted(self, name: str) -> list[WorldEvent]:
        return [e for e in self.events if e.kind == "lifted" and e.object == name]


def single_object_sim(spec: ObjectSpec, x_m: float, y_m: float) -> tuple[Simulator, Driver]:
    sim = Simulator((spec,), [Placement(spec.name, x_m, y_m, 0.0)])
    return sim, Driver(sim)


def object_state(sim: Simulator, name: str) -> tuple[str, FloatArray]:
    """(status, centre) of one object as the simulator reports it."""
    for view in sim.object_views():
        if view.name == name:
            return view.status, view.centre_m
    raise KeyError(name)
