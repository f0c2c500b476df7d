"""The frames of a rollout since its last reset, and which one is on show.

A live rollout can only be simulated forwards, so the timeline is a history of what it showed:
seeking, stepping back and playing back move a cursor over the stored frames, and only a step
forward from the newest frame runs the simulation. Frames are consecutive policy steps, so a
frame's place in the list is its step minus the first frame's.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from symdex.dashboard.frames import Frame

MEASURES = {"bodies [m]": "bodies", "joints [rad]": "joints"}
"""The mirror errors a threshold can be put on: label -> ``MirrorError`` field."""


class Timeline:
    """At most ``capacity`` frames (the oldest are dropped) and the index of the one on show."""

    def __init__(self, capacity: int = 20_000) -> None:
        self.capacity = capacity
        self.frames: list[Frame] = []
        self.index = 0
        self.episode_ends: list[int] = []  # the steps at which an episode ended (its frame counts it finished)

    def restart(self, frames: Iterable[Frame] = ()) -> None:
        self.frames = list(frames)[-self.capacity:]
        self.index = 0
        self.episode_ends = [b.step for a, b in zip(self.frames, self.frames[1:]) if b.episode != a.episode]

    def append(self, frame: Frame) -> None:
        """Add the newest frame and show it."""
        if len(self.frames) >= self.capacity:
            # Dropping a tenth at a time, not one per step: deleting from a list's front is O(length).
            del self.frames[: max(1, self.capacity // 10)]
            self.episode_ends = [step for step in self.episode_ends if step > self.frames[0].step]
        if self.frames and frame.episode != self.frames[-1].episode:
            self.episode_ends.append(frame.step)
        self.frames.append(frame)
        self.index = len(self.frames) - 1

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def frame(self) -> Frame:
        return self.frames[self.index]

    @property
    def at_newest(self) -> bool:
        return self.index == len(self.frames) - 1

    @property
    def first_step(self) -> int:
        return self.frames[0].step

    @property
    def last_step(self) -> int:
        return self.frames[-1].step

    def seek(self, step: int) -> Frame:
        """Show the frame of ``step``, or the nearest stored one."""
        self.index = int(np.clip(step - self.first_step, 0, len(self.frames) - 1))
        return self.frame

    def errors(self, measure: str) -> np.ndarray:
        """The mirror error ``measure`` (a ``MEASURES`` value) of every frame."""
        return np.array([getattr(f.mirror, measure) for f in self.frames])

    def first_above(self, threshold: float, measure: str) -> Frame | None:
        """The earliest stored frame whose error ``measure`` exceeds ``threshold``."""
        above = np.flatnonzero(self.errors(measure) > threshold)
        return self.frames[above[0]] if len(above) else None

    def worst(self, measure: str) -> Frame:
        return self.frames[int(self.errors(measure).argmax())]
