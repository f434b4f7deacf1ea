"""The sample writer's account of lost ticks, kept in a file so that a crash does not take it.

Ticks the writer could keep nowhere (dropped while its queue was full, or given up when the
spool failed too) are known only to the process that lost them. The finish of a run and the
graceful stop put them on record as ``lost`` gaps; a crash (kill -9, a power cut) before either
used to take the account with it, and the run then finished as complete with ticks missing.
The writer now keeps the ranges in ``<data dir>/lost-ticks-<database>.json`` too, rewritten
whole (a temporary file, fsync, rename) whenever they change; the next start puts what the file
holds on record before it marks the crashed runs interrupted.

The file is in the data directory, which only this station's server uses (its lock), and it
names its database, as the spool's files do. It cannot help when the data disk itself is full
and the spool is on it too: then the file cannot be written either, and the account is again
only in memory (the log says so).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

log = logging.getLogger(__name__)

#: Lost ranges per run id: sorted, merged, inclusive (first tick, last tick).
LostRanges = dict[int, list[tuple[int, int]]]


class LostTicksFile:
    """One server's lost-tick ranges on disk.

    Args:
        path: The file (``data_dir / f"lost-ticks-{database_fingerprint(url)}.json"``).
    """

    def __init__(self, path: Path) -> None:
        self.path = path

    def save(self, lost: Mapping[int, Sequence[tuple[int, int]]]) -> None:
        """Replaces the file's content with ``lost`` (no file when it is empty), durably.

        Raises:
            OSError: the file cannot be written (a full or read-only disk); the old one stays.
        """
        runs = {str(run_id): [list(r) for r in ranges] for run_id, ranges in lost.items() if ranges}
        if not runs:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            return
        data = json.dumps({"runs": runs}, sort_keys=True).encode("utf-8")
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        except OSError:
            os.close(fd)
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        os.close(fd)
        os.replace(tmp, self.path)
        # The rename itself must survive a power cut.
        dir_fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)

    def load(self) -> LostRanges:
        """The ranges a previous server left; ``{}`` when there is no file.

        A file that cannot be read as ranges is moved aside (``.damaged-<time>``, kept for a
        person to look at) and logged, and counts as empty: a damaged file must not stop the
        server from starting.
        """
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return {}
        try:
            doc = json.loads(raw)
            lost: LostRanges = {}
            for run_id, ranges in doc["runs"].items():
                pairs = [(int(first), int(last)) for first, last in ranges]
                if any(first < 0 or last < first for first, last in pairs):
                    raise ValueError(f"run {run_id}: a range is not first ≤ last, both ≥ 0")
                lost[int(run_id)] = sorted(pairs)
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            aside = self.path.with_name(f"{self.path.name}.damaged-{time.time_ns()}")
            with contextlib.suppress(OSError):
                os.replace(self.path, aside)
            log.error(
                "the lost-ticks file %s cannot be read (%s); moved to %s, its ranges are not "
                "put on record",
                self.path,
                exc,
                aside,
            )
            return {}
        return lost
