"""The protocol, counterbalancing, seeded runs and the CLI's results file."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest

from server.cli import main
from studies.protocol import ProtocolError, load_protocol, parse_protocol
from studies.runner import participant_skill, run_seed, simulate_run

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
