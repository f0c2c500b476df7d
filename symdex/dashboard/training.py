"""Training curves: every logged scalar of one or more runs, live from the runner or from TensorBoard logs.

``ScalarBoard`` is the view: a chart per scalar tag, in a folder per tag prefix (the part before
the first ``/``, as TensorBoard groups them) laid out as a grid on a page with room for one, one
series per run, with TensorBoard's debiased exponential smoothing, a log scale, a step /
relative-time / wall-clock axis, a tag filter and a CSV download of everything shown. An ``env/``
tag whose run logs the tag of its name itself (the env's copy of the runner's curriculum stage,
which older runs logged) is not charted a second time.

``DashboardLogWriter`` is a ``symdex.learning.runner.MetricsCallback`` feeding a board live: pass it
in the runner's ``callbacks``. A call only appends (iteration, time, metrics) to a list under a
lock; a daemon thread turns the pending rows into chart data a few times a second and hands it to
viser, whose per-client buffers keep only the newest data of each chart, so a slow browser sees
fewer updates and never holds up training. ``RunWatcher`` feeds a board from the event files of run
directories (``python -m symdex.dashboard --run DIR``), re-reading them while a run still writes.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import re
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser
from viser import uplot

from symdex.dashboard.page import Page, element_id
from symdex.dashboard.plots import PALETTE

X_AXES = ("step", "relative [h]", "wall clock")
ENV_PREFIX = "env/"  # the runner's prefix for what the env logs


class RunError(ValueError):
    """A directory holds no training run this view can read."""


@dataclass
class Scalars:
    """One tag's logged values of one run, in the order logged."""

    steps: list[float] = field(default_factory=list)
    wall: list[float] = field(default_factory=list)  # seconds since the epoch
    values: list[float] = field(default_factory=list)

    def extend(self, steps: Sequence[float], wall: Sequence[float], values: Sequence[float]) -> None:
        self.steps.extend(map(float, steps))
        self.wall.extend(map(float, wall))
        self.values.extend(map(float, values))


def smooth(values: np.ndarray, weight: float) -> np.ndarray:
    """TensorBoard's smoothing: an exponential moving average, debiased so it starts at the first
    value rather than at zero; non-finite values pass through and do not enter it."""
    if weight <= 0.0:
        return values.copy()
    out = np.empty_like(values)
    last, count = 0.0, 0
    for i, value in enumerate(values):
        if not math.isfinite(value):
            out[i] = value
            continue
        last = last * weight + (1.0 - weight) * value
        count += 1
        out[i] = last / (1.0 - weight ** count)
    return out


def tag_group(tag: str) -> str:
    return tag.split("/", 1)[0] if "/" in tag else "(ungrouped)"


