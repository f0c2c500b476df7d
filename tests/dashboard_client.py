"""A small client of viser's websocket protocol, for testing the dashboard without a browser.

The server sends frames of [8-byte length, 8-byte compressed length, zstd msgpack of
{"messages", "binaryBufferLengths"}, 8-byte-aligned raw buffers]; arrays inside the messages are
placeholders ``{"__binary_index", "dtype"}`` into those buffers (flattened: the receiver knows the
shapes). The client sends plain msgpack messages, e.g. a button press is a ``GuiUpdateMessage``
setting its ``value``. This client keeps the latest state of every GUI element and scene node.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import msgspec
import numpy as np
import viser
import websockets.exceptions
import zstandard
from websockets.sync.client import connect

T = TypeVar("T")


def _resolve(value: Any, buffers: list[bytes]) -> Any:
    if isinstance(value, dict):
        if "__binary_index" in value and "dtype" in value:
            return np.frombuffer(buffers[value["__binary_index"]], dtype=value["dtype"])
        return {k: _resolve(v, buffers) for k, v in value.items()}
    if isinstance(value, list):
        return [_resolve(v, buffers) for v in value]
    return value


def decode_frame(raw: bytes) -> list[dict[str, Any]]:
    inner_size = int.from_bytes(raw[0:8], "little")
    compressed_size = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16:16 + compressed_size], max_output_size=inner_size)
    payload = msgspec.msgpack.decode(inner)
    buffers, offset = [], 16 + compressed_size
    for length in payload["binaryBufferLengths"]:
        offset += (8 - offset % 8) % 8
        buffers.append(raw[offset:offset + length])
        offset += length
    return [_resolve(m, buffers) for m in payload["messages"]]


class ViserClient:
    """Connects to ``ws://host:port`` and mirrors the server's GUI (by uuid) and scene (by name)."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self._ws = connect(f"ws://{host}:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.gui: dict[str, dict[str, Any]] = {}
        self.scene: dict[str, dict[str, Any]] = {}
        self.message_types: set[str] = set()
        self._changed = threading.Condition()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        try:
            for raw in self._ws:
                messages = decode_frame(raw)
                with self._changed:
                    for message in messages:
                        self._apply(message)
                    self._changed.notify_all()
        except websockets.exceptions.ConnectionClosed:
            pass

    def _apply(self, message: dict[str, Any]) -> None:
        kind = message["type"]
        self.message_types.add(kind)
        if kind == "GuiUpdateMessage":
            element = self.gui.get(message["uuid"])
            if element is not None:
                for key, value in message["updates"].items():
                    (element if key == "value" else element["props"])[key] = value
        elif kind == "GuiRemoveMessage":
            self.gui.pop(message["uuid"], None)
        elif kind == "SceneNodeUpdateMessage":
            node = self.scene.get(message["name"])
            if node is not None:
                node["props"].update(message["updates"])
        elif kind == "RemoveSceneNodeMessage":
            self.scene.pop(message["name"], None)
        elif kind.startswith("Gui") and "uuid" in message and "props" in message:
            self.gui[message["uuid"]] = message
        elif "name" in message and "props" in message:
            self.scene[message["name"]] = message

    def wait_for(self, predicate: Callable[[], T | None], timeout: float = 30.0, what: str = "") -> T:
        """Wait until ``predicate()`` (called under the state lock) returns something truthy; return it."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                result = predicate()
                if result:
                    return result
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"timed out after {timeout} s waiting for {what or predicate}")
                self._changed.wait(left)

    def element(self, kind: str, label: str) -> dict[str, Any] | None:
        """The GUI element of message type ``kind`` (e.g. "GuiButtonMessage") with this label."""
        return next((m for m in self.gui.values() if m["type"] == kind and m["props"].get("label") == label), None)

    def markdowns(self) -> list[str]:
        return [m["props"]["_markdown"] for m in self.gui.values() if m["type"] == "GuiMarkdownMessage"]

    def send(self, message: dict[str, Any]) -> None:
        self._ws.send(msgspec.msgpack.encode(message))

    def set_value(self, uuid: str, value: Any) -> None:
        """What the browser sends when an input changes (a button press sets ``value`` to True)."""
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    def close(self) -> None:
        self._ws.close()
        self._thread.join(timeout=5)
