"""Observation layouts: named terms whose kinds fix how the symmetry group acts on them, and the
column of each term that a task's observation kernel writes it at.

A task's kernel module declares its layouts beside its observation kernel and makes a column
struct from them (``column_struct``): one field per term, named as the term. ``TaskEnv`` fills one
such struct per subtask from that subtask's layouts and the arm's joint count (``subtask_columns``),
so the kernel writes ``columns[k].box_position`` and never computes an offset: reordering a layout,
or a joint count that changes the width of the "joints" terms, moves the writes with it. A name the
kernel writes that no layout has fails when the kernel is compiled; a term it leaves unwritten, or
one it writes at an offset of its own, fails the task contract (tests/test_task_contract.py).
"""

from __future__ import annotations

import keyword
from collections.abc import Sequence
from dataclasses import dataclass

import warp as wp

from ..groups import Representation, axial, direct_sum, rotation_rep, trivial

KIND_DIMS = {"position": 3, "velocity": 3, "angular_velocity": 3, "rotation": 9, "scalar": 1}


@dataclass(frozen=True)
class ObsTerm:
    """One block of an observation vector.

    ``kind`` is "position"/"velocity" (p -> Q p), "angular_velocity" (w -> det(Q) Q w),
    "rotation" (row-major R -> Q R Q^T), "joints" (the agent joint representation) or "scalar"
    (invariant).
    """

    name: str
    kind: str
    dim: int = 0

    def __post_init__(self) -> None:
        if self.kind not in KIND_DIMS and self.kind != "joints":
            raise ValueError(f"observation term {self.name!r}: unknown kind {self.kind!r}")
        if self.kind in KIND_DIMS and self.dim not in (0, KIND_DIMS[self.kind]):
            raise ValueError(f"observation term {self.name!r}: a {self.kind} has {KIND_DIMS[self.kind]} entries")


@dataclass(frozen=True)
class ObsLayout:
    terms: tuple[ObsTerm, ...]

    def __post_init__(self) -> None:
        names = [t.name for t in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"observation terms must have distinct names, got {names}")

    def dims(self, joint_dim: int) -> list[int]:
        return [joint_dim if t.kind == "joints" else (t.dim or KIND_DIMS[t.kind]) for t in self.terms]

    def dim(self, joint_dim: int) -> int:
        return sum(self.dims(joint_dim))

    def offsets(self, joint_dim: int) -> dict[str, slice]:
        out, start = {}, 0
        for term, d in zip(self.terms, self.dims(joint_dim)):
            out[term.name] = slice(start, start + d)
            start += d
        return out

    def starts(self, joint_dim: int) -> dict[str, int]:
        return {name: columns.start for name, columns in self.offsets(joint_dim).items()}

    def representation(self, r3: Representation, joints: Representation) -> Representation:
        by_kind = {"position": r3, "velocity": r3, "angular_velocity": axial(r3), "rotation": rotation_rep(r3),
                   "scalar": trivial(r3.group), "joints": joints}
        return direct_sum([by_kind[t.kind] for t in self.terms], name="obs")


# The centre of the palm's grasping face (its collision box's +x face), in the palm frame: where a
# palm-to-frame alignment term measures the palm from. The hand's, so every task's.
PALM_SURFACE_POINT = (0.0111, 0.0, -0.0475)

# What symdex.kernels.terms.write_arm_block writes, first in every task's observation, and the
# arm's last action (write_arm_actions).
ARM_TERMS = (
    ObsTerm("palm_position", "position"), ObsTerm("palm_rotation", "rotation"),
    ObsTerm("joint_position", "joints"), ObsTerm("joint_velocity", "joints"),
)
LAST_ACTION = ObsTerm("last_action", "joints")


# The column struct's fields besides the terms': where a subtask's policy columns end (the critic's
# row starts with them) and where its critic columns end.
ROW_ENDS = ("policy_end", "critic_end")
ABSENT = wp.constant(-1)  # the column of a term that the subtask's layouts do not have


def column_struct(name: str, module: str, *layouts: ObsLayout):
    """A ``wp.struct`` named ``name`` (in the Warp module ``module``, the kernel's) with an int field
    per term of ``layouts`` (each term's first column), and ``ROW_ENDS``."""
    kinds: dict[str, str] = {}
    for layout in layouts:
        for term in layout.terms:
            if not term.name.isidentifier() or keyword.iskeyword(term.name) or term.name in ROW_ENDS:
                raise ValueError(f"observation term {term.name!r} cannot name a column: it must be an identifier "
                                 f"other than {ROW_ENDS}")
            if kinds.setdefault(term.name, term.kind) != term.kind:
                raise ValueError(f"observation term {term.name!r} is a {kinds[term.name]} in one layout and a "
                                 f"{term.kind} in another")
    fields = {field: int for field in (*kinds, *ROW_ENDS)}
    cls = type(name, (), {"__annotations__": fields, "__module__": module, "__qualname__": name,
                          "__doc__": f"The columns of the terms of {name.removesuffix('Columns') or name}'s "
                                     f"observations, per subtask ({ABSENT}: not in its layouts)."})
    return wp.struct(cls)


def subtask_columns(struct, layouts: Sequence[tuple[ObsLayout, ObsLayout]], joint_dim: int, device) -> wp.array:
    """One ``struct`` per subtask, from its (policy, critic) layouts: its terms' first columns in
    the critic row, whose first terms are the policy's (the kernel copies them there)."""
    rows = []
    for policy, critic in layouts:
        if critic.terms[:len(policy.terms)] != policy.terms:
            raise ValueError(f"a critic layout must start with its policy's terms {[t.name for t in policy.terms]}, "
                             f"got {[t.name for t in critic.terms]}")
        starts = critic.starts(joint_dim)
        unknown = sorted(set(starts) - set(struct.vars))
        if unknown:
            raise ValueError(f"observation terms {unknown} have no column in {struct.key}")
        row = struct()
        for field in set(struct.vars) - set(ROW_ENDS):
            setattr(row, field, starts.get(field, ABSENT))
        row.policy_end, row.critic_end = policy.dim(joint_dim), critic.dim(joint_dim)
        rows.append(row)
    return wp.array(rows, dtype=struct, device=device)