class ScalarBoard:
    """Charts of ``runs`` (run name -> tag -> ``Scalars``) in ``gui``, below the controls, at ``order``;
    with a ``page``, laid out in a grid."""

    def __init__(self, gui: viser.GuiApi, *, order: float = 3.0, title: str = "Training",
                 page: Page | None = None) -> None:
        self._gui = gui
        self._page = page
        self.runs: dict[str, dict[str, Scalars]] = {}
        self._lock = threading.Lock()  # the runs' data: written by feeders, read by push
        self._push_lock = threading.Lock()  # the charts: a feeder's thread and the controls' push
        self._charts: dict[str, viser.GuiUplotHandle] = {}
        self._folders: dict[str, viser.GuiFolderHandle] = {}
        self._dirty: set[str] = set()
        self._restyle = False
        with gui.add_folder(title, order=order) as self.folder:
            self.status = gui.add_markdown("waiting for the first values")
            self.smoothing = gui.add_slider("Smoothing", min=0.0, max=0.99, step=0.01, initial_value=0.6)
            self.log_scale = gui.add_checkbox("Log scale", initial_value=False,
                                              hint="Values that are not positive are left out")
            self.x_axis = gui.add_dropdown("X axis", X_AXES, initial_value="step")
            self.filter = gui.add_text("Filter tags", initial_value="", hint="A regular expression, as in TensorBoard")
            self.download = gui.add_button("Download CSV")
        self.smoothing.on_update(lambda _: self._mark_all())
        for control in (self.log_scale, self.x_axis, self.filter):
            control.on_update(lambda _: self._restyle_all())
        self.download.on_click(lambda event: event.client is not None and event.client.send_file_download(
            "scalars.csv", self.csv(), save_immediately=True))

    def _mark_all(self) -> None:
        with self._lock:
            self._dirty.update(tag for run in self.runs.values() for tag in run)
        self.push()

    def _restyle_all(self) -> None:
        # Scales and axes are fixed when a uPlot chart is made: new ones are made.
        self._restyle = True
        self._mark_all()

    def extend(self, run: str, tag: str, steps: Sequence[float], wall: Sequence[float],
               values: Sequence[float]) -> None:
        with self._lock:
            self.runs.setdefault(run, {}).setdefault(tag, Scalars()).extend(steps, wall, values)
            self._dirty.add(tag)

    def tags(self) -> list[str]:
        with self._lock:
            return sorted({tag for run in self.runs.values() for tag in run})

    def _shown(self, tag: str) -> bool:
        if self._copied(tag):
            return False
        try:
            return re.search(self.filter.value, tag) is not None
        except re.error:
            return True

    def _copied(self, tag: str) -> bool:
        """Whether ``tag`` is an env/ tag whose runs all log the tag of its name without the prefix
        themselves: the env's copy of what the runner logs (its curriculum stage, which runs before
        the runner left it out logged twice, the env's a rollout behind at each change)."""
        if not tag.startswith(ENV_PREFIX):
            return False
        own = tag.removeprefix(ENV_PREFIX)
        with self._lock:
            runs = [scalars for scalars in self.runs.values() if tag in scalars]
            return bool(runs) and all(own in scalars for scalars in runs)

    def _series(self, tag: str) -> tuple[tuple[np.ndarray, ...], list[uplot.Series]]:
        """The chart data of ``tag``: x (the union of every run's), then per run its raw and smoothed
        values, NaN where the run has no value at an x."""
        axis, weight = self.x_axis.value, float(self.smoothing.value)
        with self._lock:
            runs = [(name, scalars[tag]) for name, scalars in self.runs.items() if tag in scalars]
            columns = []
            for _, scalars in runs:
                wall = np.asarray(scalars.wall)
                x = {"step": np.asarray(scalars.steps), "relative [h]": (wall - wall[:1]) / 3600.0,
                     "wall clock": wall}[axis]
                columns.append((x, np.asarray(scalars.values, dtype=np.float64)))
        xs = np.unique(np.concatenate([x for x, _ in columns]))
        data, series = [xs], [uplot.Series(label=axis)]
        for i, ((name, _), (x, values)) in enumerate(zip(runs, columns)):
            if self.log_scale.value:
                values = np.where(values > 0, values, np.nan)
            colour = PALETTE[i % len(PALETTE)]
            # Later values at a repeated x (a resumed run re-logging an iteration) win.
            raw = np.full(len(xs), np.nan)
            raw[np.searchsorted(xs, x)] = values
            smoothed = np.full(len(xs), np.nan)
            smoothed[np.searchsorted(xs, x)] = smooth(values, weight)
            if weight > 0:
                data.append(raw)
                series.append(uplot.Series(label=f"{name} (raw)", stroke=colour, width=1, alpha=0.3))
            data.append(smoothed)
            series.append(uplot.Series(label=name, stroke=colour, width=2))
        return tuple(data), series

    def _scales(self, columns: Sequence[np.ndarray]) -> dict[str, uplot.Scale]:
        """The x scale, and a value scale spanning the finite values: uPlot cannot range over NaN (a
        run without a value at another run's step), though it draws past them."""
        values = np.concatenate(columns)
        values = values[np.isfinite(values)]
        low, high = (float(values.min()), float(values.max())) if len(values) else (0.0, 1.0)
        if self.log_scale.value:
            y = uplot.Scale(distr=3, log=10, auto=False, range=(low / 1.25, high * 1.25))
        else:
            pad = 0.05 * (high - low) or 0.05 * abs(high) or 1.0
            y = uplot.Scale(auto=False, range=(low - pad, high + pad))
        return {"x": uplot.Scale(time=self.x_axis.value == "wall clock"), "y": y}

    def push(self) -> None:
        """Send the charts whose data or style changed (a feeder's thread or a control's calls this)."""
        with self._push_lock:
            self._push()

    def _push(self) -> None:
        with self._lock:
            dirty, self._dirty = self._dirty, set()
            restyle, self._restyle = self._restyle, False
            count = len({tag for run in self.runs.values() for tag in run})
        if restyle:
            for chart in self._charts.values():
                chart.remove()
            self._charts.clear()
        for tag in sorted(dirty):
            shown = self._shown(tag)
            if tag in self._charts and not shown:
                self._charts.pop(tag).remove()
            if not shown:
                continue
            data, series = self._series(tag)
            scales = self._scales(data[1:])
            chart = self._charts.get(tag)
            if chart is not None and len(chart.series) == len(series):
                chart.data, chart.scales = data, scales
                continue
            if chart is not None:  # smoothing switched on or off: the raw series come or go
                self._charts.pop(tag).remove()
            group = tag_group(tag)
            if group not in self._folders:
                with self.folder:
                    self._folders[group] = self._gui.add_folder(group, order=1000.0 + len(self._folders))
            with self._folders[group]:
                self._charts[tag] = self._gui.add_uplot(
                    data, tuple(series), title=tag, aspect=1.6, scales=scales,
                    axes=(uplot.Axis(), uplot.Axis(size=64)), order=float(self.tags().index(tag)))
        shown_groups = {tag_group(tag) for tag in self._charts}
        for group, folder in self._folders.items():
            folder.visible = group in shown_groups  # a filter that leaves a group empty hides it
        if self._page is not None:
            self._page.update(grid=[element_id(chart) for chart in self._charts.values()])
        copies = "".join(f" · `{tag}` (the env's copy of `{tag.removeprefix(ENV_PREFIX)}`) not charted"
                         for tag in self.tags() if self._copied(tag))
        self.status.content = f"{count} scalars of {len(self.runs)} run{'s' * (len(self.runs) != 1)}: " + \
            ", ".join(f"`{name}`" for name in self.runs) + copies + f" · updated {time.strftime('%H:%M:%S')}"

    def csv(self) -> bytes:
        """Every value of every run: ``run,tag,step,wall_time,value`` rows."""
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(("run", "tag", "step", "wall_time", "value"))
        with self._lock:
            for name, scalars in self.runs.items():
                for tag in sorted(scalars):
                    s = scalars[tag]
                    writer.writerows((name, tag, int(step), f"{wall:.3f}", repr(value))
                                     for step, wall, value in zip(s.steps, s.wall, s.values))
        return out.getvalue().encode()


