"""The 3D view: a viser server showing the live loop, and each browser's own replay, in the browser.

This module runs in the viewer's own process (:mod:`server.viewer.process` starts it), fed from
the loop's state stream (:mod:`server.viewer.feed`), so nothing it does can slow the loop.

One writer thread owns every scene and GUI handle. It reads the newest frame at ``rate_hz``,
builds the pure scene model (:mod:`server.viewer.scene`) once and sends only what changed: the
live scene lives in the server's scope (sent once for every browser). Everything that belongs to
one browser lives on that browser's client handle (viser's per-client ``client.scene`` and
``client.gui``): its readouts, its camera and its replay, whose nodes carry the live nodes' names
and so shadow them for that browser alone. No browser can switch, pause or overwrite another's
view. viser's callbacks only put a request on a queue that the writer thread applies.

Who a browser is comes from the main server's proxy (:mod:`server.viewer.proxy`), which checked
its token: it opens the upstream socket with this process's secret and the browser's role in
headers. A socket without the secret (any other local program) is closed before it gets a
single scene message. Admins (the dashboard) get the replay controls; operators (the console)
get no controls at all, a collapsed panel and a camera that follows the gripper.
"""

from __future__ import annotations

import contextlib
import hmac
import logging
import queue
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt
import viser
from sqlalchemy.orm import Session, sessionmaker

from riso_control import kinematics
from riso_control.catalog import ObjectSpec
from riso_control.controller import TickRecord
from riso_control.kinematics import Q_HOME_RAD
from riso_control.records import ObjectView
from server.viewer.meshes import load_panda_urdf
from server.viewer.process import (
    CLOSE_UNAUTHORISED,
    KEY_HEADER,
    ROLE_HEADER,
    ROLES,
    SESSION_HEADER,
)
from server.viewer.replay import (
    RecordedRun,
    ReplayClock,
    finished_run_ids,
    load_recorded_run,
    trial_indices,
)
from server.viewer.scene import (
    ARROW_COLORS,
    Scene,
    SceneConfig,
    build_scene,
    choose_labels,
    matrix_from_quat,
    operator_camera,
    quat_from_matrix,
    static_scene,
)

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]

#: Positions closer than this to what the browser already has are not re-sent [m].
POSITION_TOLERANCE_M = 2e-4
QUAT_TOLERANCE = 1e-4
#: The operator camera moves only when its target moved more than this [m] (no jitter).
CAMERA_TOLERANCE_M = 0.01
#: Share of the way to the new camera pose covered per frame (a first-order smoothing, ours:
#: about 0.25 s to settle at 40 frames/s, quick to follow and never jumpy).
CAMERA_SMOOTHING = 0.15
NO_RUN = "(none)"
SPEEDS = ("0.25", "0.5", "1", "2", "4", "8")


@dataclass(frozen=True)
class _Request:
    """Something for the writer thread: from a callback, a connection or the main server."""

    kind: str
    client_id: int | None = None
    value: Any = None


@dataclass(frozen=True)
class Peer:
    """Who a socket belongs to, as the proxy said (role ``admin`` or ``operator``)."""

    role: str
    session: str


