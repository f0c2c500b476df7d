"""The symmetry derived from the authored model: signs, FK equivariance, dynamics equivariance."""

import dataclasses

import numpy as np
import pytest
from conftest import random_joint_vectors

from symdex.groups import C4, Representation, SignedPerm, quarter_turn_z
from symdex.sim.symmetry import SymmetryError, derive_symmetry
from symdex.sim.symmetry import rotation_matrices as quat_to_matrix

# The release's joint representation (arm joints 1, 4, 6 and the index/middle/ring abduction joints
# flip), written in our per-finger joint order: joint1..6, if1..4, mf1..4, pf1..4, th1..4.
RELEASE_ARM_SIGNS = [-1, 1, 1, -1, 1, -1]
RELEASE_HAND_SIGNS = [-1, 1, 1, 1] * 3 + [1, 1, 1, 1]


def test_derived_c2_joint_representation_matches_the_release(tabletop_symmetry):
    rep = tabletop_symmetry.joints(1)
    expected_sign = (RELEASE_ARM_SIGNS + RELEASE_HAND_SIGNS) * 2
    assert list(rep.sign) == expected_sign
    assert list(rep.perm) == list(range(22, 44)) + list(range(22))  # the arms swap
    assert tabletop_symmetry.agent_perm == (1, 0)


def test_derived_c4_representation_rotates_the_arms(four_arm_symmetry):
    rep = four_arm_symmetry.joints(1)
    assert four_arm_symmetry.agent_perm == (1, 2, 3, 0)
    assert set(rep.sign) == {1.0}  # identical right-handed arms: a turn changes no joint's sense


def fk_errors(sim, symmetry, q, g):
    """Max position and rotation error between FK(rho(g) q) and g . FK(q), world by world."""
    n = sim.num_worlds
    half = n // 2
    rep, qmat = symmetry.joints(g), symmetry.r3(g).matrix()
    image, local = np.arange(sim.bodies_per_world), np.repeat(np.eye(3)[None], sim.bodies_per_world, 0)
    for _ in range(g):  # compose the generator's body map g times
        local = np.einsum("bij,bjk->bik", local, symmetry.body_local[image])
        image = symmetry.body_image[image]
    sim.reset(np.ones(n, bool), np.concatenate([q, rep.apply(q)]))
    poses = sim.body_poses()
    p, p_img = poses[:half, :, :3].astype(np.float64), poses[half:, image, :3].astype(np.float64)
    r, r_img = quat_to_matrix(poses[:half, :, 3:]), quat_to_matrix(poses[half:, image, 3:])
    pos_err = np.abs(np.einsum("ij,wbj->wbi", qmat, p) - p_img).max()
    predicted = np.einsum("ij,wbjk,bkl->wbil", qmat, r, local)
    # Angle of the residual rotation, robust near identity: |R1^T R2 - I| ~ angle.
    rot_err = np.abs(np.einsum("wbji,wbjk->wbik", predicted, r_img) - np.eye(3)).max()
    return pos_err, rot_err


def test_fk_equivariance_c2(tabletop, tabletop_symmetry):
    errors = [fk_errors(tabletop, tabletop_symmetry, random_joint_vectors(tabletop, 1, seed), 1) for seed in range(16)]
    pos, rot = np.max(errors, axis=0)
    assert pos < 1e-5 and rot < 1e-5, f"FK mirror error {pos:.2e} m / {rot:.2e} rad"


@pytest.mark.parametrize("g", [1, 2, 3])
def test_fk_equivariance_c4(four_arm, four_arm_symmetry, g):
    errors = [fk_errors(four_arm, four_arm_symmetry, random_joint_vectors(four_arm, 2, seed), g) for seed in range(4)]
    pos, rot = np.max(errors, axis=0)
    assert pos < 1e-5 and rot < 1e-5, f"FK C4 error (g={g}) {pos:.2e} m / {rot:.2e} rad"


def test_fk_check_detects_a_wrong_representation(tabletop, tabletop_symmetry):
    """A sign error in the joint map must show up as a large FK error (the check can fail)."""
    rep = tabletop_symmetry.joints
    wrong = Representation(rep.group, SignedPerm(rep(1).perm, (1.0,) * rep.dim))
    broken = dataclasses.replace(tabletop_symmetry, joints=wrong)
    pos, _ = fk_errors(tabletop, broken, random_joint_vectors(tabletop, 1, 99), 1)
    assert pos > 1e-2


def test_derivation_rejects_a_transformation_that_is_not_a_symmetry(tabletop):
    with pytest.raises(SymmetryError, match="has no image"):
        derive_symmetry(tabletop, C4, quarter_turn_z())


# Measured on Warp CPU (float32): after 20 policy steps (120 physics steps) with random actions the
# mirrored trajectories agree to ~1e-7 rad in q and ~2e-5 rad/s in qd; the residue is float32
# round-off in MuJoCo's solver, which is not bitwise symmetric. The tolerances leave a 50-100x margin.
DYNAMICS_Q_TOL = 1e-5
DYNAMICS_QD_TOL = 1e-3


def test_dynamics_equivariance_c2(tabletop, tabletop_symmetry):
    sim, rep = tabletop, tabletop_symmetry.joints(1)
    rng = np.random.default_rng(7)
    lower, upper = sim.joint_limits()
    q0 = np.clip(sim.default_q + rng.normal(0.0, 0.2, sim.robot_dofs), lower, upper)[None]
    qd0 = rng.normal(0.0, 0.3, (1, sim.robot_dofs))
    sim.reset(np.ones(2, bool), np.concatenate([q0, rep.apply(q0)]), np.concatenate([qd0, rep.apply(qd0)]))
    q_err = qd_err = 0.0
    moved = 0.0
    for _ in range(20):
        a = rng.uniform(-1.0, 1.0, (1, sim.robot_dofs))
        sim.step(np.concatenate([a, rep.apply(a)]))
        q, qd = sim.robot_q(), sim.robot_qd()
        q_err = max(q_err, np.abs(rep.apply(q[:1]) - q[1:]).max())
        qd_err = max(qd_err, np.abs(rep.apply(qd[:1]) - qd[1:]).max())
        moved = max(moved, np.abs(q[0] - q0[0]).max())
    assert moved > 0.1, "the arms must actually move for the check to mean anything"
    assert q_err < DYNAMICS_Q_TOL and qd_err < DYNAMICS_QD_TOL, f"q {q_err:.2e} rad, qd {qd_err:.2e} rad/s"