class DashboardLogWriter:
    """Training curves on a ``ScalarBoard`` of ``server``, or of its own server on ``host:port``."""

    def __init__(self, server: viser.ViserServer | None = None, *, host: str = "127.0.0.1", port: int = 8080,
                 refresh_s: float = 0.5, run: str = "this run") -> None:
        self._owns_server = server is None
        self.server = quiet_server(host, port, "SYMDEX training") if server is None else server
        self.url = f"http://{self.server.get_host()}:{self.server.get_port()}"
        self.board = ScalarBoard(self.server.gui, page=board_page(self.server, "SYMDEX · training (live)")
                                 if self._owns_server else None)
        self.run = run
        self.refresh_s = refresh_s
        self._pending: list[tuple[int, float, dict[str, float]]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish_loop, name="symdex-training-view", daemon=True)
        self._thread.start()

    def __call__(self, iteration: int, metrics: Mapping[str, float]) -> None:
        row = (iteration, time.time(), dict(metrics))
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
        series: dict[str, tuple[list[float], list[float], list[float]]] = {}
        for iteration, wall, metrics in rows:
            for tag, value in metrics.items():
                steps, walls, values = series.setdefault(tag, ([], [], []))
                steps.append(iteration)
                walls.append(wall)
                values.append(float(value))
        for tag, (steps, walls, values) in series.items():
            self.board.extend(self.run, tag, steps, walls, values)
        with self.server.atomic():
            self.board.push()

    def close(self) -> None:
        """Publish what is pending and stop (stopping the server too if this writer started it)."""
        self._stop.set()
        self._thread.join()
        self.publish()
        if self._owns_server:
            self.server.stop()


