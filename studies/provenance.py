"""What produced a study: code version, protocol file, operator model, controller, dependencies.

Every results JSON carries a ``provenance`` object (CONTRACTS.md §5) so that a figure in a paper
can be traced back to the code and the files that made it. Shape::

    {
      "code": {"git_commit": "<40 hex>" | None, "git_dirty": bool | None,
               "package_version": "0.1.0", "compiled": bool},
      "protocol": {"name": "riso-2023", "source": "<path or package resource>",
                   "sha256": "<64 hex>"},
      "operator_model": {"path": "<path>", "sha256": "<64 hex>"} | None,
      "controller": {"<condition>": {<ControllerConfig as a dict>}, ...},
      "dependencies": {"python": "3.11.9", "numpy": "2.1.0", ...},
      "recorded_at": "<ISO 8601 UTC>"
    }

``git_commit``, ``git_dirty`` and ``recorded_at`` change from one checkout or moment to the next,
and ``compiled`` (whether the per-tick modules ran as their mypyc build, riso_control/_native.py)
from one build to the next without changing a result (:data:`VOLATILE_FIELDS`); everything else is
fixed by the files and the installed packages.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import logging
import platform
import subprocess
import tomllib
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from riso_control import _native
from studies.protocol import Protocol, protocol_source

log = logging.getLogger(__name__)

__all__ = [
    "DEPENDENCIES",
    "VOLATILE_FIELDS",
    "code_version",
    "dependency_versions",
    "file_sha256",
    "jsonable",
    "operator_model_path",
    "study_provenance",
    "without_volatile",
]

#: Distributions whose versions can change a result (numerics, the database layer, the server).
DEPENDENCIES: tuple[str, ...] = (
    "numpy",
    "scipy",
    # numba and the LLVM it compiles with build the per-tick kernels (riso_control/_jit.py).
    "numba",
    "llvmlite",
    "sqlalchemy",
    "alembic",
    "fastapi",
    "pydantic",
    "psycopg",
    "matplotlib",
)

#: (section, key) pairs that differ between checkouts or moments for the same inputs.
VOLATILE_FIELDS: tuple[tuple[str, str | None], ...] = (
    ("code", "git_commit"),
    ("code", "git_dirty"),
    ("code", "compiled"),
    ("recorded_at", None),
)

_REPO_ROOT = Path(__file__).resolve().parents[1]
_PACKAGE = "riso"


def file_sha256(path: Path | None) -> str | None:
    """Hex SHA-256 of a file's bytes, or ``None`` when there is no path or no such file."""
    if path is None:
        return None
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        log.warning("cannot hash %s: %s", path, exc)
        return None


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(_REPO_ROOT), *args],
            capture_output=True,
            text=True,
            timeout=10.0,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def code_version() -> dict[str, Any]:
    """The git commit of the checkout this code runs from, or ``None`` outside a git checkout.

    ``git_dirty`` is true when tracked files differ from the commit (untracked files are
    ignored: result files and figures live in the tree). The package version is always given.
    ``compiled`` says whether the per-tick modules ran compiled (riso_control/_native.py).
    """
    commit = _git("rev-parse", "HEAD")
    dirty: bool | None = None
    if commit is not None:
        status = _git("status", "--porcelain", "--untracked-files=no")
        dirty = None if status is None else bool(status.strip())
    try:
        version: str | None = metadata.version(_PACKAGE)
    except metadata.PackageNotFoundError:
        version = None
    return {
        "git_commit": commit.strip() if commit else None,
        "git_dirty": dirty,
        "package_version": version,
        "compiled": _native.STATUS.compiled,
    }


def dependency_versions(names: Iterable[str] = DEPENDENCIES) -> dict[str, str | None]:
    """Python's and each installed distribution's version (``None`` when it is not installed)."""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def jsonable(value: Any) -> Any:
    """A plain-JSON copy of a configuration value (dataclasses, tuples, numpy, enums)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, enum.Enum):
        return jsonable(value.value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)


def _display_path(path: Path) -> str:
    # Relative to the checkout when inside it, so that two checkouts of one commit agree.
    try:
        return str(path.resolve().relative_to(_REPO_ROOT))
    except ValueError:
        return str(path)


def operator_model_path(
    protocol: Protocol, source: Path | None, text: str | None = None
) -> Path | None:
    """The operator-model parameter file the protocol names, resolved next to the protocol.

    The protocol names it in a top-level ``operator_model`` field (a path relative to the
    protocol file); a protocol without one uses the operator model's built-in defaults and gets
    ``None``. The field is read from the parsed protocol, or else from its TOML ``text``.
    """
    name = protocol.as_dict().get("operator_model")
    if not name and text is not None:
        name = tomllib.loads(text).get("operator_model")
    if not name:
        return None
    path = Path(str(name))
    if not path.is_absolute() and source is not None:
        path = source.parent / path
    return path


def study_provenance(
    protocol: Protocol,
    conditions: Iterable[str],
    *,
    protocol_ref: str | Path | None = None,
) -> dict[str, Any]:
    """The provenance object of a study of ``protocol`` comparing ``conditions``.

    Args:
        protocol: The loaded protocol.
        conditions: The controller conditions the study runs (e.g. ``("human", "shared")``);
            each one's :class:`~riso_control.controller.ControllerConfig` is recorded.
        protocol_ref: What the protocol was loaded from (a shipped name or a path); defaults to
            ``protocol.name``.

    Returns:
        A JSON-ready dict of the shape in this module's docstring.
    """
    source_path, text = protocol_source(protocol_ref if protocol_ref is not None else protocol.name)
    model_path = operator_model_path(protocol, source_path, text)
    return {
        "code": code_version(),
        "protocol": {
            "name": protocol.name,
            "source": None if source_path is None else _display_path(source_path),
            "sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
        },
        "operator_model": (
            None
            if model_path is None
            else {"path": _display_path(model_path), "sha256": file_sha256(model_path)}
        ),
        "controller": {
            c: jsonable(protocol.controller_config(c)) for c in dict.fromkeys(conditions)
        },
        "dependencies": dependency_versions(),
        "recorded_at": datetime.now(UTC).isoformat(),
    }


def without_volatile(provenance: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of a provenance object without :data:`VOLATILE_FIELDS` (to compare two of them)."""
    out: dict[str, Any] = {
        k: (dict(v) if isinstance(v, Mapping) else v) for k, v in provenance.items()
    }
    for section, key in VOLATILE_FIELDS:
        if key is None:
            out.pop(section, None)
        elif isinstance(out.get(section), dict):
            out[section].pop(key, None)
    return out
