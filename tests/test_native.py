"""The compiled build of the per-tick modules (riso_control/_native.py).

It is what runs after `make install`, it gives the interpreted sources' results to the last bit,
and a build older than its sources never runs.
"""

from __future__ import annotations

import copy
import copyreg
import dataclasses
import importlib
import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import riso_control.controller
from riso_control import _native
from studies.protocol import load_protocol
from studies.runner import participant_skill, simulate_run

ROOT = Path(__file__).resolve().parents[1]
DIGESTS = {"a.x": "1" * 64, "a.y": "2" * 64}


def _decide(**overrides: object) -> _native.NativeStatus:
    kwargs: dict[str, object] = {
        "pure_requested": False,
        "extensions_present": {"a.x": True, "a.y": True},
        "recorded": dict(DIGESTS),
        "current": dict(DIGESTS),
    }
    kwargs.update(overrides)
    return _native.decide(**kwargs)  # type: ignore[arg-type]


def test_a_fresh_complete_build_runs() -> None:
    assert _decide() == _native.NativeStatus(True, "compiled from the current sources")


@pytest.mark.parametrize(
    ("overrides", "reason"),
    [
        ({"extensions_present": {"a.x": False, "a.y": False}}, "not built"),
        ({"pure_requested": True}, "RISO_PURE_PYTHON=1"),
        ({"extensions_present": {"a.x": True, "a.y": False}}, "no extension for a.y"),
        ({"recorded": None}, "recorded no source digests"),
        ({"current": {"a.x": "1" * 64, "a.y": "3" * 64}}, "stale build: a.y changed"),
        ({"recorded": {"a.x": "1" * 64}}, "stale build: a.y changed"),
        ({"orphans": ["a.z"]}, "extensions from an older build: a.z"),
        (
            {"extensions_present": {"a.x": False, "a.y": False}, "orphans": ["a.z"]},
            "extensions from an older build: a.z",
        ),
    ],
)
def test_anything_but_a_fresh_complete_build_runs_the_sources(
    overrides: dict[str, object], reason: str
) -> None:
    status = _decide(**overrides)
    assert not status.compiled
    assert reason in status.reason


def test_the_compiled_build_is_what_runs() -> None:
    # `make test` builds it first (make install); a stale or missing build fails here, not
    # silently slower in every benchmark.
    assert _native.STATUS.compiled, _native.STATUS.reason
    assert riso_control.controller.__file__.endswith(tuple(_native_suffixes()))


def _native_suffixes() -> list[str]:
    import importlib.machinery

    return importlib.machinery.EXTENSION_SUFFIXES


_RUN_SCRIPT = """
import dataclasses, json, sys
from riso_control import _native
from studies.protocol import load_protocol
from studies.runner import participant_skill, simulate_run
protocol = load_protocol("riso-2023")
skill = participant_skill(1, 0, protocol.population())
out = {"compiled": _native.STATUS.compiled}
for condition in ("shared", "human"):
    run = simulate_run(protocol, condition, skill, 7, max_sim_time_s=150.0)
    out[condition] = dataclasses.asdict(run)
json.dump(out, sys.stdout)
"""


def test_compiled_and_interpreted_runs_agree_to_the_last_bit() -> None:
    assert _native.STATUS.compiled, _native.STATUS.reason
    env = dict(os.environ, RISO_PURE_PYTHON="1")
    proc = subprocess.run(
        [sys.executable, "-c", _RUN_SCRIPT],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    interpreted = json.loads(proc.stdout)
    assert interpreted.pop("compiled") is False
    protocol = load_protocol("riso-2023")
    skill = participant_skill(1, 0, protocol.population())
    for condition in ("shared", "human"):
        compiled = simulate_run(protocol, condition, skill, 7, max_sim_time_s=150.0)
        assert compiled.ticks > 10_000  # long enough to reach and grasp objects
        assert compiled.trials, "the run should have ended some trials"
        # Through JSON both ways: floats as their shortest exact repr, NaN as NaN.
        assert json.loads(json.dumps(dataclasses.asdict(compiled))) == interpreted[condition]


def _copy_of_the_build(tmp_path: Path) -> Path:
    ignore = shutil.ignore_patterns("__pycache__")
    for package in _native.PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=ignore)
    return tmp_path


