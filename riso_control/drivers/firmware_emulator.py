"""An emulator of the lab's pad-pressure Arduino firmware on a pseudo-terminal.

The firmware reads ASCII frames ``<V>`` at 115200 baud, V a decimal number of volts in 0–10, writes
V to the DAC that drives the regulator's analog input, and answers nothing. This emulator does the
same on the master side of a pseudo-terminal: the driver opens the slave side exactly as it would
open ``/dev/ttyACM0``. A stable path (``link_path``) is kept as a symlink to the current slave, as
udev's ``/dev/serial/by-id/...`` links are, so that the device can ``vanish()`` (the board is
unplugged: the terminal is torn down and the link removed) and ``reappear()`` on a new terminal
behind the same path.

Run by hand with ``python -m riso_control.drivers.firmware_emulator --link /tmp/riso-pad``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import select
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Self

log = logging.getLogger(__name__)

#: The firmware's input buffer: a frame longer than this is garbage (a lost ``>``).
MAX_FRAME_CHARS = 16
VOLTS_MIN = 0.0
VOLTS_MAX = 10.0


@dataclass(frozen=True)
class Frame:
    """One accepted frame: the volts it set and when it arrived (``time.monotonic`` seconds)."""

    volts: float
    t_s: float


class FrameParser:
    """The firmware's byte-at-a-time parser: frames ``<V>`` set the DAC, everything else is dropped.

    A ``<`` always starts a new frame (so a frame cut short by noise does not swallow the next),
    bytes outside a frame are ignored, and a frame whose body is not a number in 0–10 is dropped
    whole rather than clamped, as the firmware does.
    """

    def __init__(self) -> None:
        self._buf: bytearray | None = None
        self.rejected = 0

    def feed(self, data: bytes) -> list[float]:
        """Parse some bytes; returns the volts of each frame they completed, in order."""
        out: list[float] = []
        for byte in data:
            if byte == ord("<"):
                if self._buf is not None:
                    self.rejected += 1
                self._buf = bytearray()
            elif self._buf is None:
                continue
            elif byte == ord(">"):
                volts = self._parse(bytes(self._buf))
                self._buf = None
                if volts is None:
                    self.rejected += 1
                else:
                    out.append(volts)
            else:
                self._buf.append(byte)
                if len(self._buf) > MAX_FRAME_CHARS:
                    self._buf = None
                    self.rejected += 1
        return out

    @staticmethod
    def _parse(body: bytes) -> float | None:
        try:
            text = body.decode("ascii")
            volts = float(text)
        except (UnicodeDecodeError, ValueError):
            return None
        # float() accepts "nan", "inf" and "1e1"; the firmware's parser takes digits and a dot.
        if not text or any(c not in "0123456789.+-" for c in text.strip()):
            return None
        if not (math.isfinite(volts) and VOLTS_MIN <= volts <= VOLTS_MAX):
            return None
        return volts


class FirmwareEmulator:
    """The pressure firmware on a pseudo-terminal, served by a background thread.

    Args:
        link_path: where to keep a symlink to the current slave terminal (the stable port path the
            driver is configured with). Without it, use ``port`` (which changes on reappear).
    """

    def __init__(self, link_path: Path | None = None) -> None:
        self.link_path = link_path
        self._lock = threading.Condition()
        self._frames: list[Frame] = []
        self._parser = FrameParser()
        self._master_fd = -1
        self._slave_fd = -1
        self._port = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.bytes_received = 0

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Plug the board in: create the terminal (and the link) and start serving it."""
        if self._thread is not None:
            return
        master, slave = os.openpty()
        # Raw mode before anyone opens it, so the line discipline neither echoes nor edits bytes.
        tty.setraw(slave)
        self._master_fd, self._slave_fd = master, slave
        self._port = os.ttyname(slave)
        if self.link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link_path.unlink()
            self.link_path.symlink_to(self._port)
        self._parser = FrameParser()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="firmware-emulator", daemon=True)
        self._thread.start()
        log.info("firmware emulator up on %s", self.port)

    def vanish(self) -> None:
        """Unplug the board: stop serving, close the terminal, remove the link."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._thread = None
        # Closing the master hangs the terminal up: the driver's next write fails with EIO.
        for fd in (self._master_fd, self._slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master_fd = self._slave_fd = -1
        if self.link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link_path.unlink()
        log.info("firmware emulator vanished")

    def reappear(self) -> None:
        """Plug the board back in (on a new terminal, behind the same link)."""
        self.start()

    def close(self) -> None:
        self.vanish()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- what it saw ---------------------------------------------------------------------------
    @property
    def port(self) -> str:
        """The path to open: the link when there is one, else the slave terminal."""
        return str(self.link_path) if self.link_path is not None else self._port

    @property
    def frames(self) -> list[Frame]:
        with self._lock:
            return list(self._frames)

    @property
    def last_volts(self) -> float | None:
        """The DAC's value: the volts of the last accepted frame (None before any)."""
        with self._lock:
            return self._frames[-1].volts if self._frames else None

    @property
    def rejected_frames(self) -> int:
        with self._lock:
            return self._parser.rejected

    def wait_for_frames(self, count: int, timeout_s: float = 2.0) -> bool:
        """Block until at least ``count`` frames were accepted in total; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while len(self._frames) < count:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return False
                self._lock.wait(left)
            return True

    # --- the serving thread --------------------------------------------------------------------
    def _serve(self) -> None:
        master = self._master_fd
        while not self._stop.is_set():
            ready, _, _ = select.select([master], [], [], 0.02)
            if not ready:
                continue
            try:
                data = os.read(master, 4096)
            except OSError:
                # Nobody holds the slave open for a moment (the driver reconnecting): wait.
                time.sleep(0.01)
                continue
            if not data:
                continue
            now = time.monotonic()
            with self._lock:
                self.bytes_received += len(data)
                for volts in self._parser.feed(data):
                    self._frames.append(Frame(volts, now))
                self._lock.notify_all()


def main() -> None:
    """Serve the emulator until interrupted, logging each frame (for trying the driver by hand)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--link", type=Path, default=Path("/tmp/riso-pad"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    with FirmwareEmulator(args.link) as emu:
        log.info("open %s at 115200 baud", emu.port)
        seen = 0
        try:
            while True:
                if emu.wait_for_frames(seen + 1, timeout_s=1.0):
                    frames = emu.frames
                    for f in frames[seen:]:
                        log.info("DAC ← %.3f V", f.volts)
                    seen = len(frames)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
