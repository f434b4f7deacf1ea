"""The protocol, counterbalancing, seeded runs and the CLI's results file."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from riso_control.station import StationTick
from server.cli import main
from studies.protocol import ProtocolError, load_protocol, parse_protocol
from studies.runner import TickLog, participant_skill, run_seed, simulate_run

SCHEMA = json.loads((Path(__file__).parents[2] / "studies" / "results.schema.json").read_text())


def test_protocol_has_the_studys_objects_conditions_and_parameters() -> None:
    p = load_protocol("riso-2023")
    assert p.conditions == ("human", "shared")
    assert len(p.objects) == 15
    assert {o.name for o in p.objects if o.grasp == "rigid"} == {
        "Chocolate Syrup",
        "Lego Tower",
        "Glue Bottle",
    }
    assert p.controller_config("human").mode == "human"
    shared = p.controller_config("shared")
    assert shared.mode == "shared" and shared.alpha == p.alpha and shared.beta == p.beta


@pytest.mark.parametrize("roster", [5, 10])
def test_counterbalancing_puts_half_the_roster_on_each_order(roster: int) -> None:
    p = load_protocol()
    orders = [p.condition_order(i) for i in range(roster)]
    shared_first = sum(o[0] == "shared" for o in orders)
    assert shared_first in (roster // 2, (roster + 1) // 2)
    assert all(sorted(o) == ["human", "shared"] for o in orders)


def test_a_bad_protocol_field_is_named() -> None:
    data = {
        "name": "x",
        "conditions": ["human", "robot"],
        "trial_timeout_s": 60.0,
        "control_rate_hz": 100.0,
        "shared": {"alpha": 0.5, "beta": 10.0},
        "object": [{"name": "Dice", "grasp": "soft"}],
    }
    with pytest.raises(ProtocolError, match="conditions"):
        parse_protocol(data)
    data["conditions"] = ["human", "shared"]
    data["shared"] = {"alpha": 1.5, "beta": 10.0}
    with pytest.raises(ProtocolError, match="alpha"):
        parse_protocol(data)


def test_the_same_seed_gives_the_same_run() -> None:
    p = load_protocol()
    skill = participant_skill(7, 0)
    seed = run_seed(7, 0, "shared")
    a = simulate_run(p, "shared", skill, seed, max_sim_time_s=25.0)
    b = simulate_run(p, "shared", skill, seed, max_sim_time_s=25.0)
    assert a == b
    c = simulate_run(p, "shared", skill, seed + 1, max_sim_time_s=25.0)
    assert (c.grasp_distance_m, c.trials) != (a.grasp_distance_m, a.trials)


@pytest.mark.timeout(600)
def test_the_cli_writes_results_that_validate_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    figs = tmp_path / "figs"
    code = main(
        ["simulate-study", "--participants", "2", "--seed", "3", "--out", str(out),
         "--figures", str(figs)]
    )  # fmt: skip
    assert code == 0
    results = json.loads(out.read_text())
    jsonschema.validate(results, SCHEMA)
    assert results["participants"] == 2
    assert set(results["per_object_success"]) == {"human", "shared"}
    assert {p.name for p in figs.iterdir()} >= {"metrics.svg", "metrics.png", "per_object.pdf"}


def test_the_shared_condition_is_the_papers_mode_with_the_protocols_grasp_phase() -> None:
    p = load_protocol()
    shared = p.controller_config("shared")
    assert p.shared_variant == "paper" and p.practice_s == 300.0
    assert not shared.assist_only_with_input and shared.grasp_assist
    assert shared.pad_hover_m == 0.0
    assert shared.contact_force_setpoint_n == 15.0
    assert shared.contact_force_gain_mps_per_n == 0.002
    assert shared.grasp_phase_radius_m == 0.05
    human = p.controller_config("human")
    assert human.alpha == 1.0 and human.mode == "human"


def _minimal(**shared: object) -> dict[str, object]:
    return {
        "name": "x",
        "conditions": ["human", "shared"],
        "trial_timeout_s": 60.0,
        "control_rate_hz": 100.0,
        "shared": {"alpha": 0.5, "beta": 10.0, **shared},
        "object": [{"name": "Dice", "grasp": "soft"}],
    }


def test_the_conservative_variant_can_be_chosen() -> None:
    p = parse_protocol(_minimal(variant="conservative"))
    cfg = p.controller_config("shared")
    assert cfg.assist_only_with_input and not cfg.grasp_assist and cfg.pad_hover_m == 0.01


@pytest.mark.parametrize(
    ("shared", "match"),
    [
        ({"variant": "bold"}, "shared.variant"),
        ({"alpha_gating": "yes"}, "alpha_gating"),
        ({"alpha_gate_margin": 1.5}, "alpha_gate_margin"),
        ({"grasp": {"contact_force_setpoint_n": 30.0}}, "contact_force_setpoint_n"),
        ({"grasp": {"contact_force_gain_mps_per_n": -1.0}}, "contact_force_gain_mps_per_n"),
        ({"grasp": {"align_gain_per_s": "fast"}}, "align_gain_per_s"),
        ({"grasp": {"setpoint": 15.0}}, "unknown field"),
        ({"grasp": 3}, "shared.grasp"),
    ],
)
def test_bad_shared_values_are_named(shared: dict[str, object], match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        parse_protocol(_minimal(**shared))


def test_the_tick_log_keeps_the_records_fields_by_name_past_its_first_block() -> None:
    ticks: list[StationTick] = []
    p = load_protocol()
    simulate_run(p, "shared", participant_skill(3, 0), 5, max_sim_time_s=2.0, on_tick=ticks.append)
    assert len(ticks) > 4 * 7
    log = TickLog(capacity=7)  # so it grows several times over the run
    for tick in ticks:
        log.add(tick)
    assert log.n == len(ticks)
    for name in TickLog.METRIC_FIELDS:
        expected = np.array([getattr(t.record, name) for t in ticks])
        np.testing.assert_array_equal(log.column(name), expected)
        assert log.column(name).dtype == expected.dtype
    with pytest.raises(ValueError, match="mode"):
        TickLog(("t_s", "mode"))  # text, not a number
    with pytest.raises(ValueError, match="belief"):
        TickLog(("belief",))  # its shape changes as objects leave
