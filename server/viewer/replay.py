"""Replaying a recorded run: its samples, layout, events and trials read back from the database
and turned back into the live view's per-tick ``TickRecord`` s and object views, so that a
replay is drawn by exactly the same code (:func:`server.viewer.scene.build_scene`) as the live
view.

The samples-to-records part is pure (unit-tested without a database or a browser); only
:func:`finished_run_ids` and :func:`load_recorded_run` touch the database.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from riso_control import kinematics
from riso_control.catalog import ObjectSpec
from riso_control.controller import GRASP_NAMES, Mode, TickRecord
from riso_control.records import ObjectStatus, ObjectView
from server.db import models
from server.db.packing import unpack_f32
from server.db.sample_writer import SAMPLE_COLUMNS, SampleRow

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PlacedObject:
    """An object of a run's layout: where it started (base frame) and its catalog size."""

    name: str
    grasp: str
    x_m: float
    y_m: float
    yaw_rad: float
    height_m: float


@dataclass(frozen=True)
class RecordedEvent:
    """A world event of a run (``lifted``, ``landed``, ``slipped``), t_s since the run start."""

    t_s: float
    kind: str
    object: str
    grasp: str = ""
    where: str = ""


@dataclass(frozen=True)
class RecordedTrial:
    index: int
    object: str
    started_t_s: float
    ended_t_s: float | None
    success: bool | None