# --- one scope's scene nodes --------------------------------------------------------------------
class SceneNodes:
    """The moving part of the scene in one scope, with what that scope was last sent.

    The live view uses the server's scope (``server.scene``: every browser); a replay uses one
    client's scope with the same node names, which shadows the live nodes for that client only
    (viser's scoping rule) until :meth:`remove` shows the live ones again.

    Args:
        scene: ``server.scene`` or ``client.scene``.
        target: the ``ViserServer`` or ``ClientHandle`` (for the URDF's meshes).
        config: geometry and display settings.
        urdf: a loaded ``yourdfpy.URDF`` with meshes, or None for the shape model.
    """

    def __init__(self, scene: Any, target: Any, config: SceneConfig, urdf: Any = None) -> None:
        self.scene = scene
        self.config = config
        self._sent: dict[tuple[str, str], Any] = {}
        self._objects: dict[str, tuple[Any, Any]] = {}
        self._urdf: Any = None
        self.mesh_reason = "shape model"
        if urdf is not None:
            try:
                from viser.extras import ViserUrdf

                self._urdf = ViserUrdf(target, urdf, root_node_name="/panda_mesh")
                self.mesh_reason = "meshes"
            except Exception as exc:
                self._urdf = None
                self.mesh_reason = f"viser could not show the URDF: {exc}"
                log.warning("3D view falls back to shapes: %s", self.mesh_reason)
        self._build()

    def _build(self) -> None:
        scene = self.scene
        empty = TickRecord.empty()
        first = build_scene(empty, (), {}, self.config)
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

        self._shape_nodes: list[Any] = []
        for seg in first.links:
            i = int(seg.name.removeprefix("link"))
            prefix, pose = parent_of(i)
            local_pos, local_q = _local(pose, seg.centre_m, seg.wxyz)
            self._shape_nodes.append(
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
        for j in first.joints:
            prefix, pose = parent_of(int(j.name.removeprefix("joint")))
            local_pos, _ = _local(pose, j.centre_m, None)
            self._shape_nodes.append(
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

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(self._objects)

    def remove(self) -> None:
        """Remove every node of this scope (a client's replay: the live nodes show again)."""
        handles = [*self._frame_nodes, *self._shape_nodes, self._gripper, self._hand,
                   *self._fingers, *self._pads, self._arrows, self._alignment]  # fmt: skip
        for body, label in self._objects.values():
            handles += [body, label]
        with warnings.catch_warnings():
            # Removing a frame removes its children too; viser warns for each child after.
            warnings.simplefilter("ignore", UserWarning)
            for handle in handles:
                with contextlib.suppress(Exception):
                    handle.remove()
        if self._urdf is not None:
            with contextlib.suppress(Exception):
                self._urdf.remove()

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

    def apply(
        self, scene: Scene, q_rad: FloatArray, width_m: float, hide: tuple[str, ...] = ()
    ) -> None:
        """Send what changed since this scope's last frame; ``hide`` names objects to hide
        (a replay hides the live objects its run does not have)."""
        if self._urdf is None:
            poses = kinematics.frames(q_rad)
            wxyz = quat_from_matrix(poses[:, :3, :3])  # all eight frames in one call
            for k, node in enumerate(self._frame_nodes):
                self._set_pose(node, poses[k, :3, 3], wxyz[k])
        else:
            key = (*tuple(np.round(q_rad, 4)), round(width_m, 4))
            if self._sent.get(("urdf", "cfg")) != key:
                self._sent[("urdf", "cfg")] = key
                n = len(self._urdf.get_actuated_joint_limits())
                cfg = np.concatenate([q_rad, np.full(max(n - 7, 0), 0.5 * width_m)])[:n]
                self._urdf.update_cfg(cfg)
        tcp = kinematics.tcp_pose(q_rad)
        self._set_pose(self._gripper, tcp[:3, 3], quat_from_matrix(tcp[:3, :3]))
        parts = [(self._hand, scene.hand), *zip(self._fingers, scene.fingers, strict=True),
                 *zip(self._pads, scene.pads, strict=True)]  # fmt: skip
        for handle, box in parts:
            # Children of the gripper node: positions in the TCP frame, no rotation of their own.
            self._set_pose(handle, tcp[:3, :3].T @ (box.centre_m - tcp[:3, 3]))
        for handle, box in zip(self._pads, scene.pads, strict=True):
            self._set_prop(handle, "color", box.color)
        self._apply_objects(scene, hide)
        arrows = np.stack([np.stack([a.start_m, a.end_m]) for a in scene.arrows])
        self._set_points(self._arrows, arrows)
        line = scene.alignment
        if line is not None:
            self._set_points(self._alignment, np.stack([line.start_m, line.end_m])[np.newaxis])
        self._set_prop(self._alignment, "visible", line is not None)

    def _object_handles(self, name: str, shape: Any) -> tuple[Any, Any]:
        handles = self._objects.get(name)
        if handles is None:
            # Created once per object name; later runs reuse the node and move it.
            node_name = "/objects/" + "".join(c if c.isalnum() else "_" for c in name)
            body: Any
            if shape is None or shape.shape == "box":
                size = shape.size_m if shape is not None else (0.01, 0.01, 0.01)
                color = shape.color if shape is not None else (0, 0, 0)
                body = self.scene.add_box(node_name, color=color, dimensions=size)
            else:
                body = self.scene.add_cylinder(
                    node_name, radius=0.5 * shape.size_m[0], height=shape.size_m[2],
                    color=shape.color,
                )  # fmt: skip
            label = self.scene.add_label(node_name + "_label", name if shape is None
                                         else shape.label, font_screen_scale=0.7)  # fmt: skip
            handles = (body, label)
            self._objects[name] = handles
        return handles

    def _apply_objects(self, scene: Scene, hide: tuple[str, ...]) -> None:
        seen = set()
        for obj in scene.objects:
            seen.add(obj.name)
            body, label = self._object_handles(obj.name, obj)
            self._set_pose(body, obj.centre_m, obj.wxyz)
            self._set_prop(body, "color", obj.color)
            self._set_prop(body, "visible", obj.visible)
            self._set_pose(label, obj.label_position_m)
            self._set_prop(label, "text", obj.label)
            self._set_prop(label, "visible", obj.visible and obj.show_label)
        for name in hide:
            if name not in seen:
                self._object_handles(name, None)
        for name, (body, label) in self._objects.items():
            if name not in seen:
                self._set_prop(body, "visible", False)
                self._set_prop(label, "visible", False)


# --- one browser ----------------------------------------------------------------------------------
@dataclass
class ClientView:
    """One connected browser: its role, readouts, camera and (admins only) replay."""

    client: Any
    peer: Peer
    status: Any = None
    readouts: Any = None
    belief: Any = None
    replay: ReplayClock | None = None
    replay_nodes: SceneNodes | None = None
    controls: dict[str, Any] = field(default_factory=dict)
    sent: dict[str, Any] = field(default_factory=dict)
    follow: bool = False
    top_down: bool = False
    labelled: frozenset[str] = frozenset()
    camera: tuple[FloatArray, FloatArray] | None = None

    @property
    def is_admin(self) -> bool:
        return self.peer.role == "admin"

    def set(self, handle: Any, prop: str, value: Any) -> None:
        """Set a GUI property of this client's own handle when it changed."""
        key = f"{id(handle)}.{prop}"
        if self.sent.get(key) == value:
            return
        self.sent[key] = value
        setattr(handle, prop, value)


# --- the viewer -----------------------------------------------------------------------------------
class Viewer:
    """The viser server, its handles and the writer thread that alone updates them.

    Args:
        server: a started ``viser.ViserServer`` (on loopback).
        source: returns the newest ``ViewerFrame``-like object (``.record``, ``.objects``,
            ``.run_id``, ``.run_status``) or None; called once per frame from the writer thread.
        catalog: object specs by name.
        secret: the key the proxy sends in ``X-Riso-Viewer-Key``; None accepts every socket
            as an admin (only for tests that talk to viser directly).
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
        secret: str | None,
        sessions: sessionmaker[Session] | None = None,
        rate_hz: float = 40.0,
        config: SceneConfig = SceneConfig(),
        use_meshes: bool = True,
    ) -> None:
        self.server = server
        self.source = source
        self.catalog = dict(catalog)
        self.secret = secret
        self.sessions = sessions
        self.period_s = 1.0 / rate_hz
        self.config = config
        self.frames = 0
        self.errors = 0
        self.refused = 0
        self._requests: queue.SimpleQueue[_Request] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._peers: dict[int, Peer] = {}
        self._clients: dict[int, ClientView] = {}
        self._top_down_sessions: set[str] = set()
        self._last_live: tuple[Scene, FloatArray, float] | None = None
        self._live_tcp_m: list[float] | None = None
        self.labelled: frozenset[str] = frozenset()
        self._urdf_model: Any = None
        self._mesh_reason = "meshes not requested"
        if use_meshes:
            self._urdf_model, self._mesh_reason = load_panda_urdf()
            if self._urdf_model is None:
                log.info("3D view draws the Panda from shapes: %s", self._mesh_reason)
        self._guard_sockets()
        self._build_static()
        self.live = SceneNodes(server.scene, server, config, self._urdf_model)
        if self._urdf_model is not None:
            self._mesh_reason = f"{self.live.mesh_reason}: {self._mesh_reason}"
        server.on_client_connect(lambda client: self.request("connect", client.client_id, client))
        server.on_client_disconnect(lambda client: self.request("disconnect", client.client_id))
        self._thread = threading.Thread(target=self._run, name="viser-writer", daemon=True)

    @property
    def mesh_reason(self) -> str:
        return self._mesh_reason

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self.server.stop()

    def request(self, kind: str, client_id: int | None = None, value: Any = None) -> None:
        """Queue a request for the writer thread (what every callback does)."""
        self._requests.put(_Request(kind, client_id, value))

    def status(self) -> dict[str, Any]:
        """Counters and each client's role and camera, for the main server and the tests."""
        clients = []
        for cid, view in list(self._clients.items()):
            cam = view.client.camera
            with contextlib.suppress(Exception):
                clients.append({
                    "id": cid, "role": view.peer.role, "session": view.peer.session,
                    "replay_run": view.replay.run.run_id if view.replay else None,
                    "controls": sorted(view.controls),
                    "camera": {"position": [float(v) for v in cam.position],
                               "look_at": [float(v) for v in cam.look_at],
                               "fov_rad": float(cam.fov)},
                })  # fmt: skip
        return {
            "frames": self.frames,
            "errors": self.errors,
            "refused": self.refused,
            "live_tcp_m": self._live_tcp_m,
            "clients": clients,
            "mesh_reason": self._mesh_reason,
        }

    # --- who may connect ------------------------------------------------------------------------
    def _guard_sockets(self) -> None:
        """Close, before any scene message goes out, every socket that lacks the proxy's key.

        viser has no hook of its own for the handshake; its socket server calls its connect
        callbacks before it starts sending, and keeps the live connection (with the request's
        headers) by client id. If a viser upgrade moves these, every socket is refused (fail
        closed) and the proxy's tests say so.
        """
        infra = self.server._websock_server

        async def check(conn: Any) -> None:
            headers: Any = {}
            ws = getattr(infra, "_live_connections", {}).get(conn.client_id)
            request = getattr(ws, "request", None)
            if request is not None:
                headers = request.headers
            peer = self._peer_from(headers)
            if peer is None:
                self.refused += 1
                if ws is not None:
                    await ws.close(CLOSE_UNAUTHORISED, "use the RISO server's /viewer/ address")
                return
            self._peers[conn.client_id] = peer

        infra.on_client_connect(check)

        async def forget(conn: Any) -> None:
            self._peers.pop(conn.client_id, None)

        infra.on_client_disconnect(forget)

    def _peer_from(self, headers: Any) -> Peer | None:
        if self.secret is None:
            return Peer("admin", "direct")
        key = headers.get(KEY_HEADER, "")
        if not hmac.compare_digest(key.encode(), self.secret.encode()):
            return None
        role = headers.get(ROLE_HEADER, "")
        if role not in ROLES:
            return None
        return Peer(role, headers.get(SESSION_HEADER, ""))

    # --- setup (before the writer thread starts) ----------------------------------------------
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

    def _connect(self, client: Any) -> None:
        peer = self._peers.get(client.client_id)
        if peer is None:
            # Not through the proxy (or it went away while connecting): nothing for it.
            return
        view = ClientView(client, peer)
        gui = client.gui
        gui.configure_theme(show_logo=False, show_share_button=False, control_width="small")
        if view.is_admin:
            view.status = gui.add_markdown("**Live**")
            view.readouts = gui.add_markdown("")
            with gui.add_folder("Belief", expand_by_default=False):
                view.belief = gui.add_markdown("*No objects on the table.*")
            self._build_replay_gui(view)
        else:
            # The console has its own readouts: the operator's view is the scene alone, its
            # (empty) panel minimised, and its camera follows the gripper and its target.
            view.follow = True
            view.top_down = peer.session in self._top_down_sessions
            gui.main_panel.minimize()
        self._clients[client.client_id] = view
        log.info("3D view: %s client %d connected", peer.role, client.client_id)

    def _build_replay_gui(self, view: ClientView) -> None:
        gui = view.client.gui
        cid = view.client.client_id
        with gui.add_folder("Replay", expand_by_default=False):
            runs = gui.add_dropdown("run", (NO_RUN,), initial_value=NO_RUN)
            refresh = gui.add_button("Refresh run list")
            load = gui.add_button("Load run")
            play = gui.add_button("Play / pause")
            speed = gui.add_dropdown("speed ×", SPEEDS, initial_value="1")
            time_s = gui.add_slider("time [s]", 0.0, 1.0, 0.01, 0.0)
            trial = gui.add_dropdown("trial", ("-",), initial_value="-")
            jump = gui.add_button("Jump to trial")
            live = gui.add_button("Back to live")
        view.controls = {"runs": runs, "speed": speed, "time": time_s, "trial": trial,
                         "play": play}  # fmt: skip
        # Callbacks only enqueue: the writer thread owns the handles and the replay clock. The
        # handles are this client's own, so only this client's events ever reach them.
        refresh.on_click(lambda _e: self.request("refresh", cid))
        load.on_click(lambda _e: self.request("load", cid, runs.value))
        play.on_click(lambda _e: self.request("toggle", cid))
        live.on_click(lambda _e: self.request("live", cid))
        jump.on_click(lambda _e: self.request("trial", cid, trial.value))

        def on_speed(event: Any) -> None:
            if event.client is not None:
                self.request("speed", cid, speed.value)

        def on_time(event: Any) -> None:
            # Our own per-frame slider updates also fire this callback, with no client.
            if event.client is not None:
                self.request("seek", cid, time_s.value)

        speed.on_update(on_speed)
        time_s.on_update(on_time)
        self.request("refresh", cid)

    # --- the writer thread --------------------------------------------------------------------
    def _run(self) -> None:
        next_s = time.monotonic()
        last_s = next_s
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self._handle_requests()
                self.frame(now - last_s)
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
            try:
                self._apply(req)
            except Exception:
                self.errors += 1
                log.exception("3D view request %s failed", req.kind)

    def _apply(self, req: _Request) -> None:
        if req.kind == "connect":
            self._connect(req.value)
            return
        if req.kind == "disconnect":
            self._clients.pop(int(req.client_id or 0), None)
            return
        if req.kind == "camera":
            session, top_down = req.value
            if top_down:
                self._top_down_sessions.add(session)
            else:
                self._top_down_sessions.discard(session)
            for other in self._clients.values():
                if other.peer.session == session:
                    other.top_down = bool(top_down)
                    other.camera = None
            return
        view = self._clients.get(int(req.client_id)) if req.client_id is not None else None
        if view is None or not view.is_admin:
            # Replay requests come only from an admin's own controls; operators have none.
            return
        self._apply_replay(view, req)

    def _apply_replay(self, view: ClientView, req: _Request) -> None:
        c = view.controls
        if req.kind == "refresh" and self.sessions is not None:
            ids = [str(i) for i in finished_run_ids(self.sessions)] or [NO_RUN]
            c["runs"].options = tuple(ids)
            if c["runs"].value not in ids:
                c["runs"].value = ids[0]
        elif req.kind == "load" and self.sessions is not None and req.value != NO_RUN:
            try:
                run = load_recorded_run(self.sessions, int(req.value), self.catalog)
            except (LookupError, ValueError) as exc:
                view.status.content = f"**Replay:** {exc}"
                return
            self.set_replay(view, run)
        elif view.replay is None:
            return
        elif req.kind == "toggle":
            if view.replay.t_s >= view.replay.duration_s:
                view.replay.seek(0.0)
            view.replay.playing = not view.replay.playing
        elif req.kind == "play":
            view.replay.playing = bool(req.value)
        elif req.kind == "speed":
            view.replay.speed = float(req.value)
        elif req.kind == "seek":
            view.replay.seek(float(req.value))
        elif req.kind == "trial":
            with contextlib.suppress(ValueError):
                view.replay.jump_to_trial(int(req.value))
        elif req.kind == "live":
            self._end_replay(view)

    def set_replay(self, view: ClientView, run: RecordedRun) -> None:
        """Show ``run`` in this client alone, paused at its first tick (writer thread)."""
        view.replay = ReplayClock(run)
        if view.replay_nodes is None:
            view.replay_nodes = SceneNodes(view.client.scene, view.client, self.config,
                                           self._urdf_model)  # fmt: skip
        c = view.controls
        c["time"].max = max(view.replay.duration_s, 0.01)
        c["time"].value = 0.0
        trials = [str(k) for k in trial_indices(run)] or ["-"]
        c["trial"].options = tuple(trials)
        c["trial"].value = trials[0]
        log.info("3D view: client %d replays run %d (%d samples)", view.client.client_id,
                 run.run_id, len(run))  # fmt: skip

    def _end_replay(self, view: ClientView) -> None:
        view.replay = None
        if view.replay_nodes is not None:
            view.replay_nodes.remove()
            view.replay_nodes = None

    def live_state(
        self,
    ) -> tuple[TickRecord | None, tuple[ObjectView, ...], str, float | None]:
        """The loop's newest tick, its objects, a status line and where the loop's controller
        aims a pad above an object [m] (``None`` when the frame does not say), all from one
        read of the frame."""
        frame = self.source()
        if frame is None:
            # Nothing published yet (the loop has not ticked): draw the empty scene.
            return None, (), "**Live** · waiting for the control loop", None
        record = getattr(frame, "record", None)
        run = getattr(frame, "run_id", None)
        status = f"**Live** · run {run if run is not None else '-'} · {frame.run_status}"
        views = tuple(getattr(frame, "objects", ()))
        return record, views, status, getattr(frame, "pad_hover_m", None)

    def frame(self, wall_dt_s: float = 0.0) -> None:
        """One writer-thread frame: the live scene once, then each client's own state."""
        record, views, status, pad_hover_m = self.live_state()
        if record is not None:
            scene = build_scene(record, views, self.catalog, self.config, pad_hover_m=pad_hover_m)
            scene = self._labels(scene, self)
            q = np.asarray(record.q_rad, dtype=np.float64)
            width = float(record.gripper_width_m)
            self.live.apply(scene, q, width)
            self._last_live = (scene, q, width)
            self._live_tcp_m = [float(v) for v in scene.tcp_m]
        for view in list(self._clients.values()):
            self._client_frame(view, wall_dt_s, status)
        self.frames += 1

    def _labels(self, scene: Scene, holder: Any) -> Scene:
        """Re-choose the labels with last frame's as the favourites (no flicker on near-ties)."""
        c = self.config
        objects = choose_labels(scene.objects, c.max_labels, c.label_separation_m, holder.labelled)
        holder.labelled = frozenset(o.name for o in objects if o.show_label)
        return replace(scene, objects=objects)

    def _client_frame(self, view: ClientView, wall_dt_s: float, live_status: str) -> None:
        shown = self._last_live
        status = live_status
        if view.replay is not None and view.replay_nodes is not None:
            clock = view.replay
            clock.advance(wall_dt_s)
            recorded = clock.run
            i = clock.index
            state = recorded.state_at(i)
            scene = build_scene(state, recorded.objects_at(i), self.catalog, self.config,
                                pad_hover_m=recorded.pad_hover_m)  # fmt: skip
            scene = self._labels(scene, view)
            q = np.asarray(state.q_rad, dtype=np.float64)
            view.replay_nodes.apply(scene, q, float(state.gripper_width_m),
                                    hide=self.live.object_names)  # fmt: skip
            shown = (scene, q, float(state.gripper_width_m))
            trial_index = recorded.trial_at(i)
            trial = "-" if trial_index is None else str(trial_index)
            status = (
                f"**Replay** run {recorded.run_id} · t = {state.t_s:.2f} / "
                f"{clock.duration_s:.2f} s · trial {trial} · "
                f"{'playing' if clock.playing else 'paused'} ×{clock.speed:g}"
            )
            view.set(view.controls["time"], "value", round(clock.t_s, 2))
        if view.status is not None:
            view.set(view.status, "content", status)
        if shown is None:
            return
        scene = shown[0]
        if view.readouts is not None:
            view.set(view.readouts, "content", _readouts(scene))
        if view.belief is not None:
            view.set(view.belief, "content", scene.belief.markdown())
        if view.follow:
            self._follow(view, scene)

    def _follow(self, view: ClientView, scene: Scene) -> None:
        target = scene.alignment.end_m if scene.alignment is not None else None
        pose = operator_camera(scene.tcp_m, target, top_down=view.top_down)
        wanted = (pose.position_m, pose.look_at_m)
        if view.camera is None:
            current = wanted
        else:
            current = (
                view.camera[0] + CAMERA_SMOOTHING * (wanted[0] - view.camera[0]),
                view.camera[1] + CAMERA_SMOOTHING * (wanted[1] - view.camera[1]),
            )
            moved = max(float(np.max(np.abs(current[0] - view.camera[0]))),
                        float(np.max(np.abs(current[1] - view.camera[1]))))  # fmt: skip
            if moved < CAMERA_TOLERANCE_M * CAMERA_SMOOTHING:
                return
        view.camera = current
        cam = view.client.camera
        with view.client.atomic():
            # In this order: viser moves look_at along with a new position, so the point to
            # look at is set after the position.
            cam.position = current[0]
            cam.look_at = current[1]


def _readouts(scene: Scene) -> str:
    g = {x.name: x.value for x in scene.gauges}
    line = scene.alignment
    align = f" · alignment **{line.distance_m * 1e3:.0f} mm**" if line is not None else ""
    return (
        f"α **{g['alpha']:.2f}** · grip **{g['force_n']:.1f} N** · "
        f"pad **{g['pressure_psi']:+.1f} psi**{align}"
    )


def _local(
    parent: FloatArray, position_m: FloatArray, wxyz: FloatArray | None
) -> tuple[FloatArray, FloatArray]:
    """A base-frame pose expressed in a parent frame (4, 4): local position and quaternion."""
    r = parent[:3, :3]
    local_pos: FloatArray = r.T @ (position_m - parent[:3, 3])
    if wxyz is None:
        return local_pos, np.array([1.0, 0.0, 0.0, 0.0])
    return local_pos, quat_from_matrix(r.T @ matrix_from_quat(wxyz))


def make_viewer(
    source: Callable[[], Any],
    *,
    port: int,
    host: str = "127.0.0.1",
    catalog: Mapping[str, ObjectSpec],
    secret: str | None,
    sessions: sessionmaker[Session] | None = None,
    rate_hz: float = 40.0,
    use_meshes: bool = True,
) -> Viewer:
    """Start a viser server (the next free port from ``port``) and its viewer, in this process.

    The server runs this in the viewer's own process (:mod:`server.viewer.process`); tests of
    the viewer's own logic call it directly.
    """
    server = viser.ViserServer(host=host, port=port, label="RISO 3D view", verbose=False)
    viewer = Viewer(server, source, catalog, secret=secret, sessions=sessions, rate_hz=rate_hz,
                    use_meshes=use_meshes)  # fmt: skip
    viewer.start()
    return viewer
