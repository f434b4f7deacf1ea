"""The pydantic schemas: the one contract between the browser (and any client) and the server."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator

from riso_control.scene import Box2, SceneGeometry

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
    # Strict: a coded outcome is true or false, never a number (`0.0` was taken as false).
    success: StrictBool | None = None
    failure_reason: str | None = Field(default=None, max_length=500, pattern=NO_NUL)
    note: str | None = Field(default=None, max_length=2000, pattern=NO_NUL)


class RunGapPublic(BaseModel):
    """A missing stretch of a run: ``lost`` ticks (exact range) or a ``restart``'s downtime."""

    kind: str
    first_tick: int | None
    last_tick: int | None
    started_unix_s: float | None
    ended_unix_s: float | None
    reason: str | None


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
    #: The station (rig or simulator) that records the run.
    station: str = ""
    #: False when ticks of the run could be stored nowhere; ``gaps`` says which.
    data_complete: bool = True
    #: Ticks that started a whole period late, and the longest measured period [s].
    loop_overruns: int | None = None
    loop_dt_max_s: float | None = None
    gaps: list[RunGapPublic] = []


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
    #: Optional (an addition to the contract's frame): presses per button since this socket
    #: opened, counted by the console from every edge it saw between sends, so that a tap too
    #: short for any snapshot to show is still one press. The bound only keeps the number sane.
    presses: list[Annotated[int, Field(ge=0, le=2**31)]] | None = Field(
        default=None, min_length=17, max_length=17
    )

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

    type: Literal["estop", "status", "ping", "takeover"]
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
    #: Storage faults the operator must see at once (disk full, database gone, samples lost),
    #: as short sentences; empty when every sample is being kept.
    alerts: list[str] = []
    #: The station that serves this loop.
    station: str = ""


class ControlMessage(BaseModel):
    """Server → console: whether this socket controls its run (sent on connect and on change).

    ``role`` is ``"controller"`` (its input drives the arm while the run runs) or ``"viewer"``
    (state only); ``reason`` says why: ``"connected"`` (the first message), ``"taken_over"``
    (another console of the run sent ``takeover``) or ``"granted"`` (this socket sent
    ``takeover``, or the controlling tab closed and this one was the run's oldest).
    """

    type: Literal["control"] = "control"
    role: Literal["controller", "viewer"]
    reason: str


class AreaPublic(BaseModel):
    """An axis-aligned rectangle of the table plane, base frame [m] (a ``scene.Box2``)."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float

    @classmethod
    def from_box(cls, box: Box2) -> AreaPublic:
        return cls(x_min_m=box.x_min, x_max_m=box.x_max, y_min_m=box.y_min, y_max_m=box.y_max)


class SceneMessage(BaseModel):
    """Server → console, first on every socket: the table and the bin the station's runs use,
    derived from its ``riso_control.scene.SceneGeometry``, so that the console draws the real
    scene rather than a copy of it. Base frame (x forward, y left), metres; the arm's base is at
    the origin."""

    type: Literal["scene"] = "scene"
    table: AreaPublic
    #: Where the objects are laid out, inside the table.
    placement: AreaPublic
    bin: AreaPublic
    table_z_m: float
    bin_height_m: float

    @classmethod
    def from_geometry(cls, scene: SceneGeometry) -> SceneMessage:
        return cls(
            table=AreaPublic.from_box(scene.table),
            placement=AreaPublic.from_box(scene.placement),
            bin=AreaPublic.from_box(scene.bin),
            table_z_m=scene.table_z_m,
            bin_height_m=scene.bin_height_m,
        )


class EstopRequest(StrictModel):
    source: str = Field(default="api", max_length=32)


class Health(BaseModel):
    status: Literal["ok"] = "ok"


# --- console links ---------------------------------------------------------------------------
class LinkStatusQuery(StrictModel):
    """The console asks what its link is after the socket refused it."""

    token: str = Field(max_length=200)


class LinkStatus(BaseModel):
    """What a console link opens: the run's status, or ``invalid`` for a token no run has (never
    issued, or replaced by a re-issued link)."""

    status: Literal["ready", "running", "finished", "interrupted", "aborted", "invalid"]