@dataclass
class RecordedRun:
    """A finished run's samples, one stored ``SampleRow`` per tick, plus its layout, events and
    trials. Each tick is rebuilt as the ``TickRecord`` it was (:meth:`state_at`) when drawn.

    ``t_s`` (T,) and ``trial_index`` (T,), −1 for "no trial", are the samples' clock and trial
    as arrays, for seeking.
    """

    run_id: int
    samples: Sequence[SampleRow]
    layout: tuple[PlacedObject, ...]
    events: tuple[RecordedEvent, ...] = ()
    trials: tuple[RecordedTrial, ...] = ()
    grasps: tuple[str, ...] = GRASP_NAMES
    pads: kinematics.PadGeometry = field(default_factory=kinematics.PadGeometry)
    #: The run's condition, which every replayed record carries.
    mode: Mode = "human"
    #: Where the run's controller aimed a pad above an object [m] (its configuration in the
    #: run's provenance); ``None`` for a run recorded without one (the view's default then).
    pad_hover_m: float | None = None
    t_s: FloatArray = field(init=False)
    trial_index: npt.NDArray[np.int64] = field(init=False)

    def __post_init__(self) -> None:
        self.t_s = np.array([s.t_s for s in self.samples], dtype=np.float64)
        self.trial_index = np.array(
            [-1 if s.trial_index is None else s.trial_index for s in self.samples], dtype=np.int64
        )

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def index_at(self, t_s: float) -> int:
        """The last tick at or before ``t_s`` (clamped to the run)."""
        i = int(np.searchsorted(self.t_s, t_s, side="right")) - 1
        return min(max(i, 0), len(self) - 1)

    def trial_start_index(self, trial: int) -> int | None:
        """The first tick of trial ``trial`` (by the samples' trial index), or None."""
        hits = np.flatnonzero(self.trial_index == trial)
        return int(hits[0]) if hits.size else None

    def trial_at(self, i: int) -> int | None:
        """The trial under way at tick ``i``, if any."""
        trial = int(self.trial_index[i])
        return trial if trial >= 0 else None

    def _grasp_positions(self, i: int) -> FloatArray:
        row = self.samples[i]
        tcp = kinematics.tcp_pose(unpack_f32(row.q_rad).astype(np.float64))
        return kinematics.grasp_frame_positions(tcp, row.gripper_width_m, self.pads)

    def objects_at(self, i: int) -> tuple[ObjectView, ...]:
        """Every object at tick ``i``, replayed from the layout and the events.

        A ``lifted`` object rides with the grasp frame that lifted it, at the offset it had when
        it was lifted; ``landed`` puts it down where it was let go (in the bin or on the table);
        a failed trial's object is cleared at the trial's end, as the station does.
        """
        t = float(self.t_s[i])
        state: dict[str, tuple[ObjectStatus, FloatArray, int, FloatArray]] = {}
        for p in self.layout:
            centre = np.array([p.x_m, p.y_m, 0.5 * p.height_m])
            state[p.name] = ("table", centre, -1, np.zeros(3))
        heights = {p.name: p.height_m for p in self.layout}
        changes: list[tuple[float, int, str, str, str, str]] = []
        for ev in self.events:
            changes.append((ev.t_s, 0, ev.kind, ev.object, ev.grasp, ev.where))
        for tr in self.trials:
            if tr.ended_t_s is not None and tr.success is False and tr.object:
                changes.append((tr.ended_t_s, 1, "cleared", tr.object, "", ""))
        changes.sort(key=lambda c: (c[0], c[1]))
        for when, _, kind, name, grasp, where in changes:
            if when > t or name not in state:
                continue
            status, centre, held_by, offset = state[name]
            j = self.index_at(when)
            if kind == "lifted":
                g = self.grasps.index(grasp) if grasp in self.grasps else 0
                offset = centre - self._grasp_positions(j)[g]
                state[name] = ("held", centre, g, offset)
            elif kind in ("landed", "slipped"):
                if held_by >= 0:
                    centre = self._grasp_positions(j)[held_by] + offset
                # Objects come to rest on the floor (table top or bin floor, both at z = 0).
                centre = np.array([centre[0], centre[1], 0.5 * heights[name]])
                status = "in_bin" if where == "bin" else "table"
                if kind == "slipped" and not where:
                    status = "table"
                state[name] = (status, centre, -1, np.zeros(3))
            elif kind == "cleared":
                state[name] = ("cleared", centre, -1, np.zeros(3))
        out = []
        grasp_now: FloatArray | None = None
        for p in self.layout:
            status, centre, held_by, offset = state[p.name]
            if status == "held":
                if grasp_now is None:
                    grasp_now = self._grasp_positions(i)
                centre = grasp_now[held_by] + offset
            out.append(
                ObjectView(
                    name=p.name,
                    grasp=p.grasp,
                    centre_m=centre,
                    height_m=p.height_m,
                    yaw_rad=p.yaw_rad,
                    status=status,
                    remaining=0 if status == "cleared" else 1,
                )
            )
        return tuple(out)

    def state_at(self, i: int) -> TickRecord:
        """Tick ``i`` as the ``TickRecord`` it was (``SampleRow.to_record``), on the run's clock.

        The belief's rows are the objects on the table at that tick in layout order (the
        controller's order); if the recorded row count disagrees, generic labels stand in.
        """
        row = self.samples[i]
        on_table = tuple(v.name for v in self.objects_at(i) if v.status == "table")
        names = on_table if len(on_table) == row.belief_n else tuple(
            f"object {k + 1}" for k in range(row.belief_n)
        )  # fmt: skip
        grasps = self.grasps if len(self.grasps) == row.belief_g else tuple(
            f"grasp {k + 1}" for k in range(row.belief_g)
        )  # fmt: skip
        return row.to_record(objects=names, grasps=grasps, mode=self.mode, pads=self.pads)


@dataclass
class ReplayClock:
    """Where a replay is on its timeline: play/pause, speed, scrub, jump to a trial.

    Pure bookkeeping, advanced by the viewer's writer thread with the wall time between frames.
    """

    run: RecordedRun
    playing: bool = False
    speed: float = 1.0
    t_s: float = 0.0

    def __post_init__(self) -> None:
        self.t_s = float(self.run.t_s[0]) if len(self.run) else 0.0

    @property
    def index(self) -> int:
        return self.run.index_at(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.run.t_s[-1]) if len(self.run) else 0.0

    def advance(self, wall_dt_s: float) -> None:
        """Move on by ``wall_dt_s`` × speed while playing; stop at the end."""
        if not self.playing:
            return
        self.t_s = min(self.t_s + wall_dt_s * self.speed, self.duration_s)
        if self.t_s >= self.duration_s:
            self.playing = False

    def seek(self, t_s: float) -> None:
        self.t_s = min(max(t_s, float(self.run.t_s[0])), self.duration_s)

    def jump_to_trial(self, trial: int) -> bool:
        """Seek to the first tick of a trial; False when the run has no such trial."""
        i = self.run.trial_start_index(trial)
        if i is None:
            return False
        self.t_s = float(self.run.t_s[i])
        return True


