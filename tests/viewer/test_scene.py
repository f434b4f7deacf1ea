"""What the 3D view draws for a given state, checked without a browser."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from riso_control import kinematics
from riso_control.catalog import by_name, load_catalog
from riso_control.controller import SHARED_VARIANTS, ControllerConfig, TickRecord
from riso_control.input_mapping import GamepadSnapshot
from riso_control.records import ObjectView
from server.db.sample_writer import SampleRow
from server.viewer.replay import (
    PlacedObject,
    RecordedEvent,
    RecordedRun,
    RecordedTrial,
    ReplayClock,
)
from server.viewer.scene import (
    GRIP_BLUE,
    PAD_NEUTRAL,
    RELEASE_ORANGE,
    ObjectShape,
    SceneConfig,
    build_scene,
    choose_labels,
    matrix_from_quat,
    operator_camera,
    pad_color,
    quat_from_matrix,
    quat_yaw,
    quat_z_to,
    static_scene,
)

CATALOG = by_name(load_catalog())
NAMES = tuple(sorted(CATALOG))[:3]


def _rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, x, y, z = wxyz
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    out: np.ndarray = r @ v
    return out


def _state(**changes: object) -> TickRecord:
    belief = np.array([[0.5, 0.1, 0.1], [0.1, 0.05, 0.05], [0.02, 0.04, 0.04]])
    base = replace(
        TickRecord.empty(gripper_width_m=0.05),
        a_h=np.array([0.05, -0.02, 0.0]),
        a_r=np.array([0.0, 0.03, -0.01]),
        a=np.array([0.025, 0.005, -0.005]),
        alpha=0.5,
        belief=belief / belief.sum(),
        objects=NAMES,
        force_n=12.0,
        pressure_psi=-6.5,
    )
    return replace(base, **changes)  # type: ignore[arg-type]


def _views(status: str = "table", centre: np.ndarray | None = None) -> list[ObjectView]:
    out = []
    for i, name in enumerate(NAMES):
        spec = CATALOG[name]
        c = np.array([0.4 + 0.1 * i, 0.1 * i, 0.5 * spec.height_m])
        if i == 0 and centre is not None:
            c = centre
        out.append(
            ObjectView(name, spec.grasp, c, spec.height_m, 0.3, status if i == 0 else "table")
        )
    return out


def test_finger_gap_equals_gripper_width() -> None:
    for width in (0.0, 0.03, 0.08):
        scene = build_scene(_state(gripper_width_m=width), _views(), CATALOG)
        tcp = kinematics.tcp_pose(kinematics.Q_HOME_RAD)
        y_axis = tcp[:3, 1]
        f1, f2 = scene.fingers
        # Inner faces: each finger's centre minus half its thickness along the opening axis.
        gap = float((f1.centre_m - f2.centre_m) @ y_axis) - f1.size_m[1]
        assert gap == pytest.approx(width, abs=1e-9)


def test_pad_colour_flips_with_pressure_sign() -> None:
    grip = build_scene(_state(pressure_psi=-13.0), _views(), CATALOG).pads
    release = build_scene(_state(pressure_psi=2.9), _views(), CATALOG).pads
    ambient = build_scene(_state(pressure_psi=0.0), _views(), CATALOG).pads
    assert len(grip) == 2
    assert all(p.color == GRIP_BLUE for p in grip)
    assert all(p.color == RELEASE_ORANGE for p in release)
    assert all(p.color == PAD_NEUTRAL for p in ambient)
    # Half-way to full vacuum is half-way from grey to blue.
    half = pad_color(-6.5)
    assert half[2] > PAD_NEUTRAL[2] and half[2] < GRIP_BLUE[2]


def test_pads_sit_on_the_soft_grasp_frames() -> None:
    scene = build_scene(_state(), _views(), CATALOG)
    tcp = kinematics.tcp_pose(kinematics.Q_HOME_RAD)
    frames = kinematics.grasp_frame_positions(tcp, 0.05)
    assert len(scene.pads) == len(frames) - 1 == 2  # one per soft frame, none missing
    for k, pad in enumerate(scene.pads, start=1):
        face = pad.centre_m + 0.5 * pad.size_m[2] * tcp[:3, 2]
        np.testing.assert_allclose(face, frames[k], atol=1e-9)


def test_held_object_follows_the_gripper() -> None:
    # A held object's centre comes from its view; the drawn body is where the view says.
    q_moved = kinematics.Q_HOME_RAD + np.array([0.4, 0.1, 0.0, 0.1, 0.0, 0.0, 0.0])
    for q in (kinematics.Q_HOME_RAD, q_moved):
        tcp = kinematics.tcp_pose(q)
        centre = tcp[:3, 3] + np.array([0.0, 0.0, -0.03])
        scene = build_scene(_state(q_rad=q), _views("held", centre), CATALOG)
        held = scene.objects[0]
        assert held.status == "held" and held.visible
        np.testing.assert_allclose(held.centre_m, centre)
        assert "held" in held.label


def test_objects_at_catalog_size_and_yaw() -> None:
    scene = build_scene(_state(), _views(), CATALOG)
    for shape in scene.objects:
        spec = CATALOG[shape.name]
        if spec.shape == "box":
            assert shape.size_m == (spec.size_x_m, spec.size_y_m, spec.height_m)
        else:
            assert shape.size_m == (spec.diameter_m, spec.diameter_m, spec.height_m)
        np.testing.assert_allclose(_rotate(shape.wxyz, np.array([1.0, 0, 0]))[:2],
                                   [np.cos(0.3), np.sin(0.3)], atol=1e-9)  # fmt: skip


def test_marginal_labels_sum_to_one_and_tint_follows_them() -> None:
    state = _state()
    scene = build_scene(state, _views(), CATALOG)
    probs = [o.probability for o in scene.objects]
    assert sum(probs) == pytest.approx(1.0)
    np.testing.assert_allclose(probs, state.belief.sum(axis=1))
    for o in scene.objects:
        assert o.label.endswith(f"{o.probability:.0%}")
    # The most likely object is drawn redder than the least likely.
    top, low = scene.objects[0], scene.objects[2]
    assert top.color[0] > low.color[0] and top.color[1] < low.color[1]


def test_arrow_vectors_equal_the_recorded_actions() -> None:
    state = _state()
    scene = build_scene(state, _views(), CATALOG)
    arrows = {a.name: a for a in scene.arrows}
    np.testing.assert_array_equal(arrows["a_h"].vector, state.a_h)
    np.testing.assert_array_equal(arrows["a_r"].vector, state.a_r)
    np.testing.assert_array_equal(arrows["a"].vector, state.a)
    tcp = kinematics.tcp_pose(state.q_rad)
    for a in arrows.values():
        np.testing.assert_allclose(a.start_m, tcp[:3, 3])
        np.testing.assert_allclose(a.end_m - a.start_m, a.scale_s * a.vector)


def test_alignment_line_from_top_grasp_frame_to_its_target() -> None:
    state = _state()
    views = _views()
    scene = build_scene(state, views, CATALOG)
    line = scene.alignment
    assert line is not None
    assert (line.object, line.grasp) == (NAMES[0], "rigid")
    tcp = kinematics.tcp_pose(state.q_rad)
    np.testing.assert_allclose(line.start_m, tcp[:3, 3])
    np.testing.assert_allclose(line.end_m[:2], views[0].centre_m[:2])
    # A soft grasp as the top hypothesis: the line starts at that pad and ends where the
    # controller aims it, on the top face (contact) by default, 1 cm above it for a tick of the
    # conservative variant (the frame or the replayed run names its controller's aim).
    belief = np.full((3, 3), 0.01)
    belief[1, 2] = 0.92
    line = build_scene(_state(belief=belief), views, CATALOG).alignment
    assert line is not None and line.grasp == "soft_2"
    frames = kinematics.grasp_frame_positions(tcp, 0.05)
    np.testing.assert_allclose(line.start_m, frames[2])
    assert ControllerConfig().pad_hover_m == 0.0
    assert line.end_m[2] == pytest.approx(views[1].height_m)
    hover = SHARED_VARIANTS["conservative"]["pad_hover_m"]
    assert isinstance(hover, float)
    hovering = build_scene(_state(belief=belief), views, CATALOG, pad_hover_m=hover).alignment
    assert hovering is not None
    assert hovering.end_m[2] == pytest.approx(views[1].height_m + hover)
    # The tick's own aim wins over the view's default; without one the default is drawn.
    config = SceneConfig(pad_hover_m=hover)
    own = build_scene(_state(belief=belief), views, CATALOG, config, pad_hover_m=0.0).alignment
    assert own is not None and own.end_m[2] == pytest.approx(views[1].height_m)
    default = build_scene(_state(belief=belief), views, CATALOG, config).alignment
    assert default is not None and default.end_m[2] == pytest.approx(views[1].height_m + hover)


def test_no_objects_no_alignment_and_empty_table() -> None:
    state = _state(belief=np.zeros((0, 3)), objects=())
    scene = build_scene(state, [], CATALOG)
    assert scene.alignment is None and scene.objects == ()
    assert "No objects" in scene.belief.markdown()


def test_belief_heat_table_rows() -> None:
    md = build_scene(_state(), _views(), CATALOG).belief.markdown()
    lines = md.splitlines()
    assert len(lines) == 2 + len(NAMES)
    assert lines[2].startswith(f"| {NAMES[0]} |") and "**" in lines[2]


def test_gauges_carry_the_state() -> None:
    gauges = {g.name: g for g in build_scene(_state(), _views(), CATALOG).gauges}
    assert gauges["alpha"].value == 0.5
    assert gauges["force_n"].value == 12.0 and gauges["force_n"].unit == "N"
    assert gauges["pressure_psi"].min_value == -13.0


def test_links_follow_the_kinematic_chain() -> None:
    q = kinematics.Q_HOME_RAD + 0.2
    scene = build_scene(_state(q_rad=q), _views(), CATALOG)
    origins = kinematics.frames(q)[:, :3, 3]
    np.testing.assert_allclose(scene.links[-1].end_m, origins[7])
    np.testing.assert_allclose(scene.links[0].start_m, np.zeros(3))
    for seg in scene.links:
        direction = _rotate(seg.wxyz, np.array([0.0, 0.0, 1.0]))
        np.testing.assert_allclose(direction * seg.length_m, seg.end_m - seg.start_m, atol=1e-9)
    # Fixed link lengths: the same segments for any pose.
    home = build_scene(_state(), _views(), CATALOG)
    assert [s.name for s in home.links] == [s.name for s in scene.links]
    np.testing.assert_allclose([s.length_m for s in home.links],
                               [s.length_m for s in scene.links])  # fmt: skip


def test_quaternions() -> None:
    r = kinematics.tcp_pose(kinematics.Q_HOME_RAD)[:3, :3]
    q = quat_from_matrix(r)
    for axis in np.eye(3):
        np.testing.assert_allclose(_rotate(q, axis), r @ axis, atol=1e-9)
    np.testing.assert_allclose(_rotate(quat_z_to(np.array([0.0, 0, -2])), np.array([0, 0, 1.0])),
                               [0, 0, -1], atol=1e-9)  # fmt: skip


# --- the hand-written maths the scipy versions replaced, kept as the reference ----------------
def _old_quat_from_matrix(m: np.ndarray) -> np.ndarray:
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    out = np.array(q)
    if out[0] < 0.0:
        out = -out
    return out / np.linalg.norm(out)


def _old_quat_z_to(direction: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(direction))
    if n < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    d = direction / n
    w = 1.0 + d[2]
    if w < 1e-9:
        return np.array([0.0, 1.0, 0.0, 0.0])
    q = np.array([w, -d[1], d[0], 0.0])
    return q / np.linalg.norm(q)


def _old_quat_yaw(yaw_rad: float) -> np.ndarray:
    return np.array([math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad)])


def _old_matrix(wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = wxyz
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _rotations() -> list[np.ndarray]:
    """Random rotations (seeded), the arm's own frames, and the half turns (w = 0)."""
    rng = np.random.default_rng(14)
    out = []
    for _ in range(500):
        q = rng.normal(size=4)
        out.append(_old_matrix(q / np.linalg.norm(q)))
    for q_rad in (kinematics.Q_HOME_RAD, rng.uniform(-2.0, 2.0, size=7)):
        out.extend(kinematics.frames(np.asarray(q_rad))[:, :3, :3])
    out += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]),
            np.eye(3)]  # fmt: skip
    return out