def _probe(tree: Path, code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-W", "always", "-c", code],
        env={k: v for k, v in os.environ.items() if k != "RISO_PURE_PYTHON"}
        | {"PYTHONPATH": str(tree)},
        cwd=tree,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )


def test_a_stale_build_runs_the_sources_and_says_so(tmp_path: Path) -> None:
    assert _native.STATUS.compiled, _native.STATUS.reason
    tree = _copy_of_the_build(tmp_path)
    edited = tree / "riso_control" / "trials.py"
    edited.write_text(edited.read_text(encoding="utf-8") + "\n# edited after the build\n")
    proc = _probe(
        tree,
        "import riso_control.controller as c, studies.participants as p\n"
        "from riso_control import _native as n\n"
        "print(c.__file__); print(p.__file__); print(n.STATUS.reason)\n",
    )
    controller_file, participants_file, reason = proc.stdout.strip().splitlines()
    # Every compiled module falls back, not only the edited one: they call one another in C.
    assert controller_file == str(tree / "riso_control" / "controller.py")
    assert participants_file == str(tree / "studies" / "participants.py")
    assert reason == "stale build: riso_control.trials changed since it was compiled"
    assert "RuntimeWarning" in proc.stderr and "make install" in proc.stderr


def test_an_extension_left_by_an_older_build_is_not_imported(tmp_path: Path) -> None:
    """A module dropped from NATIVE_MODULES keeps its extension until the next build."""
    assert _native.STATUS.compiled, _native.STATUS.reason
    tree = _copy_of_the_build(tmp_path)
    (built,) = [p for p in _native.extension_files() if p.name.startswith("trials.")]
    suffix = built.name.removeprefix("trials")
    shutil.copy(built, tree / "riso_control" / ("catalog" + suffix))
    proc = _probe(
        tree,
        "import riso_control.catalog as c\n"
        "from riso_control import _native as n\n"
        "print(c.__file__); print(n.STATUS.reason)\n",
    )
    catalog_file, reason = proc.stdout.strip().splitlines()
    assert catalog_file == str(tree / "riso_control" / "catalog.py")
    assert reason == "extensions from an older build: riso_control.catalog"


def _frozen_dataclasses(module_name: str) -> list[type]:
    module = importlib.import_module(module_name)
    return [
        obj
        for obj in vars(module).values()
        if isinstance(obj, type)
        and obj.__module__ == module_name
        and dataclasses.is_dataclass(obj)
        and obj.__dataclass_params__.frozen  # type: ignore[attr-defined]
        and not obj.__name__.startswith("_")
    ]


@pytest.mark.parametrize("module_name", _native.NATIVE_MODULES)
def test_every_public_frozen_dataclass_of_a_compiled_module_pickles(module_name: str) -> None:
    """Compiled, a frozen dataclass unpickles only through its registered constructor."""
    classes = _frozen_dataclasses(module_name)
    unregistered = [c.__name__ for c in classes if c not in copyreg.dispatch_table]
    assert not unregistered, f"{module_name}: call _native.pickle_by_fields({unregistered})"
    for cls in classes:
        try:
            instance = cls()
        except TypeError:  # needs arguments: covered by the instances below
            continue
        assert pickle.loads(pickle.dumps(instance)) == instance
        assert copy.deepcopy(instance) == instance


def test_a_tick_record_crosses_a_process_boundary_whole() -> None:
    protocol = load_protocol("riso-2023")
    skill = participant_skill(1, 0, protocol.population())
    ticks: list[object] = []
    simulate_run(protocol, "shared", skill, 7, max_sim_time_s=2.0, on_tick=ticks.append)
    last = ticks[-1]
    again = pickle.loads(pickle.dumps(last))
    assert repr(again) == repr(last)


def test_only_frozen_dataclasses_can_be_registered() -> None:
    with pytest.raises(TypeError, match="not a frozen dataclass"):
        _native.pickle_by_fields(dict)
