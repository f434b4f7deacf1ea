"""Replaying a recorded run: samples written by the real recorder come back as the same states."""

from __future__ import annotations

import secrets
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from riso_control.backends.sim import SimBackend
from riso_control.catalog import by_name
from riso_control.controller import SHARED_VARIANTS, Controller, ControllerConfig, TickRecord
from riso_control.input_mapping import N_BUTTONS, GamepadSnapshot
from riso_control.scene import random_layout
from riso_control.sim.world import Simulator
from riso_control.station import Station
from server.context import layout_to_json
from server.db import crud, models
from server.db.engine import make_engine, make_session_factory, upgrade_to_head
from server.db.sample_writer import SampleWriter
from server.loop.control_loop import LoopView
from server.loop.recording import DbWorker, RunRecorder
from server.viewer.app import make_viewer
from server.viewer.feed import frame_from_view
from server.viewer.replay import _recorded_pad_hover_m, finished_run_ids, load_recorded_run
from server.viewer.scene import build_scene
from studies.protocol import load_protocol
from tests.viewer.conftest import free_port
from tests.viewer.viser_wire import fake_tab

N_TICKS = 300


def _record_run(tmp_path: Path) -> tuple[sa.orm.sessionmaker[sa.orm.Session], int,
                                          list[TickRecord], dict[str, object]]:  # fmt: skip
    engine = make_engine(f"sqlite:///{tmp_path / 'replay.sqlite3'}")
    upgrade_to_head(engine)
    sessions = make_session_factory(engine)
    protocol = load_protocol("riso-2023")
    specs = protocol.catalog()
    layout = random_layout(specs, 3)
    with sessions.begin() as session:
        study = models.Study(name="replay", protocol="riso-2023", protocol_spec={})
        participant = models.Participant(
            study=study, code="P01", condition_order=["shared"], position=0
        )
        run = models.Run(
            participant=participant, condition="shared", seed=3, layout=layout_to_json(layout),
            operator_token_hash=secrets.token_hex(32), n_objects=len(specs), status="running",
        )  # fmt: skip
        session.add(run)
        session.flush()
        run_id = run.id
    writer = SampleWriter(engine)
    db = DbWorker(sessions)
    station = Station(
        SimBackend(Simulator(specs, layout)), Controller(protocol.controller_config("shared"))
    )
    recorder = RunRecorder(run_id, writer, db, t0_s=station.state.t_s)
    records = []
    for k in range(N_TICKS):
        # Forward for a second, then left, then down: every joint sample differs.
        axes = (0.0, -0.8, 0.0, 0.0) if k < 100 else (-0.8, 0.0, 0.0, 0.0)
        if k >= 200:
            axes = (0.0, 0.0, 0.0, 0.8)
        tick = station.tick(GamepadSnapshot(axes, (0.0,) * N_BUTTONS))
        recorder.record(tick, 0.01)
        records.append(tick.record)
    assert writer.flush(30.0) and db.flush(30.0)
    t0 = records[0].t_s
    with sessions.begin() as session:
        name = layout[0].name
        # A lift and a landing, as the simulator would report them, to replay a held object.
        session.add(
            models.Event(
                run_id=run_id,
                t_s=records[150].t_s - t0,
                kind="lifted",
                data={"object": name, "grasp": "rigid", "items": 1, "where": ""},
            )
        )
        session.add(
            models.Event(
                run_id=run_id,
                t_s=records[250].t_s - t0,
                kind="landed",
                data={"object": name, "grasp": "", "items": 1, "where": "bin"},
            )
        )
        session.get_one(models.Run, run_id).status = "finished"
    writer.close()
    db.close()
    return sessions, run_id, records, {"first": layout[0].name, "specs": specs}


def test_replay_states_match_the_recorded_ticks(tmp_path: Path) -> None:
    sessions, run_id, records, info = _record_run(tmp_path)
    catalog = by_name(info["specs"])  # type: ignore[arg-type]
    assert finished_run_ids(sessions) == [run_id]
    run = load_recorded_run(sessions, run_id, catalog)
    assert len(run) == N_TICKS
    for i in (0, 50, 99, 150, 220, N_TICKS - 1):
        state, rec = run.state_at(i), records[i]
        assert state.t_s == pytest.approx(rec.t_s - records[0].t_s, abs=1e-9)
        np.testing.assert_allclose(state.q_rad, rec.q_rad, atol=1e-5)
        np.testing.assert_allclose(state.a_h, rec.a_h, atol=1e-6)
        np.testing.assert_allclose(state.a_r, rec.a_r, atol=1e-6)
        np.testing.assert_allclose(state.a, rec.a, atol=1e-6)
        np.testing.assert_allclose(state.belief, rec.belief, atol=1e-6)
        assert state.alpha == pytest.approx(rec.alpha)
        assert state.gripper_width_m == pytest.approx(rec.gripper_width_m, abs=1e-6)
        # The same record type as the live tick, with what the sample stored.
        assert type(state) is type(rec) and state.mode == rec.mode == "shared"
        np.testing.assert_allclose(state.ee_m, rec.ee_m, atol=1e-9)
        np.testing.assert_allclose(state.grasp_pos_m, rec.grasp_pos_m, atol=1e-5)
        assert state.pressure_psi == rec.pressure_psi
        assert state.pressure_setpoint_psi == rec.pressure_setpoint_psi
        assert (state.input_active, state.over_table) == (rec.input_active, rec.over_table)
    # Before any event the belief's rows are exactly the live objects, in the same order.
    assert run.state_at(100).objects == records[100].objects
    # The replay draws the same scene the live view drew for that tick (float32 aside).
    live = build_scene(records[100], run.objects_at(100), catalog)
    replayed = build_scene(run.state_at(100), run.objects_at(100), catalog)
    np.testing.assert_allclose(live.tcp_m, replayed.tcp_m, atol=1e-4)
    assert replayed.alignment is not None and live.alignment is not None
    assert (replayed.alignment.object, replayed.alignment.grasp) == (
        live.alignment.object, live.alignment.grasp)  # fmt: skip
    np.testing.assert_allclose(
        [a.vector for a in replayed.arrows], [a.vector for a in live.arrows], atol=1e-6
    )
    # The lifted object rides with the hand between the events, then lies in the bin.
    first = str(info["first"])
    held_a = next(v for v in run.objects_at(160) if v.name == first)
    held_b = next(v for v in run.objects_at(240) if v.name == first)
    assert held_a.status == held_b.status == "held"
    np.testing.assert_allclose(held_b.centre_m - held_a.centre_m,
                               records[240].ee_m - records[160].ee_m, atol=1e-4)  # fmt: skip
    assert next(v for v in run.objects_at(299) if v.name == first).status == "in_bin"
    assert first not in run.state_at(200).objects


