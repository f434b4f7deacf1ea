"""The 3D view: a viser server showing the live loop (or a replayed run) in the browser.

One writer thread owns every scene and GUI handle. It polls the control loop's immutable
``LoopView`` at ``rate_hz``, builds the pure scene model (``server.viewer_scene``) and sends only
what changed since the last frame: the nodes are created once and then moved, recoloured or
relabelled in place. viser's callbacks run on its own event loop or thread pool, so they never
touch a handle: they put a request on a queue that the writer thread applies at its next frame.
That keeps the control loop's two cores free of bursts and makes the viewer race-free.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import sqlalchemy as sa
import viser
from sqlalchemy.orm import Session, sessionmaker

from riso_control import kinematics
from riso_control.catalog import ObjectSpec, by_name, load_catalog
from riso_control.controller import GRASP_NAMES
from riso_control.kinematics import Q_HOME_RAD
from riso_control.records import ObjectView
from server import models
from server.packing import unpack_f32
from server.viewer_scene import (
    ARROW_COLORS,
    PlacedObject,
    RecordedEvent,
    RecordedRun,
    RecordedTrial,
    ReplayClock,
    Scene,
    SceneConfig,
    TickLike,
    build_scene,
    quat_from_matrix,
    static_scene,
    trial_indices,
)

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]

#: Positions closer than this to what the browser already has are not re-sent [m].
POSITION_TOLERANCE_M = 2e-4
QUAT_TOLERANCE = 1e-4
NO_RUN = "(none)"
SPEEDS = ("0.25", "0.5", "1", "2", "4", "8")


# --- replay from the database -------------------------------------------------------------------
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
        samples = session.scalars(
            sa.select(models.Sample)
            .where(models.Sample.run_id == run_id)
            .order_by(models.Sample.tick)
        ).all()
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
            t_s=np.array([s.t_s for s in samples], dtype=np.float64),
            q_rad=np.stack([unpack_f32(s.q_rad, 7) for s in samples]).astype(np.float64),
            a_h=np.stack([unpack_f32(s.a_h, 3) for s in samples]).astype(np.float64),
            a_r=np.stack([unpack_f32(s.a_r, 3) for s in samples]).astype(np.float64),
            a=np.stack([unpack_f32(s.a, 3) for s in samples]).astype(np.float64),
            alpha=np.array([s.alpha for s in samples], dtype=np.float64),
            force_n=np.array([s.force_n for s in samples], dtype=np.float64),
            pressure_psi=np.array([s.pressure_psi for s in samples], dtype=np.float64),
            gripper_width_m=np.array([s.gripper_width_m for s in samples], dtype=np.float64),
            trial_index=np.array(
                [-1 if s.trial_index is None else s.trial_index for s in samples], dtype=np.int64
            ),
            belief=[
                unpack_f32(s.belief, (s.belief_n, s.belief_g)).astype(np.float64) for s in samples
            ],
            layout=tuple(layout),
            events=events,
            trials=trials,
        )


# --- optional real Panda meshes -----------------------------------------------------------------
def find_panda_urdf() -> tuple[Path | None, str]:
    """The Panda URDF of an installed package that ships its meshes, or None and why not."""
    # The example-robot-data wheel installs its robots as data under cmeel.prefix (its Python
    # module needs pinocchio, which we do not), so look for the files themselves first.
    shipped = "cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf"
    for entry in sys.path:
        candidate = Path(entry) / shipped
        if candidate.exists():
            return candidate, "example-robot-data"
    try:
        import example_robot_data  # type: ignore[import-not-found,unused-ignore]

        root = Path(example_robot_data.getModelPath("panda_description/urdf/panda.urdf"))
        path = root / "panda_description" / "urdf" / "panda.urdf"
        if path.exists():
            return path, "example-robot-data"
    except Exception as exc:  # the package is optional; any failure means "fall back"
        reason = f"example-robot-data: {exc}"
    else:
        reason = "example-robot-data: no panda.urdf"
    try:
        import pybullet_data  # type: ignore[import-not-found,unused-ignore]

        path = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
        if path.exists():
            return path, "pybullet_data"
        reason += "; pybullet_data: no franka_panda/panda.urdf"
    except Exception as exc:
        reason += f"; pybullet_data: {exc}"
    return None, reason


def load_panda_urdf() -> tuple[Any | None, str]:
    """Load the Panda URDF with its meshes through yourdfpy, or say why it cannot be used.

    yourdfpy resolves ``package://`` mesh paths only through a ``filename_handler``; without one
    it loads the model with no geometry and only a warning, so the geometry is counted here.

    Returns:
        The ``yourdfpy.URDF`` (or None) and a reason / source description.
    """
    try:
        import yourdfpy  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        return None, "yourdfpy is not installed (pip install 'riso[meshes]')"
    path, source = find_panda_urdf()
    if path is None:
        return None, source
    # package://<pkg>/rest → search upward from the URDF for a directory named <pkg>.
    search_roots = [path.parent, *path.parents]

    def filename_handler(fname: str) -> str:
        if fname.startswith("package://"):
            pkg, _, rest = fname.removeprefix("package://").partition("/")
            for root in search_roots:
                for candidate in (root / pkg / rest, root / rest):
                    if candidate.exists():
                        return str(candidate)
        candidate = path.parent / fname
        return str(candidate) if candidate.exists() else fname

    try:
        urdf = yourdfpy.URDF.load(
            str(path), filename_handler=filename_handler, load_meshes=True, build_scene_graph=True
        )
    except Exception as exc:
        return None, f"loading {path} failed: {exc}"
    n_meshes = len(urdf.scene.geometry) if urdf.scene is not None else 0
    if n_meshes == 0:
        return None, f"{path} loaded without geometry (mesh paths unresolved)"
    return urdf, f"{source}: {n_meshes} meshes from {path}"


# --- the viewer ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Request:
    kind: str
    value: Any = None


class Viewer:
    """The viser server, its handles and the writer thread that alone updates them.

    Args:
        server: a started ``viser.ViserServer``.
        source: returns the latest ``LoopView``-like object (``.tick.record``, ``.objects``);
            called once per frame from the writer thread.
        catalog: object specs by name.
        sessions: database sessions for the replay's run list and samples (None: no replay).
        rate_hz: target frame rate of scene updates.
        use_meshes: try the optional real Panda meshes.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        source: Callable[[], Any],
        catalog: Mapping[str, ObjectSpec],
        *,
        sessions: sessionmaker[Session] | None = None,
        rate_hz: float = 40.0,
        config: SceneConfig = SceneConfig(),
        use_meshes: bool = True,
    ) -> None:
        self.server = server
        self.source = source
        self.catalog = dict(catalog)
        self.sessions = sessions
        self.period_s = 1.0 / rate_hz
        self.config = config
        self.frames = 0
        self.errors = 0
        self._requests: queue.SimpleQueue[_Request] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._sent: dict[tuple[str, str], Any] = {}
        self._objects: dict[str, tuple[Any, Any]] = {}
        self._replay: ReplayClock | None = None
        self._last_tick_id: int | None = None
        self._urdf: Any = None
        self._mesh_reason = "meshes not requested"
        if use_meshes:
            self._setup_meshes()
        self._build_static()
        self._build_gui()
        self._thread = threading.Thread(target=self._run, name="viser-writer", daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.get_port()}"

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self.server.stop()

    def request(self, kind: str, value: Any = None) -> None:
        """Queue a request for the writer thread (what every GUI callback does)."""
        self._requests.put(_Request(kind, value))

    # --- setup (before the writer thread starts) ----------------------------------------------
    def _setup_meshes(self) -> None:
        urdf, reason = load_panda_urdf()
        self._mesh_reason = reason
        if urdf is None:
            log.info("3D view draws the Panda from shapes: %s", reason)
            return
        try:
            from viser.extras import ViserUrdf

            self._urdf = ViserUrdf(self.server, urdf, root_node_name="/panda_mesh")
            log.info("3D view draws the Panda from meshes (%s)", reason)
        except Exception as exc:
            self._urdf = None
            self._mesh_reason = f"viser could not show the URDF: {exc}"
            log.warning("3D view falls back to shapes: %s", self._mesh_reason)

    @property
    def mesh_reason(self) -> str:
        return self._mesh_reason

    def _build_static(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        # Looking at the table from the front-left, high enough to see the bin and the hand.
        self.server.initial_camera.position = (1.55, 0.9, 1.0)
        self.server.initial_camera.look_at = (0.45, -0.1, 0.15)
        static = static_scene(self.config)
        for box in (static.table, *static.bin_parts):
            scene.add_box(f"/world/{box.name}", color=box.color, dimensions=box.size_m,
                          position=box.centre_m, wxyz=box.wxyz)  # fmt: skip
        scene.add_grid("/world/grid", width=2.0, height=2.0, position=(0.0, 0.0, -0.031))
        # The shape model is created from the home pose once; frames only move it afterwards.

        empty = _EmptyTick(Q_HOME_RAD, GRASP_NAMES)
        first = build_scene(empty, (), self.catalog, self.config)
        shapes_visible = self._urdf is None
        # Each link is fixed in the frame it starts from (a modified-DH link's far origin does
        # not depend on θ), and the hand parts are fixed in the TCP frame up to the finger width:
        # so per frame only the 8 frame nodes and the gripper node move, not ~40 shapes.
        home = kinematics.frames(Q_HOME_RAD)
        self._frame_nodes = [
            scene.add_frame(
                f"/arm/f{k + 1}",
                show_axes=False,
                position=home[k, :3, 3],
                wxyz=quat_from_matrix(home[k, :3, :3]),
            )
            for k in range(8)
        ]
        base = np.eye(4)

        def parent_of(i: int) -> tuple[str, FloatArray]:
            return ("/arm", base) if i == 0 else (f"/arm/f{i}", home[i - 1])

        self._links = []
        for seg in first.links:
            i = int(seg.name.removeprefix("link"))
            prefix, pose = parent_of(i)
            local_pos, local_q = _local(pose, seg.centre_m, seg.wxyz)
            self._links.append(
                scene.add_cylinder(
                    f"{prefix}/{seg.name}",
                    radius=seg.radius_m,
                    height=seg.length_m,
                    color=seg.color,
                    position=local_pos,
                    wxyz=local_q,
                    visible=shapes_visible,
                )
            )
        self._joints = []
        for j in first.joints:
            prefix, pose = parent_of(int(j.name.removeprefix("joint")))
            local_pos, _ = _local(pose, j.centre_m, None)
            self._joints.append(
                scene.add_icosphere(
                    f"{prefix}/{j.name}",
                    radius=j.radius_m,
                    color=j.color,
                    position=local_pos,
                    visible=shapes_visible,
                )
            )
        self._gripper = scene.add_frame("/gripper", show_axes=False)
        self._hand = scene.add_box("/gripper/hand", color=first.hand.color,
                                   dimensions=first.hand.size_m)  # fmt: skip
        self._fingers = [
            scene.add_box(f"/gripper/{f.name}", color=f.color, dimensions=f.size_m)
            for f in first.fingers
        ]
        self._pads = [
            scene.add_box(f"/gripper/{p.name}", color=p.color, dimensions=p.size_m)
            for p in first.pads
        ]
        self._arrows = scene.add_arrows(
            "/belief/arrows",
            points=np.zeros((3, 2, 3), dtype=np.float32),
            colors=np.array([ARROW_COLORS[k] for k in ("a_h", "a_r", "a")], dtype=np.uint8),
            shaft_radius=0.004,
            head_radius=0.01,
            head_length=0.02,
        )
        self._alignment = scene.add_line_segments(
            "/belief/alignment",
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=(240, 200, 0),
            thickness=0.004,
        )

    def _build_gui(self) -> None:
        gui = self.server.gui
        self._status = gui.add_markdown("**Live**")
        with gui.add_folder("Gauges"):
            self._g_alpha = gui.add_slider("α (operator share)", 0.0, 1.0, 0.01, 1.0,
                                           disabled=True)  # fmt: skip
            self._g_force = gui.add_slider("grip force [N]", 0.0, self.config.hand.max_force_n,
                                           0.1, 0.0, disabled=True)  # fmt: skip
            pad = self.config.pad
            self._g_pressure = gui.add_slider("pad pressure [psi]", pad.pressure_min_psi,
                                              pad.pressure_max_psi, 0.1, 0.0,
                                              disabled=True)  # fmt: skip
            self._g_align = gui.add_number("alignment [mm]", 0.0, disabled=True)
        with gui.add_folder("Belief"):
            self._belief_md = gui.add_markdown("*No objects on the table.*")
        with gui.add_folder("Replay", expand_by_default=False):
            self._r_runs: Any = gui.add_dropdown("run", (NO_RUN,), initial_value=NO_RUN)
            refresh = gui.add_button("Refresh run list")
            load = gui.add_button("Load run")
            self._r_play = gui.add_button("Play / pause")
            self._r_speed: Any = gui.add_dropdown("speed ×", SPEEDS, initial_value="1")
            self._r_time: Any = gui.add_slider("time [s]", 0.0, 1.0, 0.01, 0.0)
            self._r_trial: Any = gui.add_dropdown("trial", ("-",), initial_value="-")
            jump = gui.add_button("Jump to trial")
            live = gui.add_button("Back to live")

        # Callbacks only enqueue: the writer thread owns the handles and the replay clock.
        refresh.on_click(lambda _e: self.request("refresh"))
        load.on_click(lambda _e: self.request("load", self._r_runs.value))
        self._r_play.on_click(lambda _e: self.request("toggle"))
        live.on_click(lambda _e: self.request("live"))
        jump.on_click(lambda _e: self.request("trial", self._r_trial.value))

        def on_speed(event: Any) -> None:
            if event.client is not None:
                self.request("speed", self._r_speed.value)

        def on_time(event: Any) -> None:
            # Our own per-frame slider updates also fire this callback, with no client.
            if event.client is not None:
                self.request("seek", self._r_time.value)

        self._r_speed.on_update(on_speed)
        self._r_time.on_update(on_time)
        self.request("refresh")

    # --- the writer thread --------------------------------------------------------------------
    def _run(self) -> None:
        next_s = time.monotonic()
        last_s = next_s
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self._handle_requests()
                if self._replay is not None:
                    self._replay.advance(now - last_s)
                self.frame()
            except Exception:
                # The view must never die of one bad frame; the loop is unaffected either way.
                self.errors += 1
                if self.errors < 10 or self.errors % 1000 == 0:
                    log.exception("3D view frame failed")
            last_s = now
            next_s += self.period_s
            delay = next_s - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_s = time.monotonic()

    def _handle_requests(self) -> None:
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                return
            self._apply(req)

    def _apply(self, req: _Request) -> None:
        if req.kind == "refresh" and self.sessions is not None:
            ids = [str(i) for i in finished_run_ids(self.sessions)] or [NO_RUN]
            self._r_runs.options = tuple(ids)
            if self._r_runs.value not in ids:
                self._r_runs.value = ids[0]
        elif req.kind == "load" and self.sessions is not None and req.value != NO_RUN:
            self.load_replay(int(req.value))
        elif req.kind == "load_run":
            self._set_replay(req.value)
        elif self._replay is None:
            return
        elif req.kind == "toggle":
            if self._replay.t_s >= self._replay.duration_s:
                self._replay.seek(0.0)
            self._replay.playing = not self._replay.playing
        elif req.kind == "play":
            self._replay.playing = bool(req.value)
        elif req.kind == "speed":
            self._replay.speed = float(req.value)
        elif req.kind == "seek":
            self._replay.seek(float(req.value))
        elif req.kind == "trial":
            with contextlib.suppress(ValueError):
                self._replay.jump_to_trial(int(req.value))
        elif req.kind == "live":
            self._replay = None
            self._last_tick_id = None

    def load_replay(self, run_id: int) -> None:
        """Load a run from the database and show it paused at its first tick (writer thread)."""
        assert self.sessions is not None
        try:
            run = load_recorded_run(self.sessions, run_id, self.catalog)
        except LookupError as exc:
            self._status.content = f"**Replay:** {exc}"
            return
        self._set_replay(run)

    def _set_replay(self, run: RecordedRun) -> None:
        self._replay = ReplayClock(run)
        self._r_time.max = max(self._replay.duration_s, 0.01)
        self._r_time.value = 0.0
        trials = [str(k) for k in trial_indices(run)] or ["-"]
        self._r_trial.options = tuple(trials)
        self._r_trial.value = trials[0]
        log.info("3D view: replaying run %d (%d samples)", run.run_id, len(run))

    def current(self) -> tuple[TickLike | None, tuple[ObjectView, ...], str]:
        """What the next frame shows: the replay's tick or the loop's latest."""
        if self._replay is not None:
            recorded = self._replay.run
            i = self._replay.index
            state = recorded.state_at(i)
            trial = "-" if state.trial_index is None else str(state.trial_index)
            status = (
                f"**Replay** run {recorded.run_id} · t = {state.t_s:.2f} / "
                f"{self._replay.duration_s:.2f} s · trial {trial} · "
                f"{'playing' if self._replay.playing else 'paused'} ×{self._replay.speed:g}"
            )
            return state, recorded.objects_at(i), status
        view = self.source()
        if view is None:
            # Nothing published yet (the loop has not ticked): draw the empty scene.
            return None, (), "**Live** · waiting for the control loop"
        tick = getattr(view, "tick", None)
        record = tick.record if tick is not None else None
        run = getattr(view, "run_id", None)
        status = f"**Live** · run {run if run is not None else '-'} · {view.run_status}"
        return record, tuple(getattr(view, "objects", ())), status

    def frame(self) -> None:
        """Build the scene for what is current and send what changed. One writer-thread frame."""
        record, views, status = self.current()
        if record is None:
            self._set_prop(self._status, "content", status)
            return
        scene = build_scene(record, views, self.catalog, self.config)
        self._apply_scene(scene, np.asarray(record.q_rad, dtype=np.float64))
        self._set_prop(self._status, "content", status)
        if self._replay is not None:
            self._set_prop(self._r_time, "value", round(self._replay.t_s, 2))
        if self._urdf is not None:
            q = np.asarray(record.q_rad, dtype=np.float64)
            width = float(record.gripper_width_m)
            key = (*tuple(np.round(q, 4)), round(width, 4))
            if self._sent.get(("urdf", "cfg")) != key:
                self._sent[("urdf", "cfg")] = key
                n = len(self._urdf.get_actuated_joint_limits())
                cfg = np.concatenate([q, np.full(max(n - 7, 0), 0.5 * width)])[:n]
                self._urdf.update_cfg(cfg)
        self.frames += 1

    # --- diffing ------------------------------------------------------------------------------
    def _set_prop(self, handle: Any, prop: str, value: Any) -> None:
        key = (str(id(handle)), prop)
        if self._sent.get(key) == value:
            return
        self._sent[key] = value
        setattr(handle, prop, value)

    def _set_pose(self, handle: Any, position: FloatArray, wxyz: FloatArray | None = None) -> None:
        hid = str(id(handle))
        old = self._sent.get((hid, "position"))
        if old is None or float(np.max(np.abs(old - position))) > POSITION_TOLERANCE_M:
            self._sent[(hid, "position")] = position.copy()
            handle.position = position
        if wxyz is not None:
            old_q = self._sent.get((hid, "wxyz"))
            if old_q is None or float(np.max(np.abs(old_q - wxyz))) > QUAT_TOLERANCE:
                self._sent[(hid, "wxyz")] = wxyz.copy()
                handle.wxyz = wxyz

    def _set_points(self, handle: Any, points: FloatArray) -> None:
        hid = str(id(handle))
        old = self._sent.get((hid, "points"))
        if old is None or float(np.max(np.abs(old - points))) > POSITION_TOLERANCE_M:
            self._sent[(hid, "points")] = points.copy()
            handle.points = points.astype(np.float32)

    def _apply_scene(self, scene: Scene, q_rad: FloatArray) -> None:
        if self._urdf is None:
            poses = kinematics.frames(q_rad)
            for k, node in enumerate(self._frame_nodes):
                self._set_pose(node, poses[k, :3, 3], quat_from_matrix(poses[k, :3, :3]))
        tcp = kinematics.tcp_pose(q_rad)
        self._set_pose(self._gripper, tcp[:3, 3], quat_from_matrix(tcp[:3, :3]))
        parts = [(self._hand, scene.hand), *zip(self._fingers, scene.fingers, strict=True),
                 *zip(self._pads, scene.pads, strict=True)]  # fmt: skip
        for handle, box in parts:
            # Children of the gripper node: positions in the TCP frame, no rotation of their own.
            self._set_pose(handle, tcp[:3, :3].T @ (box.centre_m - tcp[:3, 3]))
        for handle, box in zip(self._pads, scene.pads, strict=True):
            self._set_prop(handle, "color", box.color)
        self._apply_objects(scene)
        arrows = np.stack([np.stack([a.start_m, a.end_m]) for a in scene.arrows])
        self._set_points(self._arrows, arrows)
        line = scene.alignment
        if line is not None:
            self._set_points(self._alignment, np.stack([line.start_m, line.end_m])[np.newaxis])
            self._set_prop(self._g_align, "value", round(line.distance_m * 1e3, 1))
        self._set_prop(self._alignment, "visible", line is not None)
        gauges = {g.name: g.value for g in scene.gauges}
        self._set_prop(self._g_alpha, "value", round(gauges["alpha"], 2))
        self._set_prop(self._g_force, "value", round(gauges["force_n"], 1))
        self._set_prop(self._g_pressure, "value", round(gauges["pressure_psi"], 1))
        self._set_prop(self._belief_md, "content", scene.belief.markdown())

    def _apply_objects(self, scene: Scene) -> None:
        seen = set()
        for obj in scene.objects:
            seen.add(obj.name)
            handles = self._objects.get(obj.name)
            if handles is None:
                # Created once per object name; later runs reuse the node and move it.
                node_name = "/objects/" + "".join(c if c.isalnum() else "_" for c in obj.name)
                body: Any
                if obj.shape == "box":
                    body = self.server.scene.add_box(node_name, color=obj.color,
                                                     dimensions=obj.size_m)  # fmt: skip
                else:
                    body = self.server.scene.add_cylinder(
                        node_name, radius=0.5 * obj.size_m[0], height=obj.size_m[2],
                        color=obj.color,
                    )  # fmt: skip
                label = self.server.scene.add_label(node_name + "_label", obj.label,
                                                    font_screen_scale=0.7)  # fmt: skip
                handles = (body, label)
                self._objects[obj.name] = handles
            body, label = handles
            self._set_pose(body, obj.centre_m, obj.wxyz)
            self._set_prop(body, "color", obj.color)
            self._set_prop(body, "visible", obj.visible)
            self._set_pose(label, obj.label_position_m)
            self._set_prop(label, "text", obj.label)
            self._set_prop(label, "visible", obj.visible)
        for name, (body, label) in self._objects.items():
            if name not in seen:
                self._set_prop(body, "visible", False)
                self._set_prop(label, "visible", False)


def _local(
    parent: FloatArray, position_m: FloatArray, wxyz: FloatArray | None
) -> tuple[FloatArray, FloatArray]:
    """A base-frame pose expressed in a parent frame (4, 4): local position and quaternion."""
    r = parent[:3, :3]
    local_pos: FloatArray = r.T @ (position_m - parent[:3, 3])
    if wxyz is None:
        return local_pos, np.array([1.0, 0.0, 0.0, 0.0])
    w, x, y, z = wxyz
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    return local_pos, quat_from_matrix(r.T @ rot)


@dataclass(frozen=True)
class _EmptyTick:
    """A tick with no belief, for building the scene nodes before the first real tick."""

    q_rad: FloatArray
    grasps: tuple[str, ...]
    a_h: FloatArray = field(default_factory=lambda: np.zeros(3))
    a_r: FloatArray = field(default_factory=lambda: np.zeros(3))
    a: FloatArray = field(default_factory=lambda: np.zeros(3))
    alpha: float = 1.0
    belief: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    objects: tuple[str, ...] = ()
    force_n: float = 0.0
    pressure_psi: float = 0.0
    gripper_width_m: float = 0.08


def make_viewer(
    source: Callable[[], Any],
    *,
    port: int,
    host: str = "127.0.0.1",
    catalog: Mapping[str, ObjectSpec] | None = None,
    sessions: sessionmaker[Session] | None = None,
    rate_hz: float = 40.0,
    use_meshes: bool = True,
) -> Viewer:
    """Start a viser server on 127.0.0.1 (the next free port from ``port``) and its viewer."""
    server = viser.ViserServer(host=host, port=port, label="RISO 3D view", verbose=False)
    viewer = Viewer(
        server,
        source,
        catalog if catalog is not None else by_name(load_catalog()),
        sessions=sessions,
        rate_hz=rate_hz,
        use_meshes=use_meshes,
    )
    viewer.start()
    return viewer


def start_viewer(ctx: Any, settings: Any) -> str:
    """Serve the 3D view of ``ctx.loop`` on ``settings.viser_port`` and return its real URL.

    viser moves to the next free port when the requested one is taken; the URL returned (and
    logged) is the one the server really got. The viewer is kept on ``ctx.viewer``.
    """
    loop = ctx.loop
    viewer = make_viewer(
        lambda: loop.view,
        port=int(settings.viser_port),
        host=settings.viser_host,
        sessions=ctx.sessions,
    )
    ctx.viewer = viewer
    if viewer.server.get_port() != int(settings.viser_port):
        log.warning(
            "viser port %d was taken; the 3D view is on %d", settings.viser_port,
            viewer.server.get_port(),
        )  # fmt: skip
    log.info("3D view at %s", viewer.url)
    return viewer.url


def stop_viewer(ctx: Any) -> None:
    """Stop the viewer started by :func:`start_viewer`, if any."""
    viewer = getattr(ctx, "viewer", None)
    if isinstance(viewer, Viewer):
        viewer.stop()
        ctx.viewer = None
