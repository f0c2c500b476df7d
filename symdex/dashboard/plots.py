"""uPlot charts of named series over a step axis, made on first sight of each chart's title.

A series labelled ``"<name>, <world>"`` or just ``"<world>"`` (a world label, ``s0``, ``g·s0``, ...)
is coloured by its name and drawn solid for s0, dashed for the other worlds: the worlds of a
symmetric rollout should overlap, and a dashed line over a solid one shows both. A chart shows its
values as logged or, for series a few large values dominate (a success bonus among small shaping
terms), with those clipped or on a symmetric log scale (``VIEWS``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence

import numpy as np
import viser
from viser import uplot

from symdex.dashboard.frames import world_labels

PALETTE = ("#2563eb", "#dc2626", "#16a34a", "#9333ea", "#ea580c", "#0891b2", "#ca8a04", "#db2777")
DASHES = ((), (7.0, 4.0), (2.0, 3.0), (9.0, 3.0, 2.0, 3.0))  # world g's dash pattern
_WORLDS = {label: g for g, label in enumerate(world_labels(len(DASHES)))}
CLIP_PERCENTILES = (2.0, 98.0)  # the clipped view's range, over all of a chart's values
SYMLOG_LINEAR = 0.01  # the symmetric log's scale: |v| below it is nearly linear, above it logarithmic
VIEWS = ("as logged", f"spikes clipped ({CLIP_PERCENTILES[0]:g}-{CLIP_PERCENTILES[1]:g} percentile)",
         f"symmetric log10(1 + |v| / {SYMLOG_LINEAR:g})")


def view_values(rows: np.ndarray, view: str) -> np.ndarray:
    """A chart's values (a column per series) as ``view`` (one of VIEWS) shows them."""
    if view == VIEWS[1] and rows.size:
        low, high = np.percentile(rows, CLIP_PERCENTILES)
        return np.clip(rows, low, high)
    if view == VIEWS[2]:
        return np.sign(rows) * np.log10(1.0 + np.abs(rows) / SYMLOG_LINEAR)
    return rows


def series_styles(labels: Sequence[str]) -> list[uplot.Series]:
    """uPlot series for ``labels``: a colour per name (in order of first sight), a dash per world."""
    names: dict[str, int] = {}
    styles = []
    for label in labels:
        name, _, world = label.rpartition(", ") if ", " in label else ("", "", label)
        if world not in _WORLDS:
            name, world = label, "s0"
        colour = PALETTE[names.setdefault(name, len(names)) % len(PALETTE)]
        dash = DASHES[_WORLDS[world]]
        styles.append(uplot.Series(label=label, stroke=colour, width=2, **({"dash": list(dash)} if dash else {})))
    return styles


class SeriesPlot:
    """One chart. A series missing or NaN at a step holds its last value (uPlot's Float64Array data
    cannot carry gaps); steps before every series has had a value are left out."""

    def __init__(self, gui: viser.GuiApi, title: str, labels: Sequence[str], x_label: str, history: int) -> None:
        self.title = title
        self.labels = tuple(labels)
        self.view = VIEWS[0]
        self._gui = gui
        self._x_label = x_label
        self._x: deque[float] = deque(maxlen=history)
        self._rows: deque[tuple[float, ...]] = deque(maxlen=history)
        self._last = [math.nan] * len(self.labels)
        self.handle: viser.GuiUplotHandle | None = None
        self._dirty = False

    def clear(self) -> None:
        self._x.clear()
        self._rows.clear()
        self._last = [math.nan] * len(self.labels)
        self._dirty = True

    def add(self, x: float, values: Mapping[str, float]) -> None:
        for i, label in enumerate(self.labels):
            value = values.get(label, math.nan)
            if math.isfinite(value):
                self._last[i] = value
        if not all(math.isfinite(v) for v in self._last):
            return
        self._x.append(x)
        self._rows.append(tuple(self._last))
        self._dirty = True

    def replace(self, x: Sequence[float], rows: np.ndarray) -> None:
        """Show these values (rows: one per x, a column per series) instead."""
        self.clear()
        self._x.extend(x)
        self._rows.extend(map(tuple, rows))

    def set_view(self, view: str) -> None:
        self.view = view
        self._dirty = True

    def data(self) -> tuple[np.ndarray, ...]:
        rows = np.asarray(self._rows, dtype=np.float64).reshape(len(self._rows), len(self.labels))
        return (np.asarray(self._x, dtype=np.float64), *view_values(rows, self.view).T)

    def push(self) -> None:
        """Create the chart (possibly still empty) or send its data if it changed."""
        if self.handle is None:
            series = (uplot.Series(label=self._x_label), *series_styles(self.labels))
            # A wide value axis: throughput and rewards have long tick labels.
            self.handle = self._gui.add_uplot(self.data(), series, title=self.title, aspect=1.6,
                                              scales={"x": uplot.Scale(time=False)},
                                              axes=(uplot.Axis(), uplot.Axis(size=64)))
        elif self._dirty:
            self.handle.data = self.data()
        self._dirty = False


class PlotGroup:
    """Charts inside one GUI folder, in order of first sight of their titles; a chart's series labels
    are those of its first values."""

    def __init__(self, gui: viser.GuiApi, folder: viser.GuiFolderHandle, x_label: str, history: int = 2000) -> None:
        self._gui = gui
        self._folder = folder
        self._x_label = x_label
        self._history = history
        self.view = VIEWS[0]
        self.plots: dict[str, SeriesPlot] = {}

    def set_view(self, view: str) -> None:
        """Show every chart's values as ``view`` (one of VIEWS)."""
        self.view = view
        for plot in self.plots.values():
            plot.set_view(view)

    def clear(self) -> None:
        for plot in self.plots.values():
            plot.clear()

    def add(self, x: float, curves: Mapping[str, Mapping[str, float]]) -> None:
        for title, values in curves.items():
            if title not in self.plots:
                self.plots[title] = SeriesPlot(self._gui, title, list(values), self._x_label, self._history)
                self.plots[title].set_view(self.view)
            self.plots[title].add(x, values)

    def push(self) -> None:
        with self._folder:  # viser places new elements by the calling thread's open container
            for plot in self.plots.values():
                plot.push()
