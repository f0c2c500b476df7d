"""Finite symmetry groups and their signed-permutation representations.

Every representation SYMDEX needs (joint space, R^3 under a reflection or a quarter turn, flattened
rotation matrices, agent permutations, regular representations for hidden layers) is a signed
permutation: ``(rho(g) x)[i] = sign[i] * x[perm[i]]``. Keeping them in that form makes applying
them an index-select and a multiply, exact in floating point, and keeps composition closed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class SignedPerm:
    """The linear map ``x -> sign * x[perm]`` on R^n."""

    perm: tuple[int, ...]
    sign: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.perm) != len(self.sign):
            raise ValueError(f"perm has {len(self.perm)} entries but sign has {len(self.sign)}")
        if sorted(self.perm) != list(range(len(self.perm))):
            raise ValueError(f"perm {self.perm} is not a permutation of 0..{len(self.perm) - 1}")
        if any(s not in (1.0, -1.0) for s in self.sign):
            raise ValueError(f"signs must be +1 or -1, got {self.sign}")

    @property
    def dim(self) -> int:
        return len(self.perm)

    @staticmethod
    def identity(n: int) -> SignedPerm:
        return SignedPerm(tuple(range(n)), (1.0,) * n)

    @staticmethod
    def from_matrix(matrix: np.ndarray, atol: float = 1e-9) -> SignedPerm:
        """Recognise a signed permutation matrix; raise if the matrix is anything else."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.ndim != 2 or m.shape[0] != m.shape[1]:
            raise ValueError(f"expected a square matrix, got shape {m.shape}")
        perm, sign = [], []
        for row in m:
            nonzero = np.flatnonzero(np.abs(row) > atol)
            if len(nonzero) != 1 or abs(abs(row[nonzero[0]]) - 1.0) > atol:
                raise ValueError(f"row {row.tolist()} is not a signed unit vector")
            perm.append(int(nonzero[0]))
            sign.append(float(np.sign(row[nonzero[0]])))
        return SignedPerm(tuple(perm), tuple(sign))

    def matrix(self) -> np.ndarray:
        m = np.zeros((self.dim, self.dim))
        m[np.arange(self.dim), self.perm] = self.sign
        return m

    def apply(self, x, axis: int = -1):
        """Apply to a NumPy array or torch tensor along ``axis``."""
        index = list(self.perm)
        if isinstance(x, np.ndarray):
            shape = [1] * x.ndim
            shape[axis] = self.dim
            return np.take(x, index, axis=axis) * np.asarray(self.sign, dtype=x.dtype).reshape(shape)
        import torch

        idx = torch.as_tensor(index, device=x.device)
        sign = torch.as_tensor(self.sign, dtype=x.dtype, device=x.device)
        shape = [1] * x.dim()
        shape[axis] = self.dim
        return torch.index_select(x, axis % x.dim(), idx) * sign.reshape(shape)

    def compose(self, other: SignedPerm) -> SignedPerm:
        """``self o other``: first ``other``, then ``self``."""
        if other.dim != self.dim:
            raise ValueError(f"cannot compose maps of dimension {self.dim} and {other.dim}")
        perm = tuple(other.perm[p] for p in self.perm)
        sign = tuple(s * other.sign[p] for s, p in zip(self.sign, self.perm))
        return SignedPerm(perm, sign)

    def inverse(self) -> SignedPerm:
        perm = [0] * self.dim
        sign = [1.0] * self.dim
        for i, (p, s) in enumerate(zip(self.perm, self.sign)):
            perm[p] = i
            sign[p] = s
        return SignedPerm(tuple(perm), tuple(sign))

    def direct_sum(self, other: SignedPerm) -> SignedPerm:
        shifted = tuple(p + self.dim for p in other.perm)
        return SignedPerm(self.perm + shifted, self.sign + other.sign)

    def kron(self, other: SignedPerm) -> SignedPerm:
        """The Kronecker product, e.g. ``kron(Q, Q)`` acts on row-major vec(R) as R -> Q R Q^T."""
        perm, sign = [], []
        for i in range(self.dim):
            for j in range(other.dim):
                perm.append(self.perm[i] * other.dim + other.perm[j])
                sign.append(self.sign[i] * other.sign[j])
        return SignedPerm(tuple(perm), tuple(sign))


class CyclicGroup:
    """C_n = {r^0, ..., r^(n-1)}; element k is r^k. C2 is the bilateral reflection group."""

    def __init__(self, order: int) -> None:
        if order < 1:
            raise ValueError(f"group order must be positive, got {order}")
        self.order = order
        self.name = f"C{order}"

    @property
    def elements(self) -> range:
        return range(self.order)

    @property
    def element_names(self) -> tuple[str, ...]:
        """What reports call the elements (the start a world's episode is transformed by): C2's
        are the untransformed and the mirror image, "original" and "mirrored"; a larger group's
        "element_0" (the identity) to "element_<n-1>"."""
        if self.order == 2:
            return ("original", "mirrored")
        return tuple(f"element_{g}" for g in self.elements)

    def multiply(self, a: int, b: int) -> int:
        return (a + b) % self.order

    def inverse(self, a: int) -> int:
        return (-a) % self.order

    def __eq__(self, other: object) -> bool:
        return isinstance(other, CyclicGroup) and other.order == self.order

    def __hash__(self) -> int:
        return hash(("cyclic", self.order))

    def __repr__(self) -> str:
        return self.name


