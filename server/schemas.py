"""The pydantic schemas: the one contract between the browser (and any client) and the server."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

Condition = Literal["human", "shared"]
RunStatus = Literal["ready", "running", "finished", "interrupted", "aborted"]


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid")


#: Free text a client sends to be stored: anything but NUL. PostgreSQL text columns cannot hold
#: U+0000 (the insert fails, a 500) while SQLite stores it, so it is refused here for both.
NO_NUL = r"^[^\x00]*$"


# --- studies ---------------------------------------------------------------------------------
class StudyCreate(StrictModel):
    name: str = Field(min_length=1, max_length=200, pattern=NO_NUL)
    protocol: Literal["riso-2023"] = "riso-2023"


class StudyPublic(BaseModel):
    id: int
    name: str
    protocol: str
    conditions: list[str]
    objects: list[dict[str, str]]
    alpha: float
    beta: float
    spec: dict[str, Any]
    created_at: datetime
    participants: int = 0


# --- participants ----------------------------------------------------------------------------
class ParticipantCreate(StrictModel):
    # Pseudonymous codes only: letters, digits, '-' and '_' (no names, no e-mail addresses).
    code: str = Field(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_-]+$")


class ParticipantPublic(BaseModel):
    id: int
    study_id: int
    code: str
    position: int
    condition_order: list[str]
    next_condition: str | None
    runs: list[int] = []


# --- runs ------------------------------------------------------------------------------------
class RunCreate(StrictModel):
    condition: Condition
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1)


class Metrics(BaseModel):
    success: float | None = None
    grasp_time_s: float | None = None
    grasp_distance_m: float | None = None
    input_time_s: float | None = None


class TrialPublic(BaseModel):
    id: int
    run_id: int
    index: int
    object: str
    grasp: str
    inferred_grasp: str | None
    started_t_s: float
    ended_t_s: float | None
    auto_success: bool | None
    auto_failure_reason: str | None
    coded_success: bool | None
    coded_failure_reason: str | None
    success: bool | None
    failure_reason: str | None
    note: str | None
    duration_s: float | None
    distance_m: float | None
    input_time_s: float | None
    items_delivered: int | None


class TrialUpdate(StrictModel):
    success: bool | None = None
    failure_reason: str | None = Field(default=None, max_length=500, pattern=NO_NUL)
    note: str | None = Field(default=None, max_length=2000, pattern=NO_NUL)


class RunPublic(BaseModel):
    id: int
    participant_id: int
    participant: str
    study_id: int
    condition: str
    status: str
    seed: int
    layout: list[dict[str, Any]]
    simulated: bool
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    n_objects: int
    next_object_index: int
    metrics: Metrics
    trials: list[TrialPublic] = []


class RunCreated(RunPublic):
    operator_token: str


# --- operator WebSocket ----------------------------------------------------------------------
def _finite(values: list[float]) -> list[float]:
    if not all(math.isfinite(v) for v in values):
        raise ValueError("values must be finite numbers")
    return values


class GamepadFrame(StrictModel):
    """A gamepad snapshot from the console (W3C standard layout)."""

    # Strict types: in lax mode pydantic turned `"seq": "7"`, `"seq": 7.0` or `"axes": ["1", ...]`
    # into valid input, so a frame the contract calls malformed moved the arm. The console sends
    # JSON numbers (an integer is a valid float; a string or a boolean is not).
    model_config = ConfigDict(extra="forbid", strict=True)

    type: Literal["gamepad"]
    seq: int = Field(ge=0, le=2**53)
    t_ms: float
    axes: list[float] = Field(min_length=4, max_length=4)
    buttons: list[float] = Field(min_length=17, max_length=17)

    @field_validator("axes")
    @classmethod
    def _axes_range(cls, v: list[float]) -> list[float]:
        _finite(v)
        if any(not -1.0 <= x <= 1.0 for x in v):
            raise ValueError("axes must be in -1..1")
        return v

    @field_validator("buttons")
    @classmethod
    def _buttons_range(cls, v: list[float]) -> list[float]:
        _finite(v)
        if any(not 0.0 <= x <= 1.0 for x in v):
            raise ValueError("buttons must be in 0..1")
        return v

    @field_validator("t_ms")
    @classmethod
    def _t_finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("t_ms must be finite")
        return v


class ControlFrame(StrictModel):
    """Console status and commands besides the gamepad: e-stop, tab visibility, pad presence."""

    # Strict for the same reason as GamepadFrame: `"visible": "no"` or `0` must not hide the tab.
    model_config = ConfigDict(extra="forbid", strict=True)

    type: Literal["estop", "status", "ping"]
    visible: bool | None = None
    gamepad_connected: bool | None = None
    # Echoed in the pong: NaN or Infinity would make the reply invalid JSON for the browser.
    t_ms: float | None = Field(default=None, allow_inf_nan=False)


class BeliefPublic(BaseModel):
    objects: list[str]
    grasps: list[str]
    p: list[list[float]]


class StateMessage(BaseModel):
    type: Literal["state"] = "state"
    seq: int
    t_s: float
    ee: list[float]
    velocity: list[float]
    force_n: float
    pressure_psi: float
    mode: Literal["human", "shared"]
    alpha: float
    belief: BeliefPublic
    estop: bool
    run_status: str
    run_id: int | None = None
    gripper_width_m: float = 0.0
    pressure_setpoint_psi: float = 0.0
    input_active: bool = False
    input_fresh: bool = False
    trial: dict[str, Any] | None = None
    objects: list[dict[str, Any]] = []
    top: list[dict[str, Any]] = []
    a_h: list[float] = []
    a_r: list[float] = []


class EstopRequest(StrictModel):
    source: str = Field(default="api", max_length=32)


class Health(BaseModel):
    status: Literal["ok"] = "ok"
