"""How many inputs the fuzz tests tried, per surface: written to ``artifacts/fuzz_counts.json``.

Each fuzz module records its own section (``rest``, ``rest_negative``, ``ws``...) and leaves the
others as they were, so the file always holds the latest figures of every surface, and prints a
one-line summary per section in the test output.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
COUNTS_PATH = REPO_ROOT / "artifacts" / "fuzz_counts.json"


def record_counts(
    config: pytest.Config, section: str, counts: Mapping[str, Mapping[str, int]]
) -> None:
    """Stores ``counts`` (label -> {"tried": n, ...}) under ``section`` and prints the totals.

    Args:
        config: The pytest config (its terminal reporter prints the summary).
        section: The surface fuzzed, e.g. ``"rest"``.
        counts: Per operation or frame kind, how many inputs were tried and how they ended.
    """
    COUNTS_PATH.parent.mkdir(parents=True, exist_ok=True)
    try:
        existing = json.loads(COUNTS_PATH.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        existing = {}
    if not isinstance(existing, dict):
        existing = {}
    total = sum(int(c.get("tried", 0)) for c in counts.values())
    existing[section] = {"total": total, "per_input": {k: dict(v) for k, v in counts.items()}}
    COUNTS_PATH.write_text(json.dumps(existing, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    capture = config.pluginmanager.get_plugin("capturemanager")
    if reporter is None:
        return
    line = (
        f"fuzz counts [{section}]: {total} inputs tried over {len(counts)} kinds "
        f"(details in {COUNTS_PATH.relative_to(REPO_ROOT)})"
    )
    # Printed past pytest's output capture, so that the counts show in every run's output.
    if capture is not None:
        with capture.global_and_fixture_disabled():
            reporter.write_line(line)
    else:
        reporter.write_line(line)