def test_quat_from_matrix_matches_the_hand_written_one_within_1e_12() -> None:
    for r in _rotations():
        np.testing.assert_allclose(quat_from_matrix(r), _old_quat_from_matrix(r), atol=1e-12)
        assert quat_from_matrix(r)[0] >= 0.0


def test_matrix_from_quat_matches_the_hand_written_one_within_1e_12() -> None:
    for r in _rotations():
        q = _old_quat_from_matrix(r)
        np.testing.assert_allclose(matrix_from_quat(q), _old_matrix(q), atol=1e-12)


def test_quat_z_to_matches_the_hand_written_one_within_1e_12() -> None:
    rng = np.random.default_rng(11)
    directions = [*rng.normal(size=(500, 3)), *(0.3 * rng.normal(size=(100, 3)))]
    directions += [np.array(v, dtype=float) for v in
                   ([0, 0, 1], [0, 0, -2], [1, 0, 0], [0, -1, 0], [0, 0, 0], [1e-6, 0, -1],
                    [0.0, 1e-3, 1.0])]  # fmt: skip
    for d in directions:
        np.testing.assert_allclose(quat_z_to(d), _old_quat_z_to(d), atol=1e-12, err_msg=str(d))


def test_quat_yaw_matches_the_hand_written_one_within_1e_12() -> None:
    for yaw in np.linspace(-2.0 * math.pi, 2.0 * math.pi, 1441):
        np.testing.assert_allclose(quat_yaw(float(yaw)), _old_quat_yaw(float(yaw)), atol=1e-12)


