"""The newest checkpoint of a training run, played while the run trains.

``CheckpointFollower`` watches a run's ``checkpoints/`` folder (``model_<iteration>.pt``, as the
train CLI writes them) and loads the newest readable one into a policy's actors. Looking is cheap
and happens at most every ``poll_s`` seconds, between steps; a file found is read and checked then
(a checkpoint still being written, or damaged, fails its checksum and is skipped with a one-line
status), but its weights go into the actors only at an episode boundary (``swap``), so that an
episode is played by one policy from start to end.
"""

from __future__ import annotations

import re
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from torch import nn

from symdex.learning.checkpoint import CheckpointError
from symdex.learning.vec_env import SubtaskSpec
from symdex.policy import Policy, load_actors, load_policy

CHECKPOINT = re.compile(r"model_(\d+)\.pt")


def checkpoints(folder: Path) -> list[tuple[int, Path]]:
    """The ``model_<iteration>.pt`` files of ``folder``, newest (highest iteration) first."""
    found = [(int(match.group(1)), path) for path in folder.glob("model_*.pt")
             if (match := CHECKPOINT.fullmatch(path.name))]
    return sorted(found, reverse=True)


class CheckpointFollower:
    """Loads the newest checkpoint of ``folder`` into ``actors`` (subtask name -> network built for
    ``subtasks``, the streams of the runner the actors belong to)."""

    def __init__(self, folder: str | Path, subtasks: Sequence[SubtaskSpec], actors: Mapping[str, nn.Module],
                 poll_s: float = 3.0) -> None:
        self.folder = Path(folder)
        self.subtasks = subtasks
        self.actors = actors
        self.poll_s = poll_s
        self.iteration: int | None = None  # the checkpoint in the actors; None before the first
        self.stage: int | None = None  # its curriculum stage
        self.status = f"waiting for the first checkpoint in `{self.folder}`"
        self._pending: tuple[int, Policy] | None = None
        self._current: Policy | None = None
        self._skipped: dict[Path, tuple[int, int]] = {}  # a file that failed -> (size, mtime) it failed at
        self._polled = -float("inf")

    @property
    def playing(self) -> str:
        """What the actors hold, for the page and recordings ("" before the first checkpoint)."""
        return "" if self.iteration is None else f"{self.folder / f'model_{self.iteration}.pt'} (iteration " \
                                                 f"{self.iteration})"

    def poll(self) -> None:
        """Look for a checkpoint newer than the one playing (and the one waiting), if ``poll_s`` passed."""
        now = time.monotonic()
        if now - self._polled < self.poll_s:
            return
        self._polled = now
        newest_known = max(-1 if self.iteration is None else self.iteration, self._pending[0] if self._pending else -1)
        skipped: list[str] = []
        for iteration, path in checkpoints(self.folder):
            if iteration <= newest_known:
                break
            try:
                stat = path.stat()
            except OSError:  # removed since the listing (a run's cleanup)
                continue
            if self._skipped.get(path) == (stat.st_size, stat.st_mtime_ns):
                continue  # failed as it is now; a rewrite changes its size or time and is read again
            try:
                policy = load_policy(str(path))
            except CheckpointError as error:
                self._skipped[path] = (stat.st_size, stat.st_mtime_ns)
                skipped.append(f"skipped `{path.name}`: {error}")
                continue
            self._pending = (iteration, policy)
            self.status = "; ".join([*skipped, f"`{path.name}` read; it plays from the next episode"])
            return
        if skipped:
            self.status = "; ".join(skipped) + ("; waiting for the first checkpoint" if self.iteration is None else "")

    def swap(self) -> bool:
        """At an episode boundary: put the waiting checkpoint into the actors. True if it did."""
        if self._pending is None:
            return False
        iteration, policy = self._pending
        self._pending = None
        try:
            load_actors(policy, self.subtasks, self.actors)
        except CheckpointError as error:
            if self._current is not None:  # a subtask's actor may have loaded before another's failed
                load_actors(self._current, self.subtasks, self.actors)
            self.status = f"skipped `model_{iteration}.pt`: {error}"
            return False
        self._current = policy
        self.iteration, self.stage = iteration, policy.stage
        self.status = f"playing the newest checkpoint, iteration {iteration} (stage {policy.stage})"
        return True
