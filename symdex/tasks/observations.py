"""Observation layouts: named terms whose kinds fix how the symmetry group acts on them."""

from __future__ import annotations

from dataclasses import dataclass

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
