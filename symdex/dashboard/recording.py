"""Rollouts saved to ``.npz`` and played back without a simulation.

A file holds, per frame, the body poses of every shown world and the readouts (step, episode,
mirror errors, plotted values, subtask assignment), plus what is needed to draw them again: the
scene (its geometry is rebuilt from the USD, no solver is made), the group's action on positions,
the time step and the title. Arrays: ``body_q`` (T, worlds, bodies, 7) float32, ``step`` and
``episode`` (T,), ``mirror`` (T, 2) (joints rad, bodies m), ``curves`` (T, series) with NaN where a
frame has no value, ``assignment`` (T,) str; ``meta`` is JSON naming the format and the series.
"""

from __future__ import annotations

import dataclasses
import json
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from symdex.dashboard.rollout import Frame, MirrorError, SourceInfo
from symdex.groups import CyclicGroup, Representation, SignedPerm
from symdex.sim.simulation import build_model

FORMAT = "symdex-rollout"
VERSION = 1


class RecordingError(ValueError):
    """A file is not a rollout recording this version can read."""


def save_recording(path: str | Path, info: SourceInfo, frames: Sequence[Frame]) -> Path:
    if not frames:
        raise ValueError("nothing to save: the recording holds no frames")
    series = list(dict.fromkeys((plot, label) for f in frames for plot, values in f.curves.items() for label in values))
    curves = np.full((len(frames), len(series)), np.nan)
    column = {key: i for i, key in enumerate(series)}
    for t, frame in enumerate(frames):
        for plot, values in frame.curves.items():
            for label, value in values.items():
                curves[t, column[plot, label]] = value
    generator = info.r3(1)
    meta = {"format": FORMAT, "version": VERSION, "scene": info.scene, "dt": info.dt, "title": info.title,
            "group_order": info.r3.group.order, "r3": [list(generator.perm), list(generator.sign)],
            "r3_name": info.r3.name, "series": series}
    path = Path(path)
    with path.open("wb") as out:  # a file object, so numpy does not append its own suffix
        np.savez_compressed(
            out, meta=np.array(json.dumps(meta)),
            body_q=np.stack([f.body_q for f in frames]).astype(np.float32),
            step=np.array([f.step for f in frames]), episode=np.array([f.episode for f in frames]),
            mirror=np.array([[f.mirror.joints, f.mirror.bodies] for f in frames]),
            curves=curves, assignment=np.array([f.assignment for f in frames]))
    return path


def load_recording(path: str | Path) -> tuple[SourceInfo, list[Frame]]:
    if not Path(path).is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
        meta = json.loads(str(data["meta"]))
    except (OSError, ValueError, KeyError) as error:
        # numpy's reasons (pickled data, a missing key of an archive) advise on numpy, not on the file.
        raise RecordingError(f"{path} is not a rollout recording (the .npz the dashboard's Save recording "
                             "writes)") from error
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise RecordingError(f"{path}: format {meta.get('format')!r} v{meta.get('version')}, "
                             f"this reader takes {FORMAT!r} v{VERSION}")
    perm, sign = meta["r3"]
    r3 = Representation(CyclicGroup(meta["group_order"]), SignedPerm(tuple(perm), tuple(sign)), meta["r3_name"])
    info = SourceInfo(scene=meta["scene"], r3=r3, dt=meta["dt"], title=meta["title"])
    series = [tuple(key) for key in meta["series"]]
    frames = []
    for t in range(len(data["step"])):
        curves: dict[str, dict[str, float]] = {}
        for (plot, label), value in zip(series, data["curves"][t]):
            if not np.isnan(value):
                curves.setdefault(plot, {})[label] = float(value)
        joints, bodies = data["mirror"][t]
        frames.append(Frame(step=int(data["step"][t]), episode=int(data["episode"][t]), body_q=data["body_q"][t],
                            mirror=MirrorError(float(joints), float(bodies)), curves=curves,
                            assignment=str(data["assignment"][t])))
    return info, frames


class Recorder:
    """The frames since the last reset, at most ``capacity`` (the oldest are dropped)."""

    def __init__(self, capacity: int = 5000) -> None:
        self.frames: deque[Frame] = deque(maxlen=capacity)

    def restart(self) -> None:
        self.frames.clear()

    def append(self, frame: Frame) -> None:
        self.frames.append(frame)


class ReplaySource:
    """Plays a recording's frames in order, from the first again after the last."""

    def __init__(self, path: str | Path, recording: tuple[SourceInfo, list[Frame]] | None = None,
                 device: str = "cpu") -> None:
        """``recording``: ``load_recording(path)``, if read already."""
        self.info, self.frames = recording or load_recording(path)
        self.info = dataclasses.replace(self.info, title=f"Replay of `{path}`: {self.info.title}")
        worlds, bodies = self.frames[0].body_q.shape[:2]
        self.model, _ = build_model(self.info.scene, worlds, device)
        if self.model.body_count != worlds * bodies:
            raise RecordingError(f"{path}: recorded {bodies} bodies per world, scene {self.info.scene!r} now has "
                                 f"{self.model.body_count // worlds}")
        self._index = 0

    def reset(self, seed: int) -> Frame:
        self._index = 0
        return self.frames[0]

    def step(self) -> Frame:
        self._index = (self._index + 1) % len(self.frames)
        return self.frames[self._index]