def test_a_replay_draws_the_aim_of_the_controller_that_ran(tmp_path: Path) -> None:
    """The run's provenance names its controller: a conservative run's pad target is drawn at
    its 1 cm hover, a paper run's on the top face, a run without provenance at the default."""
    sessions, run_id, _, info = _record_run(tmp_path)
    catalog = by_name(info["specs"])  # type: ignore[arg-type]
    assert load_recorded_run(sessions, run_id, catalog).pad_hover_m is None
    protocol = load_protocol("riso-2023")
    hover = SHARED_VARIANTS["conservative"]["pad_hover_m"]
    assert isinstance(hover, float) and hover > 0.0
    for variant, expected in (("conservative", hover), ("paper", 0.0)):
        config = ControllerConfig.preset(variant)
        with sessions.begin() as session:
            crud.record_run_provenance(
                session.get_one(models.Run, run_id), protocol, controller=config
            )
        run = load_recorded_run(sessions, run_id, catalog)
        assert run.pad_hover_m == expected
        # A tick whose most likely hypothesis is a pad: the line ends at that robot's aim.
        state = run.state_at(100)
        belief = np.full(state.belief.shape, 1e-3)
        belief[0, 1] = 1.0
        belief /= belief.sum()
        views = run.objects_at(100)
        scene = build_scene(replace(state, belief=belief), views, catalog,
                            pad_hover_m=run.pad_hover_m)  # fmt: skip
        assert scene.alignment is not None and scene.alignment.grasp == "soft_1"
        top = next(v for v in views if v.name == state.objects[0])
        assert scene.alignment.end_m[2] == pytest.approx(top.height_m + expected, abs=1e-9)


@pytest.mark.parametrize(
    "provenance",
    [None, [], {"controller": None}, {"controller": {"human": {"pad_hover_m": 0.01}}},
     {"controller": {"shared": {"pad_hover_m": "0.01"}}},
     {"controller": {"shared": {"pad_hover_m": True}}},
     {"controller": {"shared": {"pad_hover_m": float("nan")}}},
     {"controller": {"shared": {"pad_hover_m": 0.5}}}],
)  # fmt: skip
def test_a_provenance_without_a_usable_aim_gives_none(provenance: object) -> None:
    assert _recorded_pad_hover_m(provenance, "shared") is None
    assert (
        _recorded_pad_hover_m({"controller": {"shared": {"pad_hover_m": 0.01}}}, "shared") == 0.01
    )


def test_the_live_frame_names_the_loops_controller_aim() -> None:
    config = ControllerConfig.preset("conservative")
    frame = frame_from_view(LoopView(None, 7, "running", 1, True, controller=config))
    assert frame.pad_hover_m == config.pad_hover_m == SHARED_VARIANTS["conservative"]["pad_hover_m"]
    assert frame_from_view(LoopView(None, None, "idle", -1, False)).pad_hover_m is None


def test_a_clients_replay_runs_through_the_writers_request_queue(tmp_path: Path) -> None:
    sessions, run_id, records, info = _record_run(tmp_path)
    catalog = by_name(info["specs"])  # type: ignore[arg-type]
    viewer = make_viewer(lambda: None, port=free_port(), catalog=catalog, sessions=sessions,
                         secret=None, use_meshes=False)  # fmt: skip
    port = viewer.server.get_port()
    try:
        with fake_tab(f"ws://127.0.0.1:{port}"):
            deadline = time.monotonic() + 20.0
            while not viewer._clients and time.monotonic() < deadline:
                time.sleep(0.05)
            ((cid, view),) = viewer._clients.items()
            assert view.is_admin
            viewer.request("load", cid, str(run_id))
            deadline = time.monotonic() + 10.0
            while view.replay is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert view.replay is not None
            viewer.request("seek", cid, records[120].t_s - records[0].t_s)
            time.sleep(0.3)
            state = view.replay.run.state_at(view.replay.index)
            np.testing.assert_allclose(state.q_rad, records[120].q_rad, atol=1e-5)
            assert f"run {run_id}" in str(view.sent.get(f"{id(view.status)}.content"))
            viewer.request("speed", cid, "4")
            viewer.request("play", cid, True)
            time.sleep(0.5)
            assert view.replay.index > 120 + 100  # ≥ 0.5 s × 4 of the 0.01 s ticks
            viewer.request("play", cid, False)
            viewer.request("trial", cid, "0")
            time.sleep(0.3)
            start = view.replay.run.trial_start_index(0)
            assert start is not None and view.replay.index == start
            assert viewer.errors == 0
            viewer.request("live", cid)
            time.sleep(0.3)
            assert view.replay is None and view.replay_nodes is None
    finally:
        viewer.stop()
