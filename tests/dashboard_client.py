"""A small client of viser's websocket protocol, for testing the dashboard without a browser.

The server sends frames of [8-byte length, 8-byte compressed length, zstd msgpack of
{"messages", "binaryBufferLengths"}, 8-byte-aligned raw buffers]; arrays inside the messages are
placeholders ``{"__binary_index", "dtype"}`` into those buffers (flattened: the receiver knows the
shapes). The client sends plain msgpack messages, e.g. a button press is a ``GuiUpdateMessage``
setting its ``value``; the server counts a client as connected (and runs its GUI callbacks) only
after the client has reported its camera, as a browser does at once. This client keeps the latest
state of every GUI element and scene node.
"""

from __future__ import annotations

import base64
import contextlib
import html
import json
import re
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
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
        self.downloads: dict[str, dict[str, Any]] = {}  # transfer uuid -> filename and parts
        self.commands: dict[str, str] = {}  # command palette label -> uuid (a hotkey triggers it)
        self.scripts: list[str] = []  # the page scripts the server sent
        self.camera: dict[str, np.ndarray] = {}  # what the server set: "position", "look_at"
        self.lock = threading.Condition()  # held while messages are applied; notified after
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()
        self.send({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (-3.0, 0.0, 2.0),
                   "fov": 0.8, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
                   "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0)})

    def _receive(self) -> None:
        try:
            for raw in self._ws:
                messages = decode_frame(raw)
                with self.lock:
                    for message in messages:
                        self._apply(message)
                    self.lock.notify_all()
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
        elif kind == "SetCameraPositionMessage":
            self.camera["position"] = np.asarray(message["position"], dtype=np.float64)
        elif kind == "SetCameraLookAtMessage":
            self.camera["look_at"] = np.asarray(message["look_at"], dtype=np.float64)
        elif kind == "SetSceneNodeVisibilityMessage" and message["name"] in self.scene:
            self.scene[message["name"]]["visible"] = message["visible"]
        elif kind == "SetPositionMessage" and message["name"] in self.scene:
            self.scene[message["name"]]["position"] = np.asarray(message["position"], dtype=np.float64)
        elif kind == "RegisterCommandMessage":
            self.commands[message["props"]["label"]] = message["uuid"]
        elif kind == "RunJavascriptMessage":
            self.scripts.append(message["source"])
        elif kind == "FileTransferStartDownload":
            self.downloads[message["transfer_uuid"]] = {**message, "parts": {}}
        elif kind == "FileTransferPart" and message["transfer_uuid"] in self.downloads:
            self.downloads[message["transfer_uuid"]]["parts"][message["part_index"]] = message["content"]
        elif kind.startswith("Gui") and "uuid" in message and "props" in message:
            self.gui[message["uuid"]] = message
        elif "name" in message and "props" in message:
            self.scene[message["name"]] = message

    def wait_for(self, predicate: Callable[[], T | None], timeout: float = 30.0, what: str = "") -> T:
        """Wait until ``predicate()`` (called under the state lock) returns something truthy; return it.

        Re-checked on every message and every 50 ms, for predicates that also read server-side state."""
        deadline = time.monotonic() + timeout
        with self.lock:
            while True:
                result = predicate()
                if result:
                    return result
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"timed out after {timeout} s waiting for {what or predicate}")
                self.lock.wait(min(left, 0.05))

    def element(self, kind: str, label: str) -> dict[str, Any] | None:
        """The GUI element of message type ``kind`` (e.g. "GuiButtonMessage") with this label."""
        return next((m for m in self.gui.values() if m["type"] == kind and m["props"].get("label") == label), None)

    def download(self, filename: str) -> bytes | None:
        """The content of a file the server sent for download, once all of it has arrived."""
        for transfer in self.downloads.values():
            if transfer["filename"] == filename and len(transfer["parts"]) == transfer["part_count"]:
                return b"".join(transfer["parts"][i] for i in range(transfer["part_count"]))
        return None

    def markdowns(self) -> list[str]:
        return [m["props"]["_markdown"] for m in self.gui.values() if m["type"] == "GuiMarkdownMessage"]

    def send(self, message: dict[str, Any]) -> None:
        self._ws.send(msgspec.msgpack.encode(message))

    def set_value(self, uuid: str, value: Any) -> None:
        """What the browser sends when an input changes (a button press sets ``value`` to True)."""
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    def trigger(self, label: str) -> None:
        """What the browser sends when a command's hotkey is pressed."""
        self.send({"type": "CommandTriggerMessage", "uuid": self.commands[label]})

    def page_state(self) -> dict[str, Any] | None:
        """What the dashboard's page script reads: the data-state of its element (symdex/dashboard/page.py)."""
        for message in self.gui.values():
            if message["type"] == "GuiHtmlMessage":
                found = re.search(r'id="symdex-page" hidden data-state="([^"]*)"', message["props"]["content"])
                if found:
                    return json.loads(html.unescape(found[1]))
        return None

    def close(self) -> None:
        self._ws.close()
        self._thread.join(timeout=5)


CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync")


@contextlib.contextmanager
def chromium_page(url: str, user_data_dir: str, chromium: str = "/usr/bin/chromium",
                  ready_js: str = "document.body.innerText.includes('mirror error')", timeout: float = 90.0,
                  size: tuple[int, int] = (1600, 1000)) -> Iterator[Callable[..., dict[str, Any]]]:
    """Open ``url`` in headless Chromium with a ``size`` (width, height) viewport and wait until
    ``ready_js`` is true (the GUI has arrived; a plain ``--screenshot`` fires before it does). Yields
    ``call(method, **params)``, a DevTools protocol call on the page; the browser is closed on exit."""
    process = subprocess.Popen(
        [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={user_data_dir}", "--remote-debugging-port=0",
         f"--window-size={size[0]},{size[1]}", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout
        assert process.stderr is not None
        for line in process.stderr:
            found = re.search(r"DevTools listening on ws://([^/]+)/", line)
            if found:
                break
            if time.monotonic() > deadline:
                raise TimeoutError("Chromium did not open its DevTools port")
        else:
            raise RuntimeError(f"Chromium exited with {process.wait()} before opening its DevTools port")
        with urllib.request.urlopen(f"http://{found.group(1)}/json/list") as response:
            page = next(t for t in json.load(response) if t["type"] == "page")
        with connect(page["webSocketDebuggerUrl"], max_size=None) as cdp:
            counter = iter(range(1, 1 << 30))

            def call(method: str, **params: Any) -> dict[str, Any]:
                ident = next(counter)
                cdp.send(json.dumps({"id": ident, "method": method, "params": params}))
                while True:
                    reply = json.loads(cdp.recv(timeout=max(1.0, deadline - time.monotonic())))
                    if reply.get("id") == ident:
                        if "error" in reply:
                            raise RuntimeError(f"CDP {method}: {reply['error']}")
                        return reply["result"]

            # The window's size less the browser's own frame: the page's viewport is set exactly.
            call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1, mobile=False)
            call("Page.navigate", url=url)
            while True:
                result = call("Runtime.evaluate", expression=f"Boolean({ready_js})", returnByValue=True)
                if result["result"].get("value"):
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the page never satisfied {ready_js}")
                time.sleep(0.5)
            deadline = time.monotonic() + timeout  # the caller's calls get their own time
            yield call
    finally:
        process.kill()
        process.wait()


def press_key(call: Callable[..., dict[str, Any]], key: str) -> None:
    """A key press in the page, as a keyboard sends it: " ", "ArrowLeft", "ArrowRight", "Home", "End"."""
    codes = {" ": ("Space", 32), "ArrowLeft": ("ArrowLeft", 37), "ArrowRight": ("ArrowRight", 39),
             "Home": ("Home", 36), "End": ("End", 35)}
    code, key_code = codes[key]
    for kind in ("keyDown", "keyUp"):
        call("Input.dispatchKeyEvent", type=kind, key=key, code=code, windowsVirtualKeyCode=key_code)


def evaluate(call: Callable[..., dict[str, Any]], expression: str) -> Any:
    """The value of a JavaScript expression in the page."""
    return call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")


def screenshot(url: str, path: str, user_data_dir: str, chromium: str = "/usr/bin/chromium",
               ready_js: str = "document.body.innerText.includes('mirror error')", settle_s: float = 5.0,
               timeout: float = 90.0, size: tuple[int, int] = (1600, 1000), prepare_js: str = "") -> None:
    """Open ``url`` (see ``chromium_page``), run ``prepare_js`` (e.g. to close a notification), let the
    3-D view settle, and save a PNG to ``path``."""
    with chromium_page(url, user_data_dir, chromium, ready_js, timeout, size) as call:
        if prepare_js:
            call("Runtime.evaluate", expression=prepare_js)
        time.sleep(settle_s)
        image = call("Page.captureScreenshot", format="png")["data"]
    with open(path, "wb") as f:
        f.write(base64.b64decode(image))
