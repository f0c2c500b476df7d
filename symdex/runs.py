"""Run folders: where a training or distillation run writes, and which checkpoint continues one.

A new run gets a folder of its own under its experiment's, named by the time it started
(``runs/<config>/<date_time>``, as rsl_rl and Isaac Lab name theirs), so a command can be run
again and again; ``--log-dir`` names the run's folder itself. A folder holds one run, never two:
a new run in a folder that holds checkpoints is refused, and so is continuing a checkpoint in a
folder that holds another run's, or in its own run's folder from other than the newest (the later
ones would be overwritten). ``--resume PATH`` continues a run in its folder; ``--resume auto`` the
newest run of the experiment (or the ``--log-dir``'s) from its newest intact checkpoint, passing
over damaged ones with a note, and starts a new run where there is none. ``read_scalars`` reads
what a run logged (symdex.compare and symdex.grid read runs through it).
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .preflight import UsageError

STARTED = "%Y-%m-%d_%H-%M-%S"
STARTED_NAME = re.compile(r"(\d{4}-\d\d-\d\d_\d\d-\d\d-\d\d)(?:-(\d+))?")  # STARTED, then a count if taken
CHECKPOINT = re.compile(r"model_(\d+)\.pt")


def checkpoints_newest_first(folder: Path) -> list[Path]:
    """The ``model_<iteration>.pt`` files in ``folder``, highest iteration first."""
    found = [path for path in folder.glob("model_*.pt") if CHECKPOINT.fullmatch(path.name)]
    return sorted(found, key=checkpoint_iteration, reverse=True)


def newest_checkpoint(folder: Path) -> Path | None:
    """The ``model_<iteration>.pt`` with the highest iteration in ``folder`` (intact or not), or None."""
    found = checkpoints_newest_first(folder)
    return found[0] if found else None


@dataclass(frozen=True)
class Run:
    """Where a run writes and what it continues from. ``checkpoint``'s contents are ``state``;
    ``notes`` say what was passed over on the way (damaged checkpoints)."""

    folder: Path
    new_folder: bool  # a time-stamped folder no run has yet: ``create`` makes it, once the run is sure to start
    checkpoint: Path | None = None
    state: dict[str, Any] | None = None
    notes: tuple[str, ...] = ()

    def create(self) -> Path:
        """Make the run's folder (and return it). Raises ``UsageError`` if, for a new run, another
        one took the name since it was chosen."""
        try:
            self.folder.mkdir(parents=True, exist_ok=not self.new_folder)
        except FileExistsError:
            raise UsageError(f"{self.folder} was taken by a run started at the same time: start this one again, "
                             "or name its folder with --log-dir") from None
        return self.folder


def choose_run(experiment: Path, log_dir: str | None, resume: str | None) -> Run:
    """The run a command line asks for: a new one, ``resume`` "auto" or a checkpoint's path, in
    ``log_dir`` or else under ``experiment`` (see the module docstring). Reads the checkpoint it
    picks; raises ``UsageError`` for a folder the run cannot use and ``CheckpointError`` for a
    checkpoint that cannot be read."""
    if log_dir is not None:
        folder = Path(log_dir)
        if resume == "auto":
            return continue_newest(folder, new=Run(folder, new_folder=False))
        if resume is None:
            newest = newest_checkpoint(folder / "checkpoints")
            if newest is not None:
                raise UsageError(f"{folder} already holds a run ({newest.name}): --resume auto continues it; "
                                 "another --log-dir, or none (a new folder under the experiment's), starts a new run")
            return Run(folder, new_folder=False)
        return continue_from(Path(resume), folder, new_folder=False)
    fresh = Run(unused_folder(experiment), new_folder=True)
    if resume is None:
        return fresh
    if resume == "auto":
        runs = runs_newest_first(experiment)
        return continue_newest(runs[0], fresh) if runs else Run(
            fresh.folder, new_folder=True, notes=(f"no run in {experiment} yet: starting one",))
    path = Path(resume)
    if path.parent.name == "checkpoints":  # a run's: it continues there
        return continue_from(path, path.parent.parent, new_folder=False)
    return continue_from(path, fresh.folder, new_folder=True)


def unused_folder(experiment: Path) -> Path:
    """A new run's folder: named by the time, and by a count after it if another run of the
    experiment started in the same second."""
    started = time.strftime(STARTED)
    folder, count = experiment / started, 1
    while folder.exists():
        count += 1
        folder = experiment / f"{started}-{count}"
    return folder


def runs_newest_first(experiment: Path) -> list[Path]:
    """The time-stamped run folders in ``experiment``, the last started first."""
    started = [(match[1], int(match[2] or 1), path) for path in experiment.glob("*")
               if path.is_dir() and (match := STARTED_NAME.fullmatch(path.name))]
    return [path for *_, path in sorted(started, reverse=True)]


def continue_newest(folder: Path, new: Run) -> Run:
    """The run in ``folder`` from its newest intact checkpoint; ``new`` if it has none."""
    candidates = checkpoints_newest_first(folder / "checkpoints")
    if not candidates:
        return Run(new.folder, new.new_folder,
                   notes=(f"no checkpoint in {folder / 'checkpoints'}: starting a new run",))
    from .learning.checkpoint import CheckpointError, read_checkpoint

    damaged = []
    for path in candidates:
        try:
            state = read_checkpoint(str(path))
        except CheckpointError as error:
            damaged.append(str(error))
            continue
        return Run(folder, new_folder=False, checkpoint=path, state=state,
                   notes=tuple(f"passing over a damaged checkpoint: {reason}" for reason in damaged))
    more = f", and {len(damaged) - 1} older ones" if len(damaged) > 1 else ""
    raise UsageError(f"no checkpoint in {folder / 'checkpoints'} is intact ({damaged[0]}{more}): --resume PATH names "
                     "one to continue from, --log-dir DIR starts a new run")


def continue_from(path: Path, folder: Path, new_folder: bool) -> Run:
    """Checkpoint ``path`` continued in ``folder``, which must hold no other run's checkpoints."""
    from .learning.checkpoint import read_checkpoint

    state = read_checkpoint(str(path))
    held = checkpoints_newest_first(folder / "checkpoints")
    if held:
        own = path.resolve().parent == (folder / "checkpoints").resolve()
        if not own:
            raise UsageError(f"{folder} holds another run ({held[0].name}): continuing {path} there would mix the "
                             "two; --log-dir DIR continues it in a new folder")
        newer = [other.name for other in held if checkpoint_iteration(other) > checkpoint_iteration(path)]
        if newer:
            raise UsageError(f"{path} is not its run's newest checkpoint ({newer[0]} is): continuing it there would "
                             "overwrite the later ones; --log-dir DIR continues it in a new folder")
    return Run(folder, new_folder, checkpoint=path, state=state)


def checkpoint_iteration(path: Path) -> int:
    """The iteration in a checkpoint's name; -1 for a name the runner does not write."""
    match = CHECKPOINT.fullmatch(path.name)
    return int(match[1]) if match else -1


def read_scalars(folder: Path) -> dict[str, dict[int, float]]:
    """Every scalar of the event files in ``folder`` by tag and iteration; a later file (a resumed
    call) replaces an earlier one's iterations."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars: dict[str, dict[int, float]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*"), key=event_file_time):
        events = EventAccumulator(str(path), size_guidance={"scalars": 0})
        events.Reload()
        for tag in events.Tags()["scalars"]:
            scalars.setdefault(tag, {}).update({e.step: e.value for e in events.Scalars(tag)})
    return scalars


def event_file_time(path: Path) -> tuple[float, str]:
    """When an event file was created: the time its name carries (``events.out.tfevents.<unix
    time>.<host>...``), which copying between machines keeps, where a file's mtime may not."""
    stamp = path.name.removeprefix("events.out.tfevents.").split(".", 1)[0]
    return (float(stamp) if stamp.isdigit() else path.stat().st_mtime), path.name
