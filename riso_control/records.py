"""The records that flow through the system: what a robot reports and what it is told to do.

Every backend (the simulator, the real rig) reports a ``RobotState`` and takes a ``RobotCommand``;
the controller turns one into the other and says why in a ``TickRecord``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from riso_control import _native

FloatArray = npt.NDArray[np.float64]
FingerAction = Literal["close", "open", "hold"]
#: Where an object is: on the table, held, delivered to the bin, dropped, or cleared away by the
#: experimenter after a failed attempt.
ObjectStatus = Literal["table", "held", "in_bin", "dropped", "cleared"]


@dataclass(frozen=True, init=False)
class RobotState:
    """What the hardware (or the simulator) reports each tick. Base frame, SI units, psi."""

    t_s: float
    q_rad: FloatArray
    dq_radps: FloatArray
    gripper_width_m: float
    grip_force_n: float
    pressure_psi: float
    #: Estimated external wrench on the end effector [N, N·m], [fx, fy, fz, tx, ty, tz]: the force
    #: the environment exerts on the robot (pressing down on the table reads fz > 0).
    wrench_ext: FloatArray = field(default_factory=lambda: np.zeros(6))
    grasped: bool = False
    #: The TCP pose (4, 4) and its Jacobian (6, 7), base frame, when the backend computes them
    #: anyway (the simulator does; libfranka's model does too). The controller computes them
    #: from ``q_rad`` when absent.
    tcp_pose: FloatArray | None = None
    tcp_jacobian: FloatArray | None = None

    # An explicit __init__ (the dataclass's own is not generated): compiled, it sets the fields
    # directly, where the generated one stays interpreted (riso_control/_native.py).
    def __init__(
        self,
        t_s: float,
        q_rad: FloatArray,
        dq_radps: FloatArray,
        gripper_width_m: float,
        grip_force_n: float,
        pressure_psi: float,
        wrench_ext: FloatArray | None = None,
        grasped: bool = False,
        tcp_pose: FloatArray | None = None,
        tcp_jacobian: FloatArray | None = None,
    ) -> None:
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "q_rad", q_rad)
        object.__setattr__(self, "dq_radps", dq_radps)
        object.__setattr__(self, "gripper_width_m", gripper_width_m)
        object.__setattr__(self, "grip_force_n", grip_force_n)
        object.__setattr__(self, "pressure_psi", pressure_psi)
        object.__setattr__(self, "wrench_ext", np.zeros(6) if wrench_ext is None else wrench_ext)
        object.__setattr__(self, "grasped", grasped)
        object.__setattr__(self, "tcp_pose", tcp_pose)
        object.__setattr__(self, "tcp_jacobian", tcp_jacobian)


@dataclass(frozen=True, init=False)
class RobotCommand:
    """What the controller asks of the hardware for one tick."""

    dq_radps: FloatArray
    grip_force_n: float
    pressure_setpoint_psi: float
    finger: FingerAction = "hold"

    # An explicit __init__ (the dataclass's own is not generated): compiled, it sets the fields
    # directly, where the generated one stays interpreted (riso_control/_native.py).
    def __init__(
        self,
        dq_radps: FloatArray,
        grip_force_n: float,
        pressure_setpoint_psi: float,
        finger: FingerAction = "hold",
    ) -> None:
        object.__setattr__(self, "dq_radps", dq_radps)
        object.__setattr__(self, "grip_force_n", grip_force_n)
        object.__setattr__(self, "pressure_setpoint_psi", pressure_setpoint_psi)
        object.__setattr__(self, "finger", finger)


@dataclass(frozen=True)
class ObjectView:
    """One object as the controller and the viewers see it (from the simulator or the camera)."""

    name: str
    grasp: str
    centre_m: FloatArray
    height_m: float
    yaw_rad: float
    status: ObjectStatus
    remaining: int = 1


@dataclass(frozen=True)
class WorldEvent:
    """Something the trial segmentation needs to know."""

    t_s: float
    kind: Literal["lifted", "landed", "slipped"]
    object: str
    grasp: str
    items: int = 1
    where: Literal["bin", "table", ""] = ""


# Compiled (riso_control/_native.py), these need their own pickling.
_native.pickle_by_fields(RobotState, RobotCommand, ObjectView, WorldEvent)
