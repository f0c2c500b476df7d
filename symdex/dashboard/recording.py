"""Rollouts saved to ``.npz`` and played back without a simulation.

A file holds, per frame, the body poses of every shown world and the readouts (step, episode,
mirror errors and where they are worst, plotted values, subtask assignment, episode ends), plus
what is needed to draw them again: the scene (its geometry is rebuilt from the USD, no solver is
made), the group's action on positions, the time step, the title, what drove the worlds (action
mode, checkpoint) and the subtasks' robots. Arrays: ``body_q`` (T, worlds, bodies, 7) float32,
``step`` and ``episode`` (T,), ``mirror`` (T, 2) (joints rad, bodies m), ``body_errors`` (T,
worlds, bodies) float32, ``worst`` (T, 2) str (joint, body), ``curves`` (T, series) with NaN where a
frame has no value, ``assignment`` and ``ended`` (T,) str, ``holders`` (T, worlds, subtasks) int
(-1 without a task), ``policy`` (T,) str (the checkpoint that acted, for a rollout following a
training run), ``targets`` (T, worlds, targets, 3) float32 (the task's target points, named in
``meta``); ``meta`` is JSON naming the format and the series. Version 2 files (without the last
two) still load.
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from symdex.dashboard.frames import Frame, MirrorError, SourceInfo
from symdex.groups import CyclicGroup, Representation, SignedPerm

FORMAT = "symdex-rollout"
VERSION = 3
READABLE = (2, VERSION)


class RecordingError(ValueError):
    """A file is not a rollout recording this version can read."""


# How a zip archive cut short (a full disk, a copy stopped) or overwritten in part fails to read.
DAMAGED = (zipfile.BadZipFile, zlib.error, EOFError)


def save_recording(path: str | Path, info: SourceInfo, frames: Sequence[Frame], action_mode: str = "") -> Path:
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
            "r3_name": info.r3.name, "series": series, "subtasks": list(info.subtasks),
            "robot_bodies": [list(bodies) for bodies in info.robot_bodies], "policy": info.policy,
            "action_mode": action_mode, "targets": list(info.targets)}
    worlds = frames[0].body_q.shape[0]
    no_holders = np.full((worlds, len(info.subtasks)), -1)
    path = Path(path)
    with path.open("wb") as out:  # a file object, so numpy does not append its own suffix
        np.savez_compressed(
            out, meta=np.array(json.dumps(meta)),
            body_q=np.stack([f.body_q for f in frames]).astype(np.float32),
            step=np.array([f.step for f in frames]), episode=np.array([f.episode for f in frames]),
            mirror=np.array([[f.mirror.joints, f.mirror.bodies] for f in frames]),
            body_errors=np.stack([f.mirror.body_errors for f in frames]).astype(np.float32),
            worst=np.array([[f.mirror.worst_joint, f.mirror.worst_body] for f in frames]).reshape(len(frames), 2),
            curves=curves, assignment=np.array([f.assignment for f in frames]),
            ended=np.array([f.ended for f in frames]),
            holders=np.stack([no_holders if f.holders is None else f.holders for f in frames]),
            policy=np.array([f.policy for f in frames]),
            targets=np.stack([np.zeros((worlds, len(info.targets), 3)) if f.targets is None else f.targets
                              for f in frames]).astype(np.float32))
    return path


def load_recording(path: str | Path) -> tuple[SourceInfo, list[Frame], str]:
    """The recording's source description, its frames and the action mode it was made with."""
    if not Path(path).is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
        meta = json.loads(str(data["meta"]))
    except DAMAGED as error:
        raise RecordingError(f"{path}: a damaged recording ({error})") from error
    except (OSError, ValueError, KeyError) as error:
        # numpy's reasons (pickled data, a missing key of an archive) advise on numpy, not on the file.
        raise RecordingError(f"{path} is not a rollout recording (the .npz the dashboard's Save recording "
                             "writes)") from error
    if meta.get("format") != FORMAT or meta.get("version") not in READABLE:
        raise RecordingError(f"{path}: format {meta.get('format')!r} v{meta.get('version')}, "
                             f"this reader takes {FORMAT!r} v{' and v'.join(map(str, READABLE))}")
    perm, sign = meta["r3"]
    r3 = Representation(CyclicGroup(meta["group_order"]), SignedPerm(tuple(perm), tuple(sign)), meta["r3_name"])
    info = SourceInfo(scene=meta["scene"], r3=r3, dt=meta["dt"], title=meta["title"],
                      subtasks=tuple(meta["subtasks"]), robot_bodies=tuple(map(tuple, meta["robot_bodies"])),
                      policy=meta["policy"], targets=tuple(meta.get("targets", ())))
    series = [tuple(key) for key in meta["series"]]
    try:
        arrays = {name: data[name] for name in ("step", "episode", "body_q", "mirror", "body_errors", "worst",
                                                "curves", "assignment", "ended", "holders")}
        steps = len(arrays["step"])
        arrays["policy"] = data["policy"] if meta["version"] >= 3 else np.full(steps, "")
        arrays["targets"] = data["targets"] if meta["version"] >= 3 else np.zeros((steps, 0, 0, 3), np.float32)
    except (*DAMAGED, OSError, ValueError, KeyError) as error:
        raise RecordingError(f"{path}: a damaged recording ({error})") from error
    frames = []
    for t in range(len(arrays["step"])):
        curves: dict[str, dict[str, float]] = {}
        for (plot, label), value in zip(series, arrays["curves"][t]):
            if not np.isnan(value):
                curves.setdefault(plot, {})[label] = float(value)
        joints, bodies = arrays["mirror"][t]
        worst_joint, worst_body = arrays["worst"][t]
        holders = arrays["holders"][t]
        frames.append(Frame(
            step=int(arrays["step"][t]), episode=int(arrays["episode"][t]), body_q=arrays["body_q"][t],
            mirror=MirrorError(float(joints), float(bodies), str(worst_joint), str(worst_body),
                               arrays["body_errors"][t]),
            curves=curves, assignment=str(arrays["assignment"][t]),
            holders=holders if holders.size and holders.min() >= 0 else None, ended=str(arrays["ended"][t]),
            policy=str(arrays["policy"][t]), targets=arrays["targets"][t] if info.targets else None))
    return info, frames, str(meta["action_mode"])


class ReplaySource:
    """Plays a recording's frames in order, from the first again after the last."""

    def __init__(self, path: str | Path, recording: tuple[SourceInfo, list[Frame], str] | None = None,
                 device: str = "cpu") -> None:
        """``recording``: ``load_recording(path)``, if read already."""
        from symdex.sim.simulation import build_model  # Newton: seconds to import, which reading a file does not need

        self.info, self.frames, self.action_mode = recording or load_recording(path)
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
