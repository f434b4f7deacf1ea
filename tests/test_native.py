"""The compiled build of the per-tick modules (riso_control/_native.py).

It is what runs after `make install`, it gives the interpreted sources' results to the last bit,
and a build older than its sources never runs.
"""

from __future__ import annotations

import ast
import copy
import copyreg
import dataclasses
import importlib
import inspect
import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import riso_control.controller
from riso_control import _native
from riso_control.records import RobotState
from riso_control.station import StationTick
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


#: The records made once or more per tick: each has a hand-written ``__init__`` (mypyc leaves the
#: one dataclasses generates interpreted, at about 25x the cost).
_PER_TICK = {
    "RobotState",
    "RobotCommand",
    "GamepadSnapshot",
    "OperatorCommand",
    "TickRecord",
    "StationTick",
}


def _explicit_init_dataclasses() -> list[type]:
    return [
        cls
        for module_name in _native.NATIVE_MODULES
        for cls in _frozen_dataclasses(module_name)
        if not cls.__dataclass_params__.init  # type: ignore[attr-defined]
    ]


def test_the_per_tick_records_have_their_own_init() -> None:
    assert {cls.__name__ for cls in _explicit_init_dataclasses()} == _PER_TICK


def _init_parameters(cls: type) -> list[tuple[str, object]]:
    """The names and default values of ``cls.__init__``'s parameters after ``self``, read from
    the source (a compiled class reports no signature); no default is ``inspect.Parameter.empty``.
    """
    module = sys.modules[cls.__module__]
    tree = ast.parse(_native.source_path(cls.__module__).read_text(encoding="utf-8"))
    (node,) = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls.__name__]
    (init,) = [n for n in node.body if isinstance(n, ast.FunctionDef) and n.name == "__init__"]
    args = init.args.args[1:]
    defaults: list[object] = [inspect.Parameter.empty] * (len(args) - len(init.args.defaults))
    defaults += [eval(ast.unparse(d), vars(module)) for d in init.args.defaults]
    return [(a.arg, d) for a, d in zip(args, defaults, strict=True)]


@pytest.mark.parametrize("cls", _explicit_init_dataclasses(), ids=lambda c: c.__name__)
def test_an_explicit_init_takes_exactly_the_fields_with_their_defaults(cls: type) -> None:
    params = _init_parameters(cls)
    declared = dataclasses.fields(cls)
    assert [name for name, _ in params] == [f.name for f in declared]
    for (_, default), f in zip(params, declared, strict=True):
        if f.default is not dataclasses.MISSING:
            assert default == f.default, f.name
        elif f.default_factory is not dataclasses.MISSING:
            # None stands for "make a fresh default" (a list, an array) in the signature.
            assert default is None, f.name
        else:
            assert default is inspect.Parameter.empty, f.name


def test_an_explicit_init_stores_each_argument_in_its_own_field() -> None:
    """Rebuilt from its own fields, every per-tick record holds the very same objects."""
    protocol = load_protocol("riso-2023")
    skill = participant_skill(1, 0, protocol.population())
    ticks: list[StationTick] = []
    simulate_run(protocol, "shared", skill, 7, max_sim_time_s=1.0, on_tick=ticks.append)
    tick = ticks[-1]
    state = RobotState(
        0.5, np.zeros(7), np.ones(7), 0.04, 20.0, -3.0, np.arange(6.0), True, np.eye(4), None
    )
    records: list[Any] = [tick, tick.record, tick.command, tick.operator, tick.snapshot, state]
    assert {type(r).__name__ for r in records} == _PER_TICK
    for record in records:
        again = dataclasses.replace(record)
        for f in dataclasses.fields(record):
            before, after = getattr(record, f.name), getattr(again, f.name)
            # Compiled, a float or bool field is stored unboxed: equal, not the same object.
            scalar = isinstance(before, float | int | str)
            same = after == before and type(after) is type(before) if scalar else after is before
            assert same, (type(record), f.name)
    # A default made per instance is fresh, never shared between instances.
    a = RobotState(0.0, np.zeros(7), np.zeros(7), 0.0, 0.0, 0.0)
    b = RobotState(0.0, np.zeros(7), np.zeros(7), 0.0, 0.0, 0.0)
    assert a.wrench_ext is not b.wrench_ext and not a.wrench_ext.any()
    assert (
        tick.events
        is not StationTick(tick.record, tick.command, tick.operator, tick.snapshot).events
    )
