"""Live training curves: a runner callback that costs the training loop almost nothing.

``DashboardLogWriter`` is a ``symdex.learning.runner.MetricsCallback``: pass it in the runner's
``callbacks``. A call only appends (iteration, metrics) to a list under a lock; a daemon thread
turns the pending rows into chart data a few times a second and hands it to viser, whose
per-client buffers keep only the newest data of each chart, so a slow browser sees fewer updates
and never holds up training.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Mapping

import viser

from symdex.dashboard.plots import PlotGroup

# Chart title -> the metric keys it shows (names as ``MultiTaskPPORunner._metrics`` writes them).
TRAINING_PLOTS: tuple[tuple[str, re.Pattern[str]], ...] = (
    ("mean reward per subtask", re.compile(r"reward/.+")),
    ("success, training episodes", re.compile(r"episode/success_(original|mirrored)")),
    ("success, evaluation", re.compile(r"eval/success_(original|mirrored)")),
    ("curriculum stage", re.compile(r"curriculum/stage")),
    ("throughput [env steps/s]", re.compile(r"perf/.+_per_s")),
)


def training_curves(metrics: Mapping[str, float]) -> dict[str, dict[str, float]]:
    """Chart title -> series label (the key without its group) -> value, for the keys present."""
    curves: dict[str, dict[str, float]] = {}
    for title, pattern in TRAINING_PLOTS:
        for key, value in metrics.items():
            if pattern.fullmatch(key):
                curves.setdefault(title, {})[key.split("/", 1)[1]] = float(value)
    return curves


class DashboardLogWriter:
    """Training curves in a "Training" folder of ``server``, or of its own server on ``host:port``."""

    def __init__(self, server: viser.ViserServer | None = None, *, host: str = "127.0.0.1", port: int = 8080,
                 refresh_s: float = 0.5, history: int = 5000) -> None:
        self._owns_server = server is None
        self.server = viser.ViserServer(host=host, port=port, label="SYMDEX training", verbose=False) \
            if server is None else server
        self.url = f"http://{self.server.get_host()}:{self.server.get_port()}"
        gui = self.server.gui
        with gui.add_folder("Training", order=3.0) as folder:
            self.status = gui.add_markdown("waiting for the first iteration")
        self.plots = PlotGroup(gui, folder, x_label="iteration", history=history)
        self.refresh_s = refresh_s
        self._pending: list[tuple[int, dict[str, float]]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish_loop, name="symdex-training-view", daemon=True)
        self._thread.start()

    def __call__(self, iteration: int, metrics: Mapping[str, float]) -> None:
        row = (iteration, dict(metrics))
        with self._lock:
            self._pending.append(row)

    def _publish_loop(self) -> None:
        while not self._stop.wait(self.refresh_s):
            self.publish()

    def publish(self) -> None:
        """Turn the pending rows into chart updates (the publishing thread calls this)."""
        with self._lock:
            rows, self._pending = self._pending, []
        if not rows:
            return
        for iteration, metrics in rows:
            self.plots.add(iteration, training_curves(metrics))
        iteration, metrics = rows[-1]
        rate = metrics.get("perf/steps_per_s", float("nan"))
        with self.server.atomic():
            self.status.content = (f"**iteration** {iteration} · {rate:,.0f} env steps/s · "
                                   f"curriculum stage {metrics.get('curriculum/stage', float('nan')):.0f} · "
                                   f"updated {time.strftime('%H:%M:%S')}")
            self.plots.push()

    def close(self) -> None:
        """Publish what is pending and stop (stopping the server too if this writer started it)."""
        self._stop.set()
        self._thread.join()
        self.publish()
        if self._owns_server:
            self.server.stop()