def event_directory(run: str | Path) -> Path:
    """The directory of a run's TensorBoard event files: ``run`` itself or its ``tensorboard/``."""
    path = Path(run)
    if not path.is_dir():
        raise RunError(f"{run}: no such directory")
    for candidate in (path, path / "tensorboard"):
        if any(candidate.glob("events.out.tfevents.*")):
            return candidate
    raise RunError(f"{run} holds no TensorBoard event files (events.out.tfevents.*), nor does {path / 'tensorboard'}")


class RunWatcher:
    """Reads the scalars of run directories into ``board``, again every ``refresh_s`` while running."""

    def __init__(self, board: ScalarBoard, runs: Sequence[str | Path], refresh_s: float = 10.0) -> None:
        from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator

        self.board = board
        self.refresh_s = refresh_s
        names = [Path(run).resolve().name or str(run) for run in runs]
        # Two runs of one name (runs/a/lift and runs/b/lift) are told apart by their parents.
        names = [name if names.count(name) == 1 else f"{Path(run).resolve().parent.name}/{name}"
                 for name, run in zip(names, runs)]
        self._accumulators = {name: EventAccumulator(str(event_directory(run)), size_guidance={SCALARS: 0})
                              for name, run in zip(names, runs)}
        self._read = {name: {} for name in names}  # run -> tag -> values already handed to the board
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def read(self) -> None:
        """Hand the board what the event files gained since the last read."""
        for name, accumulator in self._accumulators.items():
            accumulator.Reload()
            for tag in accumulator.Tags()["scalars"]:
                events = accumulator.Scalars(tag)[self._read[name].get(tag, 0):]
                if events:
                    self.board.extend(name, tag, [e.step for e in events], [e.wall_time for e in events],
                                      [e.value for e in events])
                    self._read[name][tag] = self._read[name].get(tag, 0) + len(events)
        self.board.push()

    def start(self) -> None:
        self.read()
        self._thread = threading.Thread(target=self._loop, name="symdex-run-watcher", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self.refresh_s):
            self.read()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


def quiet_server(host: str, port: int, label: str) -> viser.ViserServer:
    """A viser server that does not print its box of URLs (it does whatever ``verbose`` says)."""
    with contextlib.redirect_stdout(io.StringIO()):
        return viser.ViserServer(host=host, port=port, label=label, verbose=False)


def port_moved(requested: int, server: viser.ViserServer) -> str | None:
    """viser serves on the next free port when the requested one is taken: say so, or None."""
    if requested in (0, server.get_port()):
        return None
    return f"port {requested} is taken; serving on {server.get_port()} instead"


def board_page(server: viser.ViserServer, title: str) -> Page:
    """A page that is all training charts: the panel docked at the left as wide as the window lets
    it (viser keeps a strip of its empty 3-D view), the charts in a grid."""
    server.gui.main_panel.dock_left()
    server.gui.main_panel.set_width(10_000)
    return Page(server, title)


def serve_runs(runs: Sequence[str | Path], *, host: str = "127.0.0.1", port: int = 8080) -> None:
    """Serve the training view of ``runs`` until Ctrl-C (``python -m symdex.dashboard --run DIR``)."""
    server = quiet_server(host, port, "SYMDEX training runs")
    names = ", ".join(Path(run).resolve().name for run in runs)
    watcher = RunWatcher(ScalarBoard(server.gui, title="Training runs", page=board_page(
        server, f"SYMDEX · training runs: {names}")), runs)
    watcher.start()
    moved = port_moved(port, server)
    if moved:
        print(moved, flush=True)
    print(f"SYMDEX training runs: http://{server.get_host()}:{server.get_port()}", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        watcher.close()
        server.stop()
