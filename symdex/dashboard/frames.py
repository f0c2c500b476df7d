"""What the dashboard shows, without the simulation: the frames of a rollout and the sources yielding them.

A ``RolloutSource`` is a Newton model whose world g holds the trajectory started from g.s0 (world 0
from s0 itself), advanced one policy step per ``step()``; each step yields a ``Frame``. These types
import no simulator, so that what only reads recordings or checks a command line stays quick to
start (``symdex.dashboard.rollout`` has the simulated sources).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from symdex.groups import Representation

if TYPE_CHECKING:
    import newton

_POWERS = {0: "", 1: "g·", 2: "g²·", 3: "g³·"}


def world_labels(order: int) -> tuple[str, ...]:
    """``s0, g·s0, g²·s0, ...``: what world g of a symmetric rollout started from."""
    return tuple(f"{_POWERS.get(g, f'g^{g}·')}s0" for g in range(order))


@dataclass(frozen=True, eq=False)
class MirrorError:
    """How far world g is from g applied to world 0, maximised over g > 0, and where."""

    joints: float  # rad: max |q_g - rho(g) q_0| over joints
    bodies: float  # m: max |p_{g, image^g(b)} - Q^g p_{0, b}| over bodies and coordinates
    worst_joint: str  # the joint where ``joints`` is attained, and its world ("" where no joint differs)
    worst_body: str  # the body where ``bodies`` is attained, and its world
    body_errors: np.ndarray  # (worlds, bodies) float32: each body's distance (max over coordinates) from its
    # place predicted from world 0; a body of world 0 gets the largest over its images


@dataclass(frozen=True)
class Frame:
    """One shown instant of a rollout."""

    step: int  # policy steps since the last reset(seed); 0 right after it
    episode: int  # episodes finished since the last reset(seed)
    body_q: np.ndarray  # (worlds, bodies, 7) float32: position and quaternion (x, y, z, w)
    mirror: MirrorError
    curves: Mapping[str, Mapping[str, float]]  # plot title -> series label -> value at this step
    assignment: str  # markdown: which arm holds which subtask (or why there are none)
    holders: np.ndarray | None = None  # (worlds, subtasks) int: the robot holding each subtask; None without a task
    ended: str = ""  # why the episode ended at this step, per world ("" while it runs)
    policy: str = ""  # the checkpoint whose policy chose this step's action, where it changes during a rollout
    targets: np.ndarray | None = None  # (worlds, len(SourceInfo.targets), 3) float: the task's target points


@dataclass(frozen=True)
class SourceInfo:
    scene: str
    r3: Representation  # the group acting on positions; world g is shown rotated/mirrored by r3(g)
    dt: float  # seconds of simulated time per step
    title: str  # markdown describing what is shown
    subtasks: tuple[str, ...] = ()  # the task's subtask names ("" for a bare scene)
    robot_bodies: tuple[tuple[int, ...], ...] = ()  # per robot, its bodies' indices within a world
    policy: str = ""  # what drives the worlds beyond the action mode (the checkpoint's path), if anything
    targets: tuple[str, ...] = ()  # the task's target points' names (symdex.tasks.base.Targets), "<subtask>/..."
    name: str = ""  # what the page's tab is titled after (a task's name); the scene's where empty


class RolloutSource(Protocol):
    """What the dashboard shows; see the module docstring."""

    info: SourceInfo
    model: newton.Model  # one world per group element

    def reset(self, seed: int) -> Frame: ...

    def step(self) -> Frame: ...


@runtime_checkable
class RecordedRollout(RolloutSource, Protocol):
    """A source whose every frame is known up front (a recording), so the timeline holds them all."""

    frames: list[Frame]


@runtime_checkable
class LiveRollout(RolloutSource, Protocol):
    """A simulated source: the seed picks s0, and the actions can be switched."""

    action_modes: tuple[str, ...]
    action_mode: str  # the one in use (from the last reset on)

    def set_action_mode(self, mode: str) -> None:
        """Use ``mode`` (one of ``action_modes``) from the next reset on."""
        ...
