"""The compiled build of the per-tick rooms, and the guard that never lets a stale one run.

A simulated study steps the controller, the simulator and the simulated operator about 25 million
times for a 20-replication power study; in CPython most of a tick is the interpreter's own work
(attribute lookups, calls, boxing floats), not arithmetic. `make install` therefore compiles
:data:`NATIVE_MODULES` with mypyc (``scripts/build_native.py``) into C extensions beside their
sources. The sources stay the truth: the extensions are built from them unchanged, give the same
results to the last bit (``tests/test_native.py`` runs a study both ways and compares), and can be
switched off with ``RISO_PURE_PYTHON=1`` (for a debugger, a profiler or coverage).

Python imports an extension before a ``.py`` of the same name, so an extension built from an older
source would silently run old code. The build records each source's SHA-256 in
``_native_build.json``; when riso_control is imported and any recorded source differs from the
file on disk, every compiled module is loaded from its source instead, with a warning. All or
none: the compiled modules call one another directly in C, so a mix would still run the stale
code.
"""

from __future__ import annotations

import copyreg
import dataclasses
import hashlib
import importlib.machinery
import importlib.util
import json
import os
import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
# The modules that run once or more per simulated tick and hold no numba kernel (numba compiles
# Python bytecode, which a compiled module no longer has).
NATIVE_MODULES: tuple[str, ...] = (
    "riso_control._floats",
    "riso_control.controller",
    "riso_control.input_mapping",
    "riso_control.physics",
    "riso_control.records",
    "riso_control.safety",
    "riso_control.sim.world",
    "riso_control.station",
    "riso_control.trials",
    "studies.participants",
)
# mypyc's name for the shared library of one compilation group: riso_control/_native_lib__mypyc.
GROUP_NAME = "riso_control._native_lib"
MANIFEST = ROOT / "riso_control" / "_native_build.json"
PACKAGES = ("riso_control", "studies")
PURE_ENV = "RISO_PURE_PYTHON"


def source_path(module: str) -> Path:
    return ROOT.joinpath(*module.split(".")).with_suffix(".py")


def extension_files() -> list[Path]:
    """Every extension module in the packages mypyc builds into, but the group's shared library."""
    suffixes = tuple(importlib.machinery.EXTENSION_SUFFIXES)
    found = {
        path
        for package in PACKAGES
        for path in (ROOT / package).rglob("*.so")
        if path.name.endswith(suffixes) and module_name(path) != GROUP_NAME + "__mypyc"
    }
    return sorted(found)


def module_name(extension: Path) -> str:
    relative = extension.relative_to(ROOT)
    return ".".join((*relative.parent.parts, relative.name.split(".", 1)[0]))


def source_digests(modules: Sequence[str] = NATIVE_MODULES) -> dict[str, str]:
    return {m: hashlib.sha256(source_path(m).read_bytes()).hexdigest() for m in modules}


@dataclass(frozen=True)
class NativeStatus:
    compiled: bool
    reason: str


def decide(
    *,
    pure_requested: bool,
    extensions_present: Mapping[str, bool],
    recorded: Mapping[str, str] | None,
    current: Mapping[str, str],
    orphans: Sequence[str] = (),
) -> NativeStatus:
    """Whether the compiled modules may run: pure, so that each case can be tested on its own.

    ``orphans`` are extensions of modules no longer in :data:`NATIVE_MODULES`, left by an older
    build: Python would import them before their sources.
    """
    if not any(extensions_present.values()) and not orphans:
        return NativeStatus(False, "not built (make install builds it)")
    if pure_requested:
        return NativeStatus(False, f"{PURE_ENV}=1")
    if orphans:
        return NativeStatus(False, f"extensions from an older build: {', '.join(orphans)}")
    missing = sorted(m for m, present in extensions_present.items() if not present)
    if missing:
        return NativeStatus(False, f"incomplete build: no extension for {', '.join(missing)}")
    if recorded is None:
        return NativeStatus(False, "the build recorded no source digests")
    stale = sorted(m for m in current if recorded.get(m) != current[m])
    if stale:
        return NativeStatus(False, f"stale build: {', '.join(stale)} changed since it was compiled")
    return NativeStatus(True, "compiled from the current sources")


def pickle_by_fields(*classes: type) -> None:
    """Pickle (and copy) these frozen dataclasses by calling their constructor with their fields.

    A compiled class has no ``__dict__``, and mypyc's own unpickling sets each field through
    ``__setattr__``, which a frozen dataclass refuses; the viewer's frames, a process pool's
    jobs and ``copy.deepcopy`` all need it. Registered in both builds, so that both pickle alike.
    """
    for cls in classes:
        if not (dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen):  # type: ignore[attr-defined]
            raise TypeError(f"{cls.__name__} is not a frozen dataclass")
        copyreg.pickle(cls, _reduce_fields)


def _reduce_fields(obj: Any) -> tuple[Any, tuple[type, dict[str, Any]]]:
    names = [f.name for f in dataclasses.fields(obj) if f.init]
    return _construct, (type(obj), {name: getattr(obj, name) for name in names})


def _construct(cls: type, fields: dict[str, Any]) -> Any:
    return cls(**fields)


def _recorded_digests() -> dict[str, str] | None:
    try:
        data = json.loads(MANIFEST.read_text(encoding="utf-8"))
        digests = data["sources"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return digests if isinstance(digests, dict) else None


class _SourceFirst:
    """A meta-path finder that loads the listed modules from their ``.py``, skipping extensions."""

    def __init__(self, modules: Sequence[str]) -> None:
        self.modules = frozenset(modules)

    def find_spec(
        self, name: str, path: object = None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if name not in self.modules:
            return None
        return importlib.util.spec_from_file_location(name, source_path(name))


def _activate() -> NativeStatus:
    extensions = {module_name(p) for p in extension_files()}
    present = {m: m in extensions for m in NATIVE_MODULES}
    built = any(present.values())
    orphans = sorted(extensions - set(NATIVE_MODULES))
    status = decide(
        pure_requested=os.environ.get(PURE_ENV, "") not in ("", "0"),
        extensions_present=present,
        recorded=_recorded_digests() if built else None,
        current=source_digests() if built else {},
        orphans=orphans,
    )
    if not status.compiled and (built or orphans):
        routed = (*NATIVE_MODULES, *orphans)
        already = [m for m in routed if m in sys.modules]
        if already:  # imported before this guard ran: cannot be undone, so say so loudly
            raise ImportError(f"compiled modules imported before riso_control: {already}")
        sys.meta_path.insert(0, _SourceFirst(routed))
        if not status.reason.startswith(PURE_ENV):
            warnings.warn(
                f"riso_control runs its interpreted sources ({status.reason}); "
                "`make install` rebuilds the compiled modules",
                RuntimeWarning,
                stacklevel=2,
            )
    return status


STATUS = _activate()