def test_static_scene_table_and_bin() -> None:
    static = static_scene()
    assert static.table.centre_m[2] < 0.0
    assert len(static.bin_parts) == 5


def _recorded() -> RecordedRun:
    n = 200
    t = np.arange(n) * 0.01
    q = np.tile(kinematics.Q_HOME_RAD, (n, 1))
    q[:, 0] = np.linspace(0.0, 0.5, n)
    name = NAMES[0]
    spec = CATALOG[name]
    samples = []
    for i, t_s in enumerate(t.tolist()):
        belief = np.full((1, 3), 1 / 3) if t_s < 0.5 else np.zeros((0, 3))
        record = replace(TickRecord.empty(q_rad=q[i]), alpha=0.5, belief=belief)
        row = SampleRow.from_tick(
            record, run_id=1, tick=i, t_s=t_s, loop_dt_s=0.01,
            trial_index=0 if t_s < 1.2 else 1, snapshot=GamepadSnapshot.neutral(),
        )  # fmt: skip
        samples.append(row)
    return RecordedRun(
        run_id=1,
        samples=samples,
        layout=(PlacedObject(name, spec.grasp, 0.5, 0.1, 0.0, spec.height_m),),
        events=(
            RecordedEvent(0.5, "lifted", name, "rigid"),
            RecordedEvent(1.0, "landed", name, "", "bin"),
        ),
        trials=(RecordedTrial(0, name, 0.0, 1.1, True),),
    )


