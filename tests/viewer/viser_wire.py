"""A fake browser tab for viser: speaks its socket protocol and decodes what the server sends.

It does what viser's client does on connecting (offers the ``viser-v<version>`` subprotocol,
reports its camera) and then reads every window of messages (viser's wire format: two uint64
sizes, zstd-compressed msgpack, raw buffers). Tests use it to see which GUI elements and scene
nodes a browser was given, and to send what a hostile client could send.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import msgspec
import viser
import zstandard

from server.bench.viewer import camera_message


def decode_window(raw: bytes) -> list[dict[str, Any]]:
    """The messages of one server → client frame."""
    inner_size = int.from_bytes(raw[0:8], "little")
    compressed_size = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(
        raw[16 : 16 + compressed_size], max_output_size=inner_size
    )
    payload = msgspec.msgpack.decode(inner)
    return list(payload.get("messages", ()))


class FakeTab:
    """A connected viser socket; ``messages`` fills up on a thread."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.messages: list[dict[str, Any]] = []
        self.frames = 0
        self.closed: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception as exc:
                self.closed = repr(exc)
                return
            self.frames += 1
            if isinstance(raw, bytes):
                self.messages.extend(decode_window(raw))

    def send(self, message: dict[str, Any]) -> None:
        self.ws.send(msgspec.msgpack.encode(message))

    def gui(self, kind: str, label: str) -> dict[str, Any] | None:
        """The GUI element message of ``kind`` (e.g. ``GuiButtonMessage``) with ``label``."""
        for m in self.messages:
            if m.get("type") == kind and m.get("props", {}).get("label") == label:
                return m
        return None

    def labels(self) -> set[str]:
        return {
            str(m["props"]["label"])
            for m in self.messages
            if str(m.get("type", "")).startswith("Gui") and "props" in m
            and "label" in m["props"]
        }  # fmt: skip

    def wait_for(self, predicate: Any, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.1)
        return False

    def close(self) -> None:
        self._stop.set()
        self.ws.close()
        self._thread.join(2.0)


@contextmanager
def fake_tab(url: str, headers: dict[str, str] | None = None) -> Iterator[FakeTab]:
    from websockets.sync.client import connect

    ws = connect(
        url,
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        additional_headers=headers or {},
        max_size=None,
        open_timeout=20,
    )
    ws.send(camera_message())
    tab = FakeTab(ws)
    try:
        yield tab
    finally:
        tab.close()
