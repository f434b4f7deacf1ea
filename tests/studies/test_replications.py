"""Replicated simulated studies: the A/A false-positive rate, the designs' seeding, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest

from server.cli import main
from studies.analysis import METRIC_NAMES
from studies.protocol import load_protocol
from studies.runner import StudyDesign, run_seed, simulate_replications, study_jobs

REPO_ROOT = Path(__file__).resolve().parents[2]
SCHEMA = json.loads((REPO_ROOT / "studies" / "results.schema.json").read_text())

#: A/A test design, ours, sized to run in about 1-2 minutes on a quiet 2-core machine (240 runs of
#: about 3,000 ticks): two objects of the riso-2023 protocol (one rigid, one soft, so both grasp
#: types are exercised), five participants, 24 replications, 4 metrics = 96 tests. The timeout
#: leaves room for a machine shared with other work.
AA_OBJECTS = ("Chocolate Syrup", "Dice")
AA_PARTICIPANTS = 5
AA_REPLICATIONS = 24


def protocol_subset(tmp_path: Path, names: tuple[str, ...]) -> Path:
    """The shipped protocol with only the named objects, as a protocol file."""
    text = (REPO_ROOT / "studies" / "riso_2023" / "protocol.toml").read_text("utf-8")
    head, *objects = text.split("[[object]]")
    kept = [o for o in objects if any(f'name = "{n}"' in o for n in names)]
    assert len(kept) == len(names)
    path = tmp_path / "subset.toml"
    path.write_text(head + "".join("[[object]]" + o for o in kept), "utf-8")
    # The protocol names its operator model relative to itself: the subset needs the same file.
    model = REPO_ROOT / "studies" / "riso_2023" / "operator_model.json"
    (tmp_path / model.name).write_bytes(model.read_bytes())
    return path


@pytest.mark.timeout(2400)
def test_an_aa_study_rejects_at_most_15_percent_of_the_time(tmp_path: Path) -> None:
    protocol = protocol_subset(tmp_path, AA_OBJECTS)
    results, runs = simulate_replications(
        AA_PARTICIPANTS,
        100,
        AA_REPLICATIONS,
        protocol_name=str(protocol),
        design=StudyDesign(conditions=("human", "human")),
    )
    jsonschema.validate(results, SCHEMA)
    assert results["conditions"] == ["human_a", "human_b"]
    reps = results["replications"]
    rates = {m: reps["metrics"][m]["rejection_rate"] for m in METRIC_NAMES}
    pooled = sum(rates.values()) / len(rates)
    print(f"A/A false-positive rate: pooled {pooled:.3f}, per metric {rates}")
    assert pooled <= 0.15
    # The test would pass vacuously if the statistics were undefined: the continuous metrics
    # must give a p in every replication.
    for metric in ("grasp_time_s", "grasp_distance_m", "input_time_s"):
        assert all(p is not None for p in reps["metrics"][metric]["p"])
    # The runs are the subset's (not the shipped protocol's 15 objects), and the arms are real,
    # independent runs: no participant's two runs share a layout.
    for study in runs:
        assert all({t.object for t in run.trials} <= set(AA_OBJECTS) for run in study)
        by_participant: dict[str, set[int]] = {}
        for run in study:
            by_participant.setdefault(run.participant, set()).add(run.seed)
        assert all(len(seeds) == 2 for seeds in by_participant.values())


def test_aa_arms_get_their_own_seeds_and_crn_shares_one() -> None:
    protocol = load_protocol()
    aa = study_jobs(protocol, 4, 7, StudyDesign(conditions=("human", "human")))
    assert {j.arm for j in aa} == {"human_a", "human_b"}
    for i in range(4):
        seeds = {j.arm: j.seed for j in aa if j.participant_index == i}
        assert seeds["human_a"] != seeds["human_b"]
    crn = study_jobs(protocol, 4, 7, StudyDesign(common_random_numbers=True))
    for i in range(4):
        assert len({j.seed for j in crn if j.participant_index == i}) == 1
    # The default Human vs Shared design keeps the seeds runs have always had.
    default = study_jobs(protocol, 4, 7)
    for j in default:
        assert j.seed == run_seed(7, j.participant_index, j.condition)
    # Counterbalanced: half the roster runs the second arm first.
    firsts = [j.condition for j in default[::2]]
    assert firsts == ["shared", "human", "shared", "human"]


def test_an_unknown_condition_is_refused_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    code = main(["simulate-study", "--participants", "1", "--conditions", "human,robot",
                 "--out", str(out)])  # fmt: skip
    assert code == 2
    assert "'robot'" in capsys.readouterr().err
    assert not out.exists()
    assert main(["simulate-study", "--conditions", "human", "--out", str(out)]) == 2
    assert "two names" in capsys.readouterr().err
    with pytest.raises(ValueError, match="replication"):
        simulate_replications(1, 1, 0)


@pytest.mark.timeout(900)
def test_the_cli_reports_replications_that_validate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    protocol = protocol_subset(tmp_path, ("Dice",))
    out = tmp_path / "r.json"
    code = main(["simulate-study", "--protocol", str(protocol), "--participants", "2",
                 "--seed", "3", "--replications", "3", "--paired-layout",
                 "--out", str(out)])  # fmt: skip
    assert code == 0
    results = json.loads(out.read_text())
    jsonschema.validate(results, SCHEMA)
    reps = results["replications"]
    assert reps["k"] == 3 and reps["diff"] == "human - shared"
    for metric in METRIC_NAMES:
        entry = reps["metrics"][metric]
        assert len(entry["p"]) == len(entry["dz"]) == 3
        assert 0.0 <= entry["power_shared_better"] <= 1.0
        assert 0.0 <= entry["power_human_better"] <= 1.0
    assert results["design"]["common_random_numbers"] is True
    assert results["provenance"]["protocol"]["name"] == "riso-2023"
    printed = capsys.readouterr().out
    assert "3 replications of n = 2" in printed and "power shared better" in printed
    # The first replication's §5 fields are those of a single study with the same seed.
    single, _ = simulate_replications(
        2, 3, 1, protocol_name=str(protocol), design=StudyDesign(common_random_numbers=True)
    )
    assert single["metrics"] == results["metrics"]
    assert reps["metrics"]["grasp_time_s"]["p"][0] == single["metrics"]["grasp_time_s"]["p"]