def test_recorded_run_objects_follow_events() -> None:
    run = _recorded()
    assert run.objects_at(10)[0].status == "table"
    assert run.state_at(10).objects == (NAMES[0],)
    before, later = run.objects_at(60)[0], run.objects_at(90)[0]
    assert before.status == later.status == "held"
    # Held: moves rigidly with the rigid grasp frame (the TCP).
    q60, q90 = run.state_at(60).q_rad, run.state_at(90).q_rad
    moved = kinematics.tcp_pose(q90)[:3, 3] - kinematics.tcp_pose(q60)[:3, 3]
    np.testing.assert_allclose(later.centre_m - before.centre_m, moved, atol=1e-9)
    landed = run.objects_at(150)[0]
    assert landed.status == "in_bin"
    assert landed.centre_m[2] == pytest.approx(0.5 * landed.height_m)


def test_replay_clock_play_seek_and_jump() -> None:
    clock = ReplayClock(_recorded())
    clock.advance(1.0)
    assert clock.index == 0  # paused
    clock.playing = True
    clock.speed = 2.0
    clock.advance(0.25)
    assert clock.index == 50
    clock.seek(1.5)
    assert clock.index == 150
    assert clock.jump_to_trial(1) and clock.index == 120
    assert not clock.jump_to_trial(7)
    clock.advance(10.0)
    assert clock.index == 199 and not clock.playing


