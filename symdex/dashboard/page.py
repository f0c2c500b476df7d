"""The dashboard's page beyond viser's widgets: its tab title, chart cursor, click-to-seek and chart
grid (``page.js``), and a page-level status of what keeps the dashboard busy, with Cancel.

``Page`` sends the script once (viser replays it to every browser that connects later) and keeps
the state it reads: the step on show, where episodes ended, which charts get a cursor and which
are laid out in a grid. ``PageStatus`` shows a long operation at the top of the panel and as a
notification on every open page; ``SlowCalls`` watches calls that may take long (a first step,
which compiles Warp's kernels, a scripted plan) and puts them there once they do, saying when Warp
is compiling.
"""

from __future__ import annotations

import contextlib
import html
import json
import os
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import viser
from viser import _messages

SCRIPT = Path(__file__).with_name("page.js").read_text()
SLOW_S = 1.0  # a watched call shows on the page once it has taken this long


def element_id(handle) -> str:
    """The id the page knows a viser GUI element or command by (viser keeps it on the handle's private state)."""
    return handle._impl.uuid


class Page:
    """The script and its state on ``server``'s page, titled ``title`` in the browser's tab."""

    def __init__(self, server: viser.ViserServer, title: str) -> None:
        # viser sends its own page scripts (plotly's) this way and has no public call for it; the
        # message is replayed to every browser that connects later.
        server.gui._websock_interface.queue_message(
            _messages.RunJavascriptMessage(source=SCRIPT.replace("__TITLE__", json.dumps(title, ensure_ascii=False))))
        self._state = {"step": None, "steps": None, "episodes": [], "cursor": [], "grid": [], "seek": None, "keys": {}}
        self._sent = ""
        self._element = server.gui.add_html(self._html(), order=-100.0)
        self._lock = threading.Lock()

    def _html(self) -> str:
        return f'<div id="symdex-page" hidden data-state="{html.escape(self._sent, quote=True)}"></div>'

    def update(self, *, step: int | None = None, steps: tuple[int, int] | None = None,
               episodes: Sequence[int] | None = None, cursor: Sequence[str] | None = None,
               grid: Sequence[str] | None = None, seek: str | None = None,
               keys: Mapping[str, str] | None = None) -> None:
        """Change what the script shows (None: leave as it is): the step the cursor marks, the first
        and last stored steps (every unzoomed chart with a cursor spans them), the steps episodes
        ended at, the element ids of the charts with a cursor and of those in a grid, the number
        input a click on a chart seeks with, and the commands keys trigger (a key's name as the
        browser gives it, "ArrowLeft", -> a command's id)."""
        with self._lock:
            for name, value in (("step", step), ("steps", steps), ("episodes", episodes), ("cursor", cursor),
                                ("grid", grid), ("seek", seek), ("keys", keys)):
                if value is not None:
                    self._state[name] = (list(value) if isinstance(value, (list, tuple))
                                         else dict(value) if isinstance(value, Mapping) else value)
            text = json.dumps(self._state)
            if text != self._sent:
                self._sent = text
                self._element.content = self._html()


class PageStatus:
    """What the dashboard is busy with: a line at the top of ``server``'s panel and a notification on
    every open page (and on pages opened while it lasts), with a Cancel button for what can stop."""

    def __init__(self, server: viser.ViserServer) -> None:
        self._server = server
        self.line = server.gui.add_markdown("", order=-99.0, visible=False)
        self.cancel_button = server.gui.add_button("Cancel", order=-98.0, visible=False, color="red")
        self.cancelled = threading.Event()
        self.cancel_button.on_click(lambda _: self.cancelled.set())
        self._lock = threading.Lock()
        self._title = ""
        self._body = ""
        self._notes: dict[int, viser.NotificationHandle] = {}
        server.on_client_connect(self._connected)

    @property
    def busy(self) -> bool:
        return bool(self._title)

    def show(self, title: str, body: str, cancellable: bool = False) -> None:
        """Say what is going on (``title``, one line) and how far it got (``body``)."""
        with self._lock:
            self._title, self._body = title, body
            self.line.content = f"**{title}**: {body}"
            self.line.visible = True
            self.cancel_button.visible = cancellable
            for client in self._server.get_clients().values():
                self._note(client)

    def clear(self) -> None:
        """Done (or cancelled: a Cancel pressed is forgotten here, once the busy work has seen it)."""
        with self._lock:
            self._title = self._body = ""
            self.cancelled.clear()
            self.line.content = ""
            self.line.visible = False
            self.cancel_button.visible = False
            for note in self._notes.values():
                note.remove()
            self._notes.clear()

    def _connected(self, client: viser.ClientHandle) -> None:
        with self._lock:
            if self._title:
                self._note(client)

    def _note(self, client: viser.ClientHandle) -> None:
        note = self._notes.get(client.client_id)
        if note is None:
            self._notes[client.client_id] = client.add_notification(self._title, self._body, loading=True,
                                                                    with_close_button=False)
        else:
            note.title, note.body = self._title, self._body


class SlowCalls:
    """Shows each watched call on ``status`` once it has run SLOW_S, with the seconds so far, and
    whether Warp is compiling kernels meanwhile (its kernel cache gains entries); says so once on the
    terminal too, where a first start would otherwise be silent for minutes."""

    def __init__(self, status: PageStatus, kernel_cache: str | None = None, poll_s: float = 0.5) -> None:
        self._status = status
        self._cache = Path(kernel_cache) if kernel_cache else None
        self._poll_s = poll_s
        self._what: str | None = None
        self._started = 0.0
        self._cached = 0
        self._shown = self._told = False
        self._lock = threading.Lock()  # held while the watch shows or clears, so a clear is never overtaken
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="symdex-slow-calls", daemon=True)
        self._thread.start()

    def _cache_size(self) -> int:
        try:
            return len(os.listdir(self._cache)) if self._cache is not None else 0
        except OSError:
            return 0

    @contextlib.contextmanager
    def watching(self, what: str) -> Iterator[None]:
        """Watch the calls in the block, described as ``what`` (a verb phrase: "simulating step 1")."""
        with self._lock:
            self._what, self._started, self._cached = what, time.monotonic(), self._cache_size()
            self._shown = self._told = False
        try:
            yield
        finally:
            with self._lock:
                self._what = None
                if self._shown:
                    self._status.clear()

    def _watch(self) -> None:
        while not self._stop.wait(self._poll_s):
            with self._lock:
                if self._what is None or time.monotonic() - self._started < SLOW_S:
                    continue
                elapsed = time.monotonic() - self._started
                compiled = self._cache_size() - self._cached
                if compiled > 0 and not self._told:
                    print(f"symdex: {self._what}: Warp is compiling kernels (cached for next time)", flush=True)
                    self._told = True
                body = f"{elapsed:.0f} s so far"
                if compiled > 0:
                    body = (f"Warp is compiling kernels, once for this machine ({compiled} new in its cache): "
                            f"{body}; this cannot be cancelled")
                self._status.show(self._what[:1].upper() + self._what[1:], body)
                self._shown = True

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