def trial_indices(run: RecordedRun) -> list[int]:
    """The trial numbers that occur in a run's samples, ascending."""
    return sorted({int(k) for k in np.unique(run.trial_index) if k >= 0})


# --- loading from the database ----------------------------------------------------------------
def finished_run_ids(sessions: sessionmaker[Session]) -> list[int]:
    """Ids of the runs that can be replayed (finished, aborted or interrupted), newest first."""
    with sessions() as session:
        rows = session.scalars(
            sa.select(models.Run.id)
            .where(models.Run.status.in_(("finished", "aborted", "interrupted")))
            .order_by(models.Run.id.desc())
        ).all()
    return [int(r) for r in rows]


def load_recorded_run(
    sessions: sessionmaker[Session], run_id: int, catalog: Mapping[str, ObjectSpec]
) -> RecordedRun:
    """Read a run's samples, layout, world events and trials back into a ``RecordedRun``.

    Raises:
        LookupError: when the run does not exist or has no samples.
    """
    with sessions() as session:
        run = session.get(models.Run, run_id)
        if run is None:
            raise LookupError(f"run {run_id} does not exist")
        table = models.Sample.__table__
        samples = [
            SampleRow(*values)
            for values in session.execute(
                sa.select(*(table.c[name] for name in SAMPLE_COLUMNS))
                .where(table.c.run_id == run_id)
                .order_by(table.c.tick)
            )
        ]
        if not samples:
            raise LookupError(f"run {run_id} has no samples")
        layout = []
        for entry in run.layout or []:
            spec = catalog.get(str(entry["name"]))
            layout.append(
                PlacedObject(
                    name=str(entry["name"]),
                    grasp=spec.grasp if spec else "rigid",
                    x_m=float(entry["x_m"]),
                    y_m=float(entry["y_m"]),
                    yaw_rad=float(entry["yaw_rad"]),
                    height_m=spec.height_m if spec else 0.05,
                )
            )
        events = tuple(
            RecordedEvent(
                t_s=float(e.t_s),
                kind=e.kind,
                object=str(e.data.get("object", "")),
                grasp=str(e.data.get("grasp", "")),
                where=str(e.data.get("where", "")),
            )
            for e in session.scalars(
                sa.select(models.Event)
                .where(models.Event.run_id == run_id)
                .where(models.Event.kind.in_(("lifted", "landed", "slipped")))
                .order_by(models.Event.t_s, models.Event.id)
            )
            if e.t_s is not None
        )
        trials = tuple(
            RecordedTrial(t.index, t.object, t.started_t_s, t.ended_t_s, t.success)
            for t in run.trials
        )
        return RecordedRun(
            run_id=run_id,
            samples=samples,
            mode="shared" if run.condition == "shared" else "human",
            pad_hover_m=_recorded_pad_hover_m(run.provenance, run.condition),
            layout=tuple(layout),
            events=events,
            trials=trials,
        )


def _recorded_pad_hover_m(provenance: Any, condition: str) -> float | None:
    """The ``pad_hover_m`` of the controller a run's provenance records for its condition.

    ``None`` when the run has no provenance (recorded before it was kept) or the value is
    missing or not a finite number in [0, 0.05] m (the range ``ControllerConfig`` accepts).
    """
    if not isinstance(provenance, dict):
        return None
    controller = provenance.get("controller")
    config = controller.get(condition) if isinstance(controller, dict) else None
    value = config.get("pad_hover_m") if isinstance(config, dict) else None
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    hover_m = float(value)
    return hover_m if math.isfinite(hover_m) and 0.0 <= hover_m <= 0.05 else None
