"""Reward terms declared once: a task's table of named terms and weights.

A task's kernel module declares its ``RewardTable`` beside the kernel that computes the terms. From
that one table come the task's rewards config (one typed field per term, the table's weights as
defaults: the TOML keys), the weights array the kernel multiplies by, the kernel's column of each
term, and the names under which the terms are logged (``reward/<subtask>/<term>``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..kernels.randomization import MAX_STAGE


@dataclass(frozen=True)
class Penalty:
    """A penalty weight that grows geometrically from ``start`` (stage 0) to ``end`` (last stage)."""

    start: float
    end: float

    def at(self, stage: int) -> float:
        if self.start == 0.0 or self.end == 0.0 or (self.start > 0) != (self.end > 0):
            return self.start + (self.end - self.start) * stage / MAX_STAGE
        return self.start * (self.end / self.start) ** (stage / MAX_STAGE)


@dataclass(frozen=True)
class RewardTerm:
    """One weighted term: ``weight`` per policy step, or a ``Penalty`` that follows the curriculum;
    paid to the subtasks named in ``subtasks`` only (None: to every subtask)."""

    name: str
    weight: float | Penalty
    subtasks: tuple[str, ...] | None = None


class RewardTable:
    """The ordered terms of one task; the order is the kernel's column order."""

    def __init__(self, *terms: RewardTerm) -> None:
        names = [t.name for t in terms]
        if len(set(names)) != len(names):
            raise ValueError(f"reward terms must have distinct names, got {names}")
        self.terms = terms
        self.names = tuple(names)
        self.vector = wp.types.vector(length=len(terms), dtype=float)

    def columns(self, *names: str) -> tuple[int, ...]:
        """The kernel's column constants, for every term in table order (named, so that a kernel
        module that unpacks them in another order fails at import)."""
        if names != self.names:
            raise ValueError(f"columns asked for {names}, the table's terms are {self.names}")
        return tuple(wp.constant(i) for i in range(len(names)))

    def config_class(self, name: str, doc: str) -> type:
        """The task's ``rewards`` config: a dataclass with one field per term (a float or a
        Penalty, the table's weight as default)."""
        fields = []
        for term in self.terms:
            kind = Penalty if isinstance(term.weight, Penalty) else float
            fields.append((term.name, kind, dataclasses.field(default=term.weight)))
        cls = dataclasses.make_dataclass(name, fields)
        cls.__doc__ = doc
        return cls

    def weights(self, rewards, stage: int, subtask_names: tuple[str, ...]) -> np.ndarray:
        """(subtasks, terms): each subtask's weights at curriculum ``stage`` in column order, from a
        ``config_class`` instance; 0 where a term is not paid to a subtask."""
        unknown = sorted({s for t in self.terms for s in t.subtasks or ()} - set(subtask_names))
        if unknown:
            raise ValueError(f"reward terms name subtasks {unknown}; the task's are {subtask_names}")
        out = np.zeros((len(subtask_names), len(self.terms)), dtype=np.float32)
        for column, term in enumerate(self.terms):
            weight = getattr(rewards, term.name)
            value = weight.at(stage) if isinstance(weight, Penalty) else float(weight)
            for row, name in enumerate(subtask_names):
                if term.subtasks is None or name in term.subtasks:
                    out[row, column] = value
        return out
