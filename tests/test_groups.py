"""Group axioms of every representation, and the signed-permutation algebra they rest on."""

import numpy as np
import pytest
import torch

from symdex.groups import (
    C2,
    C4,
    CyclicGroup,
    Representation,
    SignedPerm,
    block_permutation,
    direct_sum,
    mirror_xz,
    quarter_turn_z,
    regular,
    rotation_rep,
    trivial,
)


def assert_representation(rep: Representation) -> None:
    g = rep.group
    mats = rep.matrices()
    np.testing.assert_array_equal(mats[0], np.eye(rep.dim))
    for a in g.elements:
        np.testing.assert_array_equal(mats[g.inverse(a)], np.linalg.inv(mats[a]))
        assert rep(g.inverse(a)) == rep(a).inverse()
        for b in g.elements:
            np.testing.assert_array_equal(mats[a] @ mats[b], mats[g.multiply(a, b)])
            assert rep(a).compose(rep(b)) == rep(g.multiply(a, b))


def all_representations(tabletop_symmetry, four_arm_symmetry):
    joint_c2 = tabletop_symmetry.joints
    return [
        mirror_xz(), rotation_rep(mirror_xz()), quarter_turn_z(), rotation_rep(quarter_turn_z()),
        regular(C2), regular(C4), trivial(C2, 3), trivial(C4),
        joint_c2, four_arm_symmetry.joints, tabletop_symmetry.r3, four_arm_symmetry.rotation,
        block_permutation(C2, (1, 0), mirror_xz()), block_permutation(C4, (3, 0, 1, 2), rotation_rep(quarter_turn_z())),
        direct_sum([mirror_xz(), rotation_rep(mirror_xz()), joint_c2]),
    ]


def test_group_axioms_of_every_representation(tabletop_symmetry, four_arm_symmetry):
    for rep in all_representations(tabletop_symmetry, four_arm_symmetry):
        assert_representation(rep)


def test_signed_perm_matches_its_matrix_for_numpy_and_torch():
    rng = np.random.default_rng(0)
    p = SignedPerm(tuple(rng.permutation(7).tolist()), tuple(rng.choice([-1.0, 1.0], 7).tolist()))
    q = SignedPerm(tuple(rng.permutation(7).tolist()), tuple(rng.choice([-1.0, 1.0], 7).tolist()))
    x = rng.normal(size=(5, 7))
    np.testing.assert_allclose(p.apply(x), x @ p.matrix().T)
    np.testing.assert_allclose(p.compose(q).matrix(), p.matrix() @ q.matrix())
    np.testing.assert_allclose(p.inverse().matrix(), np.linalg.inv(p.matrix()))
    np.testing.assert_allclose(p.apply(torch.as_tensor(x)).numpy(), x @ p.matrix().T)
    np.testing.assert_allclose(p.apply(x.T, axis=0), (x @ p.matrix().T).T)
    assert SignedPerm.from_matrix(p.matrix()) == p


def test_rotation_representation_carries_turned_bodies_and_conjugates_mirrored_ones():
    """A quarter turn carries a body along (Q R, what the turned arms' forward kinematics give); the
    mirror conjugates (Q R Q^T: Q R alone would be improper)."""
    rng = np.random.default_rng(1)
    a = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    a *= np.linalg.det(a)
    for r3, image in ((mirror_xz(), lambda q: q @ a @ q.T), (quarter_turn_z(), lambda q: q @ a)):
        rep = rotation_rep(r3)
        for g in r3.group.elements:
            moved = rep(g).apply(a.reshape(-1)).reshape(3, 3)
            np.testing.assert_allclose(moved, image(r3(g).matrix()), atol=1e-12)
            assert np.isclose(np.linalg.det(moved), 1.0)


def test_quarter_turn_and_mirror_are_the_expected_matrices():
    np.testing.assert_array_equal(mirror_xz()(1).matrix(), np.diag([1.0, -1.0, 1.0]))
    np.testing.assert_array_equal(quarter_turn_z()(1).matrix(), [[0, -1, 0], [1, 0, 0], [0, 0, 1]])


def test_invalid_inputs_are_rejected():
    with pytest.raises(ValueError, match="not a representation"):
        Representation(C2, SignedPerm((1, 2, 0), (1.0, 1.0, 1.0)))  # order 3 cannot represent C2
    with pytest.raises(ValueError, match="not a permutation"):
        SignedPerm((0, 0), (1.0, 1.0))
    with pytest.raises(ValueError, match="signed unit"):
        SignedPerm.from_matrix(np.array([[0.5, 0.5], [0, 1.0]]))
    with pytest.raises(ValueError):
        mirror_xz(C4)
    with pytest.raises(ValueError):
        CyclicGroup(0)
    with pytest.raises(ValueError, match="cannot sum"):
        mirror_xz().direct_sum(quarter_turn_z())
