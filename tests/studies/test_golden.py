"""Golden test: the seed-1, 10-participant simulated study, pinned.

Refactors that claim "behaviour unchanged" (issue 11) must leave this test green: every run's tick
count, simulated time, metrics and trials, and the results JSON, equal to the pinned file.

A change that alters behaviour on purpose (a new operator model, a controller change) regenerates
the pinned file and says so in its commit:

    RISO_REGEN_GOLDEN=1 .venv/bin/python -m pytest -q tests/studies/test_golden.py

The regeneration writes ``golden/study_seed1_p10.json`` and then fails, so that a regenerated file
is never mistaken for a passing comparison; re-run without the variable to check it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import pytest

from studies.provenance import without_volatile
from studies.runner import simulate_study

GOLDEN = Path(__file__).parent / "golden" / "study_seed1_p10.json"
PARTICIPANTS = 10
SEED = 1
# Tolerance, ours: the study is deterministic, so on one machine the figures are identical; a
# relative 1e-9 absorbs only last-bit differences between numpy/BLAS builds, far below any
# behaviour change (which moves metrics in the third digit or more).
REL_TOL = 1e-9
ABS_TOL = 1e-12


def _snapshot() -> dict[str, Any]:
    # Each run is deterministic for its seed and the pool returns runs in submission order, so the
    # number of worker processes does not change the result.
    results, runs = simulate_study(PARTICIPANTS, SEED)
    # The provenance is compared without what changes between checkouts and machines for the
    # same inputs (the commit, the time, the installed versions): the protocol's hash, the
    # operator model's and the controller configuration still have to match.
    stable = without_volatile(results["provenance"])
    stable.pop("dependencies")
    results = {**results, "provenance": stable}
    return {
        "participants": PARTICIPANTS,
        "seed": SEED,
        "total_ticks": sum(r.ticks for r in runs),
        "runs": [dataclasses.asdict(r) for r in runs],
        "results": results,
    }


def _normalise(value: Any) -> Any:
    """JSON round trip: tuples become lists, as in the pinned file."""
    return json.loads(json.dumps(value, allow_nan=True))


def _diff(expected: Any, actual: Any, path: str = "$") -> list[str]:
    """Every place where ``actual`` differs from ``expected`` (floats within the tolerance)."""
    if isinstance(expected, dict) and isinstance(actual, dict):
        out: list[str] = []
        for key in sorted(set(expected) | set(actual)):
            if key not in actual:
                out.append(f"{path}.{key}: missing")
            elif key not in expected:
                out.append(f"{path}.{key}: not in the pinned file")
            else:
                out += _diff(expected[key], actual[key], f"{path}.{key}")
        return out
    if isinstance(expected, list) and isinstance(actual, list):
        if len(expected) != len(actual):
            return [f"{path}: length {len(actual)} != pinned {len(expected)}"]
        out = []
        for i, (e, a) in enumerate(zip(expected, actual, strict=True)):
            out += _diff(e, a, f"{path}[{i}]")
        return out
    numbers = (isinstance(v, int | float) and not isinstance(v, bool) for v in (expected, actual))
    if all(numbers) and (isinstance(expected, float) or isinstance(actual, float)):
        if math.isnan(expected) and math.isnan(actual):
            return []
        if math.isclose(expected, actual, rel_tol=REL_TOL, abs_tol=ABS_TOL):
            return []
    elif expected == actual and type(expected) is type(actual):
        return []
    return [f"{path}: {actual!r} != pinned {expected!r}"]


@pytest.mark.timeout(900)
def test_the_seed_1_study_is_the_pinned_one() -> None:
    actual = _normalise(_snapshot())
    if os.environ.get("RISO_REGEN_GOLDEN"):
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(json.dumps(actual, indent=1, allow_nan=True) + "\n", encoding="utf-8")
        pytest.fail(f"regenerated {GOLDEN}; re-run without RISO_REGEN_GOLDEN to compare")
    expected = json.loads(GOLDEN.read_text(encoding="utf-8"))
    differences = _diff(expected, actual)
    assert not differences, (
        f"{len(differences)} differences from {GOLDEN.name} (first 20):\n"
        + "\n".join(differences[:20])
        + "\nIf the change is meant, regenerate: see this module's docstring."
    )


def test_the_comparison_catches_a_change() -> None:
    """The differ is not vacuous: a moved metric, a lost run and a changed tick count show."""
    pinned = {"runs": [{"ticks": 10, "success": 0.5}], "results": {"p": 0.25}}
    assert _diff(pinned, pinned) == []
    assert _diff(pinned, {"runs": [{"ticks": 11, "success": 0.5}], "results": {"p": 0.25}})
    assert _diff(pinned, {"runs": [{"ticks": 10, "success": 0.5 + 1e-6}], "results": {"p": 0.25}})
    assert _diff(pinned, {"runs": [], "results": {"p": 0.25}})
    assert _diff(pinned, {"runs": [{"ticks": 10, "success": 0.5}], "results": {}})
    assert _diff({"ok": True}, {"ok": 1})
