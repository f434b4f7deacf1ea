"""The loop's state stream to the viewer's process: one shared-memory slot, never waited on.

The control loop publishes an immutable ``LoopView`` every tick (an atomic reference swap). A
feeder thread in the server's process samples it at the viewer's frame rate, pickles the few
fields the 3D view draws (:class:`ViewerFrame`) and copies them into a shared-memory slot
guarded by a sequence counter (a seqlock). The viewer's process reads the newest frame when it
draws. Nothing in this path can make the loop wait:

- the loop itself does nothing new (the feeder reads ``loop.view`` as every other reader does);
- the writer never waits for the reader: a frame the viewer did not read is overwritten (dropped);
- a dead or stalled viewer process leaves the slot as it is; the feeder goes on overwriting it.

The slot is a ``multiprocessing`` ``RawArray`` (anonymous shared memory handed to the spawned
child), so no resource tracker or named segment outlives the server.
"""

from __future__ import annotations

import logging
import pickle
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from riso_control.controller import TickRecord
from riso_control.records import ObjectView

log = logging.getLogger(__name__)

#: Header: sequence counter (odd while a write is under way) and payload length, both uint64.
_HEADER = struct.Struct("<QQ")
#: Slot size [bytes]. A 15-object frame pickles to about 4 KiB; 500 objects to about 60 KiB.
SLOT_BYTES = 1 << 20
#: How often the reader retries a torn read before giving up on this frame.
_READ_RETRIES = 8


@dataclass(frozen=True)
class ViewerFrame:
    """What the 3D view draws for one tick of the loop.

    Attributes:
        record: the tick's record (joint angles, actions, belief, gripper; base frame, SI).
        objects: every object as the loop reports it (held ones follow the gripper).
        run_id: the run on the loop, if any.
        run_status: ``idle``, ``ready``, ``running`` or ``finished``.
        pad_hover_m: where the loop's controller aims a pad above an object [m] (its
            configuration's ``pad_hover_m``), so that the view draws the target it aims at;
            ``None`` when the loop did not say.
    """

    record: TickRecord | None
    objects: tuple[ObjectView, ...]
    run_id: int | None
    run_status: str
    pad_hover_m: float | None = None


class FrameSlot:
    """One frame in shared memory: written by the server's process, read by the viewer's.

    Args:
        buffer: a ``multiprocessing`` ``RawArray('B', n)`` (pass the same object to the child).
    """

    def __init__(self, buffer: Any) -> None:
        self.buffer = buffer
        self._view = memoryview(buffer).cast("B")
        self._capacity = len(self._view) - _HEADER.size
        self._seq = 0
        self.dropped_too_large = 0

    @classmethod
    def create(cls, ctx: Any, size: int = SLOT_BYTES) -> FrameSlot:
        """A new slot in memory that ``ctx`` (a multiprocessing context) can share."""
        return cls(ctx.RawArray("B", size))

    def write(self, payload: bytes) -> bool:
        """Publish ``payload``; False (and nothing written) when it does not fit."""
        if len(payload) > self._capacity:
            self.dropped_too_large += 1
            return False
        view = self._view
        # Odd sequence: a reader that sees it (or sees it change) retries. Aligned 8-byte
        # stores are single instructions on the platforms we run on (x86-64, arm64).
        self._seq += 1
        _HEADER.pack_into(view, 0, self._seq, 0)
        view[_HEADER.size : _HEADER.size + len(payload)] = payload
        self._seq += 1
        _HEADER.pack_into(view, 0, self._seq, len(payload))
        return True

    def read(self, last_seq: int = -1) -> tuple[int, bytes | None]:
        """The newest payload and its sequence; ``None`` when nothing new since ``last_seq``."""
        view = self._view
        for _ in range(_READ_RETRIES):
            seq, length = _HEADER.unpack_from(view, 0)
            if seq == last_seq:
                return seq, None
            if seq % 2 == 1 or seq == 0:
                if seq == 0:
                    return seq, None
                time.sleep(0)
                continue
            data = bytes(view[_HEADER.size : _HEADER.size + length])
            seq2, _ = _HEADER.unpack_from(view, 0)
            if seq2 == seq:
                return seq, data
        return last_seq, None


def frame_from_view(view: Any) -> ViewerFrame:
    """A :class:`ViewerFrame` from a ``server.loop.control_loop.LoopView``."""
    tick = getattr(view, "tick", None)
    controller = getattr(view, "controller", None)
    return ViewerFrame(
        record=tick.record if tick is not None else None,
        objects=tuple(getattr(view, "objects", ())),
        run_id=getattr(view, "run_id", None),
        run_status=str(getattr(view, "run_status", "idle")),
        pad_hover_m=None if controller is None else float(controller.pad_hover_m),
    )


class FrameFeeder:
    """Copies the loop's latest view into a :class:`FrameSlot` at ``rate_hz`` on its own thread.

    Args:
        source: returns the loop's current ``LoopView`` (an attribute read, never blocks).
        slot: the shared slot.
        rate_hz: the viewer's frame rate; frames in between are never sent.
    """

    def __init__(
        self, source: Callable[[], Any], slot: FrameSlot, *, rate_hz: float = 40.0
    ) -> None:
        self.source = source
        self.slot = slot
        self.period_s = 1.0 / rate_hz
        self.frames = 0
        self.errors = 0
        self._last: Any = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="viewer-feed", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def feed_once(self) -> bool:
        """Publish the loop's view if it changed since the last one; True when written."""
        view = self.source()
        if view is None or view is self._last:
            return False
        self._last = view
        payload = pickle.dumps(frame_from_view(view), protocol=pickle.HIGHEST_PROTOCOL)
        if self.slot.write(payload):
            self.frames += 1
            return True
        return False

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.feed_once()
            except Exception:
                # The feed must never die of one odd frame (and the loop never notices either way).
                self.errors += 1
                if self.errors < 10 or self.errors % 1000 == 0:
                    log.exception("viewer feed failed")


class FrameReader:
    """The viewer process's side: the newest :class:`ViewerFrame` (or the last one it had)."""

    def __init__(self, slot: FrameSlot) -> None:
        self.slot = slot
        self._seq = -1
        self._frame: ViewerFrame | None = None

    def __call__(self) -> ViewerFrame | None:
        seq, data = self.slot.read(self._seq)
        if data is not None:
            self._seq = seq
            frame = pickle.loads(data)
            if isinstance(frame, ViewerFrame):
                self._frame = frame
        return self._frame


__all__ = [
    "FrameFeeder",
    "FrameReader",
    "FrameSlot",
    "ViewerFrame",
    "frame_from_view",
]