# --- the operator's view: few labels, never overlapping; a camera on the gripper and target ---
def _shape(name: str, x_m: float, y_m: float, p: float, status: str = "table") -> ObjectShape:
    centre = np.array([x_m, y_m, 0.05])
    return ObjectShape(name=name, shape="box", centre_m=centre, size_m=(0.05, 0.05, 0.1),
                       wxyz=np.array([1.0, 0.0, 0.0, 0.0]), color=(0, 0, 0), probability=p,
                       label=name, label_position_m=centre + np.array([0.0, 0.0, 0.07]),
                       status=status, visible=True)  # fmt: skip


def test_only_the_few_most_likely_objects_are_labelled_and_labels_never_overlap() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(1, 25))
        p = rng.dirichlet(np.ones(n))
        objects = [_shape(f"o{i}", float(rng.uniform(0.3, 0.8)), float(rng.uniform(-0.3, 0.3)),
                          float(p[i])) for i in range(n)]  # fmt: skip
        chosen = [o for o in choose_labels(objects, 3, 0.12) if o.show_label]
        assert 1 <= len(chosen) <= 3
        # The most likely object is always named (nothing was chosen before it).
        assert max(objects, key=lambda o: o.probability).name in {o.name for o in chosen}
        for a in chosen:
            for b in chosen:
                if a is not b:
                    assert np.linalg.norm(a.label_position_m[:2] - b.label_position_m[:2]) >= 0.12


def test_a_label_shown_keeps_its_place_on_a_near_tie_and_a_held_object_is_always_named() -> None:
    objects = [_shape("a", 0.4, 0.0, 0.301), _shape("b", 0.6, 0.0, 0.300),
               _shape("c", 0.4, 0.3, 0.2)]  # fmt: skip
    fresh = {o.name for o in choose_labels(objects, 1) if o.show_label}
    kept = {o.name for o in choose_labels(objects, 1, keep=frozenset({"b"})) if o.show_label}
    assert fresh == {"a"} and kept == {"b"}
    held = [*objects, _shape("h", 0.5, 0.1, 0.0, status="held")]
    assert "h" in {o.name for o in choose_labels(held, 1) if o.show_label}


def test_the_operator_camera_frames_the_gripper_and_its_target() -> None:
    fov_half_rad = np.deg2rad(25.0)
    rng = np.random.default_rng(4)
    for _ in range(200):
        tcp = rng.uniform([0.2, -0.4, 0.05], [0.8, 0.4, 0.6])
        target = rng.uniform([0.3, -0.3, 0.0], [0.8, 0.3, 0.1])
        for top in (False, True):
            pose = operator_camera(tcp, target, top_down=top)
            forward = pose.look_at_m - pose.position_m
            forward /= np.linalg.norm(forward)
            for point in (tcp, target):
                ray = point - pose.position_m
                angle = np.arccos(np.clip(ray @ forward / np.linalg.norm(ray), -1.0, 1.0))
                assert angle < fov_half_rad, (tcp, target, top)
            if top:
                assert forward[2] < -0.99  # looking straight down
