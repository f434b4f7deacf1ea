"""Compile the per-tick modules (riso_control._native.NATIVE_MODULES) with mypyc, in place.

Run by `make install` (and the Docker build). It does nothing when the extensions were built from
the sources on disk; otherwise it compiles them (about 35 s on 2 cores) and records each
source's SHA-256 in riso_control/_native_build.json, which the import guard checks.

Usage: python scripts/build_native.py [--force] [--strict]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
# The guard must not warn about (or route around) the build it is about to replace.
os.environ["RISO_PURE_PYTHON"] = "1"

from riso_control import _native  # noqa: E402


def up_to_date() -> bool:
    built = {_native.module_name(p) for p in _native.extension_files()}
    if built != set(_native.NATIVE_MODULES):
        return False
    try:
        recorded = json.loads(_native.MANIFEST.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return recorded == manifest()


def manifest() -> dict[str, object]:
    import mypy.version

    return {
        "mypyc": mypy.version.__version__,
        "python": sys.version.split()[0],
        "sources": _native.source_digests(),
    }


def build() -> None:
    # setuptools' Distribution is driven directly: setup() would parse pyproject.toml, which is
    # the package's metadata, not this build's.
    from mypyc.build import mypycify
    from setuptools import Distribution

    os.chdir(ROOT)
    _native.MANIFEST.unlink(missing_ok=True)  # a half-finished build must read as stale
    # Every extension of an older build goes, also of a module no longer compiled: Python would
    # import it before its source.
    for old in _native.extension_files():
        old.unlink()
    paths = [str(_native.source_path(m).relative_to(ROOT)) for m in _native.NATIVE_MODULES]
    extensions = mypycify(
        paths,
        opt_level="3",
        multi_file=True,  # several C files, so that both cores compile
        group_name=_native.GROUP_NAME,
    )
    # mypyc writes a dotted group's headers under build/<package>/ but includes them bare.
    group_dir = str(Path("build", *_native.GROUP_NAME.split(".")[:-1]))
    for extension in extensions:
        extension.include_dirs.append(group_dir)
    dist = Distribution({"name": "riso-native", "ext_modules": extensions})
    cmd = dist.get_command_obj("build_ext")
    cmd.inplace = True
    cmd.build_temp = "build/native-obj"
    cmd.parallel = os.cpu_count() or 1
    dist.run_command("build_ext")
    _native.MANIFEST.write_text(json.dumps(manifest(), indent=2) + "\n", encoding="utf-8")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--force", action="store_true", help="rebuild even when up to date")
    parser.add_argument(
        "--strict", action="store_true", help="fail when the build fails (default: warn)"
    )
    args = parser.parse_args()
    if not args.force and up_to_date():
        print("compiled modules are up to date")
        return 0
    try:
        build()
    except Exception as exc:  # no C compiler, a source mypyc refuses, ...
        # A machine that cannot compile still runs everything, only slower: the import guard
        # finds no complete, current build and loads the sources (and tests/test_native.py
        # fails, so that CI does not measure the slow build unawares).
        print(
            f"build_native: the compiled modules could not be built ({type(exc).__name__}: "
            f"{exc}); the interpreted sources will run, slower",
            file=sys.stderr,
        )
        return 1 if args.strict else 0
    print(f"compiled {len(_native.NATIVE_MODULES)} modules with mypyc")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
