"""Exports run in a child process, so that formatting a study's samples never holds the
interpreter the control loop runs on.

An export is Python work from end to end (rounding, formatting, packing a million samples). In
the server's process it held the GIL for most of its run and the 100 Hz loop waited for it: a
probe exporting ``samples.csv`` in a loop during a live run on a loaded 2-core machine saw loop
periods of 190 to 353 ms, against the 250 ms after which the input watchdog stops the arm. Here
a child process reads the database on its own connection and writes the file's bytes to a pipe;
the server only copies them on to the client (reading a pipe releases the GIL), and the child
runs at a lower CPU priority (:data:`EXPORT_NICENESS`), so that where cores are short the
scheduler runs the loop first.

The child gets its database URL (password included) on its standard input, never on its
command line, which every user of the machine can read.

A failed export (the database lost mid-way, the child killed) ends the response without its
final chunk, so that the client sees an incomplete download, never a short file that looks
whole; the child's error goes to the server's log.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import traceback
from collections.abc import Iterator, Mapping
from typing import Literal

import sqlalchemy as sa

from server.db.export import ExportKind

log = logging.getLogger(__name__)

ExportFormat = Literal["csv", "json", "parquet"]

#: Added to the child's niceness: the scheduler prefers the server (the control loop) whenever
#: both want a core.
EXPORT_NICENESS = 10
#: Largest piece read from the child's pipe and handed on to the client.
CHUNK_BYTES = 64 * 1024
#: Lines of the child's error kept for the server's log.
_ERROR_TAIL_LINES = 20


class ExportFailed(RuntimeError):
    """The export's child process ended without writing the whole file."""


def export_in_child(
    engine: sa.Engine, *, study_id: int, kind: ExportKind, fmt: ExportFormat
) -> Iterator[bytes]:
    """The bytes of a study's export (``server.db.export``'s ``export_<fmt>``), made by a child
    process on its own connection to ``engine``'s database.

    The database is asked which schema ``engine`` uses before anything starts (so an
    unreachable database fails here, as any other request); the child is started at the first
    ``next()`` and killed when the iterator is closed early (the client went away).

    Raises:
        ExportFailed: from the iterator, when the child exits with an error; the bytes already
            yielded are then a truncated file.
    """
    request = {
        "url": engine.url.render_as_string(hide_password=False),
        "schema": _schema_in_use(engine),
        "study_id": int(study_id),
        "kind": kind,
        "fmt": fmt,
    }
    return _stream_from_child(request)


def _schema_in_use(engine: sa.Engine) -> str | None:
    """PostgreSQL: the schema the engine's connections find their tables in (its search_path's
    first, which a lab's URL or a test's throwaway schema may set); the child connects with it
    first on its own search_path. None for SQLite."""
    if engine.dialect.name != "postgresql":
        return None
    with engine.connect() as connection:
        schema: str | None = connection.execute(sa.text("SELECT current_schema()")).scalar()
    return schema


def _stream_from_child(request: Mapping[str, object]) -> Iterator[bytes]:
    with tempfile.TemporaryFile() as errors:
        child = subprocess.Popen(
            [sys.executable, "-m", "server.db.export_process"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=errors,
            # Unbuffered: each read below is one read(2) of what the child has written so far.
            bufsize=0,
            close_fds=True,
        )
        assert child.stdin is not None and child.stdout is not None
        finished = False
        try:
            child.stdin.write(json.dumps(request).encode("utf-8"))
            child.stdin.close()
            while chunk := child.stdout.read(CHUNK_BYTES):
                yield chunk
            returncode = child.wait()
            finished = True
        finally:
            if not finished and child.poll() is None:
                # Closed early (the client went away, or the server is stopping).
                child.kill()
                child.wait()
            child.stdout.close()
        if returncode != 0:
            errors.seek(0)
            tail = errors.read().decode("utf-8", "replace").strip().splitlines()
            detail = "\n".join(tail[-_ERROR_TAIL_LINES:]) or "(no message)"
            log.error(
                "export of study %s %s.%s failed (child exit %s):\n%s",
                request["study_id"], request["kind"], request["fmt"], returncode, detail,
            )  # fmt: skip
            raise ExportFailed(
                f"the export's process exited with {returncode} before the file was complete"
            )


def _child_main() -> int:
    """The child: one request (JSON) on stdin, the export's bytes on stdout, 0 when complete."""
    os.nice(EXPORT_NICENESS)
    # Imported here: the parent needs none of it to start a child.
    from server.db.engine import make_engine
    from server.db.export import export_csv, export_json, export_parquet

    request = json.loads(sys.stdin.buffer.read())
    writer = {"csv": export_csv, "json": export_json, "parquet": export_parquet}[request["fmt"]]
    engine = make_engine(request["url"], schema=request["schema"])
    out = sys.stdout.buffer
    try:
        for chunk in writer(engine, study_id=int(request["study_id"]), kind=request["kind"]):
            out.write(chunk)
        out.flush()
    except BrokenPipeError:
        # The server closed the pipe (its client went away): nobody is left to write to.
        return 1
    except Exception:
        traceback.print_exc(file=sys.stderr)
        return 1
    finally:
        engine.dispose()
    return 0


if __name__ == "__main__":
    sys.exit(_child_main())
