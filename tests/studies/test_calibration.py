"""The operator model's calibration: the statistics, the search and the committed fit."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from riso_control import _native
from studies import calibration
from studies.calibration import (
    PAPER_HUMAN_SUCCESS,
    TELEOP_TARGETS,
    Budget,
    calibrate,
    nelder_mead,
    reevaluate,
    teleop_stats,
    write_operator_model,
)
from studies.participants import Population, load_population
from studies.protocol import load_protocol


def _square_wave_log(
    on_s: float, off_s: float, cycles: int, value: float = 0.6, dt_s: float = 0.01
) -> tuple[list[float], np.ndarray, np.ndarray]:
    """A stick pushed on x for ``on_s``, released for ``off_s``; the arm moves while pushed."""
    n = round(cycles * (on_s + off_s) / dt_s)
    t = [i * dt_s for i in range(n)]
    phase = np.array([(ti % (on_s + off_s)) < on_s for ti in t])
    axes = np.zeros((n, 3))
    axes[phase, 0] = value
    v = np.where(phase, 0.1, 0.0)
    ee = np.zeros((n, 3))
    ee[:, 0] = np.cumsum(v) * dt_s
    return t, axes, ee


def test_stats_of_a_known_pattern() -> None:
    t, axes, ee = _square_wave_log(0.5, 1.0, 20)
    s = teleop_stats(t, axes, ee)
    assert s.active_share == pytest.approx(1 / 3, abs=0.03)
    assert s.single_axis_share == 1.0
    assert s.all_three_share == 0.0
    assert s.magnitude == pytest.approx(0.6)
    assert s.full_deflection_share == 0.0
    # 20 bursts in 30 s; lengths quantised by the 0.125 s sampling, as the lab's were.
    assert s.bursts_per_min == pytest.approx(40.0, rel=0.06)
    assert s.burst_median_s == pytest.approx(0.5, abs=0.13)
    assert s.pause_median_s == pytest.approx(1.0, abs=0.13)
    assert s.speed_active_mps == pytest.approx(0.1, rel=0.1)
    # The sample after each release still shows the last interval's motion (backward speed).
    assert 0.1 < s.released_motion_share < 0.3


def test_all_three_axes_and_full_deflection_are_counted() -> None:
    t, axes, ee = _square_wave_log(0.5, 0.5, 10, value=1.0)
    axes[:, 1] = axes[:, 0]
    axes[:, 2] = -axes[:, 0]
    s = teleop_stats(t, axes, ee)
    assert s.all_three_share == 1.0
    assert s.single_axis_share == 0.0
    assert s.full_deflection_share == 1.0


def test_gaps_in_the_log_are_not_counted() -> None:
    t, axes, ee = _square_wave_log(0.5, 0.5, 10)
    # Ten seconds of nothing logged in the middle of a pause: not run time.
    t_gap = [ti if ti < 4.7 else ti + 10.0 for ti in t]
    a = teleop_stats(t, axes, ee)
    b = teleop_stats(t_gap, axes, ee)
    assert b.active_share == pytest.approx(a.active_share, abs=0.03)
    assert b.bursts_per_min == pytest.approx(a.bursts_per_min, rel=0.1)


def test_stats_reject_bad_shapes() -> None:
    with pytest.raises(ValueError):
        teleop_stats([0.0, 0.01], np.zeros((2, 2)), np.zeros((2, 3)))
    with pytest.raises(ValueError):
        teleop_stats([0.0], np.zeros((1, 3)), np.zeros((1, 3)))


def test_nelder_mead_finds_a_quadratic_minimum_within_its_budget() -> None:
    calls = []
    target = np.array([0.3, 0.7, 0.5])

    def f(u: np.ndarray) -> float:
        calls.append(u)
        return float(np.sum((u - target) ** 2))

    u, value = nelder_mead(f, np.full(3, 0.5), np.random.default_rng(0), max_evaluations=120)
    assert len(calls) <= 120
    assert value < 1e-3
    assert np.allclose(u, target, atol=0.03)


def test_budget_rejects_nonsense() -> None:
    with pytest.raises(ValueError):
        Budget(evaluations=0).validate()
    with pytest.raises(ValueError):
        Budget(max_sim_time_s=0.0).validate()


def test_reduced_budget_fit_is_reproduced_bit_for_bit(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Same seed, same file. (A reduced budget: 2 candidates, runs cut at 25 s of sim time.)"""
    budget = Budget(evaluations=2, runs_per_eval=1, final_runs=1, max_sim_time_s=25.0)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    write_operator_model(calibrate(3, budget, workers=1), a)
    write_operator_model(calibrate(3, budget, workers=1), b)
    assert a.read_bytes() == b.read_bytes()
    doc = json.loads(a.read_text())
    assert doc["condition"] == "human"
    assert set(doc["fit"]["statistics"]) == set(TELEOP_TARGETS)
    assert set(doc["fit"]["per_object"]) == set(PAPER_HUMAN_SUCCESS)
    # Another seed explores other directions and other participants.
    c = calibrate(4, budget, workers=1)
    assert c["final_run_seeds"] != doc["final_run_seeds"]


