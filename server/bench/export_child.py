"""The export benchmark's child process (``riso bench --only export``, ``server/bench/db.py``).

Its own module so that the child imports what the export runs on and nothing more: the
benchmark's parent module imports the control core (to make sample rows), and with it numba's
compiler, which would count in the child's peak memory though the export never touches it.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import time
from pathlib import Path

from server.db.engine import make_engine
from server.db.export import export_csv


def _peak_rss_kib() -> int:
    """Peak resident set of this process since its exec, in KiB.

    Linux's ``VmHWM`` rather than ``ru_maxrss``: ``ru_maxrss`` survives ``execve``, so a child
    forked from a large parent would report the parent's size.
    """
    with contextlib.suppress(OSError):
        for line in Path("/proc/self/status").read_text(encoding="ascii").splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def main(url: str, schema: str, study_id: str, result_path: str) -> None:
    """Child process entry: exports the study's samples as CSV to /dev/null.

    Writes ``{"elapsed_s", "peak_kib", "n_bytes"}`` as JSON to ``result_path``.
    """
    engine = make_engine(url, schema=schema or None)
    try:
        start_s = time.perf_counter()
        n_bytes = 0
        with open(os.devnull, "wb") as sink:
            for chunk in export_csv(engine, study_id=int(study_id), kind="samples"):
                sink.write(chunk)
                n_bytes += len(chunk)
        elapsed_s = time.perf_counter() - start_s
    finally:
        engine.dispose()
    peak_kib = _peak_rss_kib()
    result = {"elapsed_s": elapsed_s, "peak_kib": peak_kib, "n_bytes": n_bytes}
    Path(result_path).write_text(json.dumps(result), encoding="utf-8")