C2 = CyclicGroup(2)
C4 = CyclicGroup(4)


class Representation:
    """A homomorphism from a finite group to signed permutations of R^dim.

    Built from the image of the generator: rho(r^k) = rho(r)^k. ``validate`` checks that the
    generator's image has an order dividing the group order, which is what makes it a homomorphism.
    """

    def __init__(self, group: CyclicGroup, generator: SignedPerm, name: str = "") -> None:
        self.group = group
        self.name = name
        images = [SignedPerm.identity(generator.dim)]
        for _ in range(1, group.order):
            images.append(generator.compose(images[-1]))
        self.images: tuple[SignedPerm, ...] = tuple(images)
        if generator.compose(images[-1]) != images[0]:
            raise ValueError(
                f"representation {name!r}: the generator's image does not have order dividing "
                f"{group.order}, so it is not a representation of {group}"
            )

    @property
    def dim(self) -> int:
        return self.images[0].dim

    def __call__(self, g: int) -> SignedPerm:
        return self.images[g % self.group.order]

    def apply(self, g: int, x, axis: int = -1):
        return self(g).apply(x, axis=axis)

    def matrices(self) -> np.ndarray:
        return np.stack([p.matrix() for p in self.images])

    def direct_sum(self, *others: Representation, name: str = "") -> Representation:
        generator = self(1)
        for other in others:
            if other.group != self.group:
                raise ValueError(f"cannot sum representations of {self.group} and {other.group}")
            generator = generator.direct_sum(other(1))
        return Representation(self.group, generator, name or "+".join([self.name] + [o.name for o in others]))

    def kron(self, other: Representation, name: str = "") -> Representation:
        return Representation(self.group, self(1).kron(other(1)), name or f"{self.name}x{other.name}")

    def __repr__(self) -> str:
        return f"Representation({self.name!r}, {self.group}, dim={self.dim})"


def trivial(group: CyclicGroup, dim: int = 1) -> Representation:
    return Representation(group, SignedPerm.identity(dim), "trivial")


def regular(group: CyclicGroup) -> Representation:
    """The regular representation: the group permuting its own elements (r^k -> r^(k+1))."""
    n = group.order
    return Representation(group, SignedPerm(tuple((i - 1) % n for i in range(n)), (1.0,) * n), "regular")


def direct_sum(reps: Sequence[Representation], name: str = "") -> Representation:
    if not reps:
        raise ValueError("direct_sum needs at least one representation")
    return reps[0].direct_sum(*reps[1:], name=name)


def mirror_xz(group: CyclicGroup = C2) -> Representation:
    """Reflection through the environment's xz-plane, p -> H p with H = diag(1, -1, 1)."""
    if group.order != 2:
        raise ValueError("the xz mirror generates C2")
    return Representation(group, SignedPerm((0, 1, 2), (1.0, -1.0, 1.0)), "R3_mirror")


def quarter_turn_z(group: CyclicGroup = C4) -> Representation:
    """A 90 degree rotation about the world z-axis, (x, y, z) -> (-y, x, z)."""
    if group.order != 4:
        raise ValueError("the quarter turn generates C4")
    return Representation(group, SignedPerm((1, 0, 2), (-1.0, 1.0, 1.0)), "R3_quarter_turn")


def rotation_rep(r3: Representation) -> Representation:
    """How a body's orientation (a row-major flattened 3x3 rotation, 9-D) transforms when space is
    moved by Q. A turn carries the body along, R -> Q R (a quarter-turned arm's palm is Q R_palm); a
    reflection would make Q R improper, so the image of a body is also mirrored in its own frame,
    R -> Q R Q^T (the authored mirrored arm's palm, and every mirror-symmetric object)."""
    generator = r3(1)
    if round(float(np.linalg.det(generator.matrix()))) < 0:
        return r3.kron(r3, name=f"SO3({r3.name})")
    return Representation(r3.group, generator.kron(SignedPerm.identity(3)), f"SO3({r3.name})")


def block_permutation(group: CyclicGroup, block_perm: Sequence[int], block: Representation) -> Representation:
    """Blocks of ``block`` (one per agent), permuted by the generator and transformed by ``block``.

    Output block ``i`` of rho(r) x is ``block(r) x[block_perm[i]]``: agent ``i`` receives the
    transformed state of agent ``block_perm[i]``.
    """
    d = block.dim
    gen = block(1)
    perm, sign = [], []
    for src in block_perm:
        perm.extend(src * d + p for p in gen.perm)
        sign.extend(gen.sign)
    return Representation(group, SignedPerm(tuple(perm), tuple(sign)), f"agents({block.name})")


def axial(r3: Representation) -> Representation:
    """Pseudovectors (angular velocity, torque): v -> det(Q) Q v, so a mirror also flips their sense."""
    images = []
    for g in r3.group.elements:
        det = round(float(np.linalg.det(r3(g).matrix())))
        images.append(SignedPerm(r3(g).perm, tuple(det * s for s in r3(g).sign)))
    return Representation(r3.group, images[1 % r3.group.order], f"axial({r3.name})")