def _committed() -> dict:  # type: ignore[type-arg]
    text = resources.files("studies").joinpath("riso_2023/operator_model.json").read_text()
    return json.loads(text)  # type: ignore[no-any-return]


def test_the_protocol_uses_the_committed_fit() -> None:
    doc = _committed()
    protocol = load_protocol("riso-2023")
    assert protocol.population() == Population.from_dict(doc["population"])
    assert load_population() == protocol.population()
    assert doc["condition"] == "human"
    # The documented command (`riso calibrate-operator --seed 1`, default budget) is the one
    # that made the committed file: whole runs, the default counts.
    default = Budget()
    assert doc["seed"] == 1
    assert doc["budget"] == {
        "evaluations": default.evaluations,
        "runs_per_eval": default.runs_per_eval,
        "final_runs": default.final_runs,
        "max_sim_time_s": None,
    }


def test_committed_residuals_match_its_runs() -> None:
    """The stored fit table is the medians and shares of its stored runs (no hand edits)."""
    doc = _committed()
    runs = doc["final_runs"]
    assert len(runs) == doc["budget"]["final_runs"]
    for name, row in doc["fit"]["statistics"].items():
        median = float(np.median([r["stats"][name] for r in runs]))
        assert row["simulated"] == pytest.approx(median, abs=2e-6)
        assert row["residual"] == pytest.approx(row["simulated"] - row["target"], abs=2e-6)
    mean = np.mean([r["success"] for r in runs])
    objects = doc["fit"]["per_object"]
    assert np.mean([o["simulated_pct"] for o in objects.values()]) == pytest.approx(
        100 * mean, abs=1e-3
    )


def test_committed_runs_are_reproduced_from_its_parameters() -> None:
    """Re-simulate the committed fit's first run from its parameters and seeds: same figures.

    Fails when the physics, the controller or the operator changed since the fit: re-run
    ``riso calibrate-operator --out studies/riso_2023/operator_model.json --seed 1``.
    """
    doc = _committed()
    (run,) = reevaluate(doc, [0])
    stored = doc["final_runs"][0]
    assert run.success == pytest.approx(stored["success"], abs=1e-6)
    for name, value in run.stats.as_dict().items():
        assert math.isclose(value, stored["stats"][name], abs_tol=2e-6), name


def test_population_file_errors_are_clear(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "m.json"
    bad.write_text('{"population": {"gain_per_m": -1}}')
    with pytest.raises(ValueError, match="gain_per_m"):
        load_population(bad)
    bad.write_text('{"population": {"wings": 2}}')
    with pytest.raises(ValueError, match="unknown"):
        load_population(bad)
    bad.write_text("not json")
    with pytest.raises(ValueError, match="JSON"):
        load_population(bad)


def test_the_command_writes_the_model_and_rejects_a_zero_budget(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from server.cli import main

    out = tmp_path / "model.json"
    args = ["calibrate-operator", "--out", str(out), "--seed", "2", "--budget", "1"]
    quick = ["--runs-per-eval", "1", "--final-runs", "1", "--workers", "1"]
    assert main([*args, *quick, "--max-sim-time-s", "20"]) == 0
    doc = json.loads(out.read_text())
    assert doc["seed"] == 2 and doc["budget"]["evaluations"] == 1
    assert load_population(out) == Population.from_dict(doc["population"])
    bad = tmp_path / "bad.json"
    assert main(["calibrate-operator", "--out", str(bad), "--budget", "0"]) == 2
    assert not bad.exists()


def test_the_fits_behaviour_hash_covers_every_module_a_run_imports() -> None:
    """The operator model records a hash of the code that decides a simulated run; a module a
    run imports that the hash leaves out would let that code change unnoticed."""
    code = (
        "import sys, studies.calibration, studies.runner, riso_control.backends.sim\n"
        "print('\\n'.join(n + ' ' + m.__file__ for n, m in sys.modules.items()"
        " if n.startswith('riso_control') and getattr(m, '__file__', None)))"
    )
    root = Path(calibration.__file__).resolve().parent.parent
    loaded = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root
    ).stdout.splitlines()
    hashed = {root / f for f in calibration.BEHAVIOUR_FILES} | set(
        (root / "riso_control" / "sim").glob("*.py")
    )
    # By module name, so that a compiled module counts as its source. Left out on purpose:
    # package __init__ files (they only re-export), the compiled modules' shared library (built
    # from the hashed sources) and the guard that picks the build (tests/test_native.py shows
    # both builds run alike).
    exempt = {_native.GROUP_NAME + "__mypyc", "riso_control._native"}
    modules = dict(line.split(" ", 1) for line in loaded)
    sources = [
        _native.source_path(name) if name in _native.NATIVE_MODULES else Path(file)
        for name, file in modules.items()
        if name not in exempt
    ]
    missing = [p for p in sources if p.name != "__init__.py" and p.resolve() not in hashed]
    assert not missing, f"modules a run imports but the fit's hash leaves out: {missing}"
    assert all(p.exists() for p in hashed)
