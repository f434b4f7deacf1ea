"""The paired statistics of the results JSON, checked against scipy and by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from scipy import stats

import studies
from studies.analysis import (
    METRIC_NAMES,
    RunSummary,
    analyze,
    ci95_dz,
    n_for_power,
    replications_table,
    results_table,
    summarize_replications,
)
from studies.protocol import load_protocol
from studies.provenance import study_provenance

SCHEMA_PATH = Path(studies.__file__).parent / "results.schema.json"
PROVENANCE = study_provenance(load_protocol(), ("human", "shared"))

OBJECTS = [
    {"name": "Chocolate Syrup", "grasp": "rigid"},
    {"name": "Mustard Bottle", "grasp": "soft"},
    {"name": "Sponge", "grasp": "soft_1"},
]

# Grasp times (s) of six participants; shared control is faster for all but P06.
HUMAN_TIME_S = np.array([21.0, 18.5, 25.2, 19.9, 23.1, 20.4])
SHARED_TIME_S = np.array([15.2, 16.0, 18.9, 17.5, 16.8, 21.0])


def summary(
    participant: str, condition: str, value: float, per_object: dict[str, bool] | None = None
) -> RunSummary:
    """A run whose four metrics are derived from one number, so every metric has data."""
    outcomes = per_object if per_object is not None else {o["name"]: True for o in OBJECTS}
    return RunSummary(
        participant=participant,
        condition=condition,
        success=min(1.0, value / 30.0),
        grasp_time_s=value,
        grasp_distance_m=value / 20.0,
        input_time_s=value / 2.0,
        per_object=outcomes,
    )


def known_runs() -> list[RunSummary]:
    runs = []
    for i, (human_s, shared_s) in enumerate(zip(HUMAN_TIME_S, SHARED_TIME_S, strict=True)):
        runs.append(summary(f"P{i + 1:02d}", "human", float(human_s)))
        runs.append(summary(f"P{i + 1:02d}", "shared", float(shared_s)))
    return runs


def validate(results: dict[str, Any]) -> None:
    """Validates analyze's output as the results JSON, which always carries a provenance."""
    schema = json.loads(SCHEMA_PATH.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    with_provenance = {**results, "provenance": PROVENANCE}
    jsonschema.Draft202012Validator(schema).validate(with_provenance)


def test_t_and_p_match_scipy_paired_t_test() -> None:
    entry = analyze(known_runs(), objects=OBJECTS)["metrics"]["grasp_time_s"]
    expected = stats.ttest_rel(HUMAN_TIME_S, SHARED_TIME_S)
    assert entry["t"] == pytest.approx(float(expected.statistic))
    assert entry["p"] == pytest.approx(float(expected.pvalue))
    assert entry["df"] == 5
    assert entry["n"] == 6
    # The paper's sign convention: Human − Shared, so Shared being faster gives a positive t.
    assert entry["diff"] == "human - shared"
    assert entry["t"] > 0.0 and entry["dz"] > 0.0


def test_means_and_standard_errors_per_condition() -> None:
    entry = analyze(known_runs(), objects=OBJECTS)["metrics"]["grasp_time_s"]
    assert entry["human"]["mean"] == pytest.approx(HUMAN_TIME_S.mean())
    assert entry["human"]["se"] == pytest.approx(HUMAN_TIME_S.std(ddof=1) / math.sqrt(6))
    assert entry["shared"]["mean"] == pytest.approx(SHARED_TIME_S.mean())
    assert entry["shared"]["se"] == pytest.approx(SHARED_TIME_S.std(ddof=1) / math.sqrt(6))


def test_dz_is_mean_difference_over_its_standard_deviation() -> None:
    entry = analyze(known_runs(), objects=OBJECTS)["metrics"]["grasp_time_s"]
    diff = [h - s for s, h in zip(SHARED_TIME_S, HUMAN_TIME_S, strict=True)]
    mean = sum(diff) / len(diff)
    sd = math.sqrt(sum((d - mean) ** 2 for d in diff) / (len(diff) - 1))
    assert entry["dz"] == pytest.approx(mean / sd)


def brute_force_ci(t_stat: float, n: int) -> tuple[float, float]:
    """The d_z interval by scanning the noncentrality on a fine grid (no root finder)."""
    grid = np.linspace(t_stat - 15.0, t_stat + 15.0, 30001)  # steps of 0.001
    # scipy's cdf has NaN patches in the far tails; the survival function is finite there.
    cdf = 1.0 - stats.nct.sf(t_stat, n - 1, grid)
    lower = grid[np.nanargmin(np.abs(cdf - 0.975))]
    upper = grid[np.nanargmin(np.abs(cdf - 0.025))]
    return float(lower) / math.sqrt(n), float(upper) / math.sqrt(n)


def test_ci95_contains_dz_and_matches_grid_inversion() -> None:
    entry = analyze(known_runs(), objects=OBJECTS)["metrics"]["grasp_time_s"]
    lower, upper = entry["ci95"]
    assert lower < entry["dz"] < upper
    grid_lower, grid_upper = brute_force_ci(entry["t"], 6)
    assert lower == pytest.approx(grid_lower, abs=2e-3)
    assert upper == pytest.approx(grid_upper, abs=2e-3)


def test_ci95_known_value() -> None:
    # d_z = 0.5 with 20 pairs: t = 0.5·√20. The exact interval (as MBESS::ci.sm gives it) is
    # about [0.028, 0.960]; the normal approximation 0.5 ± 1.96/√20 would be [0.062, 0.938].
    lower, upper = ci95_dz(0.5 * math.sqrt(20), 20) or (math.nan, math.nan)
    grid_lower, grid_upper = brute_force_ci(0.5 * math.sqrt(20), 20)
    assert lower == pytest.approx(grid_lower, abs=2e-3)
    assert upper == pytest.approx(grid_upper, abs=2e-3)
    assert lower == pytest.approx(0.03, abs=0.01)
    assert upper == pytest.approx(0.96, abs=0.01)


def test_ci95_is_symmetric_in_sign() -> None:
    positive = ci95_dz(2.5, 8)
    negative = ci95_dz(-2.5, 8)
    assert positive is not None and negative is not None
    assert negative[0] == pytest.approx(-positive[1], abs=1e-9)
    assert negative[1] == pytest.approx(-positive[0], abs=1e-9)


def test_power_sample_size_falls_as_effect_grows() -> None:
    maybe_sizes = [n_for_power(dz) for dz in (0.2, 0.5, 0.8, 1.2, 2.0)]
    sizes = [n for n in maybe_sizes if n is not None]
    assert len(sizes) == len(maybe_sizes)
    assert sizes == sorted(sizes, reverse=True)
    assert len(set(sizes)) == len(sizes)
    # The textbook figure: a paired t-test at d = 0.5 needs 34 pairs for 80 % power.
    assert n_for_power(0.5) == 34
    assert n_for_power(-0.5) == 34
    assert n_for_power(0.0) is None
    assert n_for_power(None) is None


def test_power_sample_size_is_the_smallest_that_reaches_80_percent() -> None:
    n = n_for_power(0.8)
    assert n is not None

    def power(n_pairs: int) -> float:
        df = n_pairs - 1
        t_crit = stats.t.ppf(0.975, df)
        nc = 0.8 * math.sqrt(n_pairs)
        return float(stats.nct.sf(t_crit, df, nc) + stats.nct.cdf(-t_crit, df, nc))

    assert power(n) >= 0.8 > power(n - 1)


def test_wilcoxon_and_shapiro_are_reported() -> None:
    entry = analyze(known_runs(), objects=OBJECTS)["metrics"]["grasp_time_s"]
    expected = stats.wilcoxon(HUMAN_TIME_S, SHARED_TIME_S)
    assert entry["wilcoxon"]["statistic"] == pytest.approx(float(expected.statistic))
    assert entry["wilcoxon"]["p"] == pytest.approx(float(expected.pvalue))
    expected_shapiro = stats.shapiro(HUMAN_TIME_S - SHARED_TIME_S)
    assert entry["shapiro_p"] == pytest.approx(float(expected_shapiro.pvalue))


def test_identical_conditions_give_null_statistics_and_strict_json() -> None:
    runs = [summary(f"P{i}", c, 10.0 + i) for i in range(4) for c in ("human", "shared")]
    results = analyze(runs, objects=OBJECTS)
    entry = results["metrics"]["grasp_time_s"]
    assert entry["t"] is None
    assert entry["p"] is None
    assert entry["dz"] is None
    assert entry["ci95"] is None
    assert entry["wilcoxon"] is None
    assert entry["shapiro_p"] is None
    assert entry["n_for_80_power"] is None
    assert entry["df"] == 3
    json.dumps(results, allow_nan=False)
    validate(results)


def test_constant_nonzero_difference_gives_null_not_infinity() -> None:
    runs = [summary(f"P{i}", "human", 10.0 + i) for i in range(4)]
    runs += [summary(f"P{i}", "shared", 8.0 + i) for i in range(4)]
    results = analyze(runs, objects=OBJECTS)
    entry = results["metrics"]["grasp_time_s"]
    assert entry["t"] is None
    assert entry["dz"] is None
    assert entry["human"]["mean"] - entry["shared"]["mean"] == pytest.approx(2.0)
    json.dumps(results, allow_nan=False)
    validate(results)


@pytest.mark.parametrize("n_pairs", [0, 1])
def test_too_few_pairs_give_null_statistics(n_pairs: int) -> None:
    runs = [
        summary(f"P{i}", c, 10.0 + i + (c == "shared"))
        for i in range(n_pairs)
        for c in ("human", "shared")
    ]
    results = analyze(runs, objects=OBJECTS)
    assert results["participants"] == n_pairs
    for metric in METRIC_NAMES:
        entry = results["metrics"][metric]
        assert entry["t"] is None and entry["p"] is None and entry["ci95"] is None
        assert entry["human"]["se"] is None
    json.dumps(results, allow_nan=False)
    validate(results)


def test_output_validates_against_the_schema() -> None:
    results = analyze(known_runs(), objects=OBJECTS)
    validate(results)
    assert set(results["metrics"]) == set(METRIC_NAMES)
    # The "soft_1" grasp frame is reported as the object's grasp type.
    assert results["objects"][2] == {"name": "Sponge", "grasp": "soft"}
    json.dumps(results, allow_nan=False)


def test_schema_rejects_a_missing_contract_key() -> None:
    results = analyze(known_runs(), objects=OBJECTS)
    del results["metrics"]["success"]["dz"]
    with pytest.raises(jsonschema.ValidationError):
        validate(results)


def test_unpaired_participants_are_dropped() -> None:
    runs = known_runs()
    # P99 has only a human run, with an outlying time that would move the human mean.
    runs.append(summary("P99", "human", 400.0))
    results = analyze(runs, objects=OBJECTS)
    assert results["participants"] == 6
    entry = results["metrics"]["grasp_time_s"]
    assert entry["n"] == 6
    assert entry["human"]["mean"] == pytest.approx(HUMAN_TIME_S.mean())


def test_per_object_success_is_the_mean_over_participants() -> None:
    runs = []
    for i in range(4):
        runs.append(
            summary(
                f"P{i}",
                "human",
                10.0 + i,
                {"Chocolate Syrup": i == 0, "Mustard Bottle": True, "Sponge": False},
            )
        )
        runs.append(
            summary(
                f"P{i}",
                "shared",
                9.0 + i,
                {"Chocolate Syrup": i < 3, "Mustard Bottle": True, "Sponge": i % 2 == 0},
            )
        )
    table = analyze(runs, objects=OBJECTS)["per_object_success"]
    assert table["human"] == {"Chocolate Syrup": 0.25, "Mustard Bottle": 1.0, "Sponge": 0.0}
    assert table["shared"] == {"Chocolate Syrup": 0.75, "Mustard Bottle": 1.0, "Sponge": 0.5}


def test_duplicate_run_in_one_condition_is_an_error() -> None:
    runs = [*known_runs(), summary("P01", "human", 30.0)]
    with pytest.raises(ValueError, match="more than one 'human' run"):
        analyze(runs, objects=OBJECTS)


def test_unknown_condition_is_an_error() -> None:
    with pytest.raises(ValueError, match="condition 'autonomous'"):
        analyze([summary("P01", "autonomous", 1.0)], objects=OBJECTS)


def test_results_table_shows_every_metric_and_object() -> None:
    results = analyze(known_runs(), objects=OBJECTS)
    text = results_table(results)
    entry = results["metrics"]["grasp_time_s"]
    for label in ("Success rate", "Grasp time (s)", "Grasp distance (m)", "Input time (s)"):
        assert label in text
    for obj in OBJECTS:
        assert obj["name"] in text
    assert f"{entry['t']:.2f}(5)" in text
    assert f"{entry['human']['mean']:.3f} ± {entry['human']['se']:.3f}" in text


def test_results_table_copes_with_null_statistics() -> None:
    runs = [summary("P1", c, 10.0) for c in ("human", "shared")]
    text = results_table(analyze(runs, objects=OBJECTS))
    assert "Grasp time (s)" in text
    assert "nan" not in text.lower()


def _study_with_shift(rng: np.random.Generator, shift_s: float, n: int = 8) -> dict[str, Any]:
    """A Human vs Shared study whose Shared grasp time is ``shift_s`` shorter on average."""
    runs = []
    for i in range(n):
        human_s = 20.0 + rng.normal(0.0, 2.0)
        shared_s = human_s - shift_s + rng.normal(0.0, 1.0)
        runs.append(summary(f"P{i:02d}", "human", human_s))
        runs.append(summary(f"P{i:02d}", "shared", shared_s))
    return analyze(runs, objects=OBJECTS)


def test_replications_list_each_study_and_count_power_by_direction() -> None:
    rng = np.random.default_rng(4)
    studies_ = [_study_with_shift(rng, 3.0) for _ in range(5)]
    # One replication where Human is clearly faster: it counts toward the other direction.
    studies_.append(_study_with_shift(rng, -3.0))
    reps = summarize_replications(studies_)
    assert reps["k"] == 6 and reps["diff"] == "human - shared"
    entry = reps["metrics"]["grasp_time_s"]
    assert entry["p"] == [s["metrics"]["grasp_time_s"]["p"] for s in studies_]
    assert entry["dz"] == [s["metrics"]["grasp_time_s"]["dz"] for s in studies_]
    # A 3 s gain with 1 s noise and 8 pairs is found every time; lower time is better.
    assert entry["power_shared_better"] == pytest.approx(5 / 6)
    assert entry["power_human_better"] == pytest.approx(1 / 6)
    assert entry["rejection_rate"] == pytest.approx(1.0)
    assert all(d > 0 for d in entry["mean_diff"][:5]) and entry["mean_diff"][5] < 0
    # Success rises as time rises in these synthetic runs, and higher success is better: the
    # same replications favour Human on success.
    assert reps["metrics"]["success"]["power_human_better"] == pytest.approx(5 / 6)
    validate({**studies_[0], "replications": reps})


def test_replications_of_a_null_effect_rarely_reject() -> None:
    rng = np.random.default_rng(11)
    reps = summarize_replications([_study_with_shift(rng, 0.0) for _ in range(200)])
    # The paired t-test's size on normal data is 5 %; 200 draws put it within ±4 % nearly always.
    assert 0.01 <= reps["metrics"]["grasp_time_s"]["rejection_rate"] <= 0.09
    assert abs(reps["metrics"]["grasp_time_s"]["dz_mean"]) < 0.1


def test_replications_with_undefined_statistics_count_as_not_significant() -> None:
    runs = [summary(f"P{i}", c, 10.0 + i) for i in range(4) for c in ("human", "shared")]
    reps = summarize_replications([analyze(runs, objects=OBJECTS)] * 3)
    entry = reps["metrics"]["grasp_time_s"]
    assert entry["p"] == [None, None, None]
    assert entry["power_shared_better"] == 0.0 and entry["power_human_better"] == 0.0
    assert entry["n_for_80_power"] is None
    json.dumps(reps, allow_nan=False)


def test_replications_table_names_the_sign_and_both_directions() -> None:
    rng = np.random.default_rng(5)
    results = _study_with_shift(rng, 3.0)
    results["replications"] = summarize_replications([results, _study_with_shift(rng, 3.0)])
    text = replications_table(results)
    assert "human - shared" in text
    assert "power shared better" in text and "power human better" in text
    assert "Input time (s)" in text


def test_replications_must_compare_the_same_arms() -> None:
    a = analyze(known_runs(), objects=OBJECTS)
    b = analyze(
        [
            RunSummary(r.participant, "human_b" if r.condition == "shared" else "human_a",
                       r.success, r.grasp_time_s, r.grasp_distance_m, r.input_time_s,
                       r.per_object)
            for r in known_runs()
        ],
        objects=OBJECTS,
        conditions=("human_a", "human_b"),
    )  # fmt: skip
    with pytest.raises(ValueError, match="same two conditions"):
        summarize_replications([a, b])
    validate(b)
