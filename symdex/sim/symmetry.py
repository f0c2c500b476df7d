"""Derive the group's action on a simulated scene from the model itself.

The joint-space representation is not written down: it is read off the authored geometry. At the
zero configuration every joint has a world anchor and axis. A symmetry Q of R^3 (the xz mirror for
C2, a quarter turn for C4) maps a rotation of angle theta about axis a to a rotation of the same
angle about det(Q) Q a; the joint whose anchor and axis line match that image is the joint's
partner, and the sign is the agreement of the two axes. The result is then a checked signed
permutation of the robots' dofs, plus the pairing of bodies and the constant local frame change
``m_b`` with R_{g.b}(g.q) = Q R_b(q) m_b that the FK-equivariance tests verify.
"""

from __future__ import annotations

from dataclasses import dataclass

import newton
import numpy as np
import warp as wp

from ..groups import CyclicGroup, Representation, SignedPerm, rotation_rep
from .simulation import Simulation

MATCH_TOLERANCE = 1e-5  # metres / unit-vector error when pairing joints; float32 model data


class SymmetryError(ValueError):
    """The scene is not symmetric under the requested group action."""


@dataclass(frozen=True)
class SceneSymmetry:
    group: CyclicGroup
    r3: Representation  # positions and velocities: p -> Q p
    rotation: Representation  # row-major flattened rotation matrices: R -> Q R Q^T
    joints: Representation  # the robots' concatenated dofs (the action and joint-state space)
    agent_perm: tuple[int, ...]  # generator: robot i's image is robot agent_perm[i]
    body_image: np.ndarray  # (bodies per world,) generator image of each body
    body_local: np.ndarray  # (bodies per world, 3, 3) m_b with R_{image}(g.q) = Q R_b(q) m_b


def rotation_matrices(quaternions: np.ndarray) -> np.ndarray:
    """(..., 3, 3) float64 rotations of (..., 4) quaternions (x, y, z, w), normalised first."""
    q = np.asarray(quaternions, dtype=np.float64)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def zero_configuration_frames(sim: Simulation) -> tuple[np.ndarray, np.ndarray]:
    """World poses (positions, rotation matrices) of world 0's bodies at joint_q = 0."""
    model = sim.model
    state = model.state()
    q = wp.zeros_like(model.joint_q)
    q_np = model.joint_q.numpy()
    # Free joints keep their authored pose; only the robots' joint angles are zeroed.
    free = np.ones(q_np.shape, dtype=bool)
    free[sim._robot_coords.ravel()] = False
    q.assign(np.where(free, q_np, 0.0))
    newton.eval_fk(model, q, model.joint_qd, state)
    body_q = state.body_q.numpy()[: sim.bodies_per_world]
    return body_q[:, :3].astype(np.float64), rotation_matrices(body_q[:, 3:])


def _joint_frames(sim: Simulation, positions: np.ndarray, rotations: np.ndarray):
    model = sim.model
    count = len(sim.world_joint_labels)
    parent = model.joint_parent.numpy()[:count]
    child = model.joint_child.numpy()[:count]
    x_p = model.joint_X_p.numpy()[:count].astype(np.float64)
    joint_type = model.joint_type.numpy()[:count]
    qd_start = model.joint_qd_start.numpy()[:count]
    axes = model.joint_axis.numpy().astype(np.float64)
    anchors, world_axes = [], []
    for j in range(count):
        rp = rotations[parent[j]] if parent[j] >= 0 else np.eye(3)
        pp = positions[parent[j]] if parent[j] >= 0 else np.zeros(3)
        anchors.append(pp + rp @ x_p[j, :3])
        if joint_type[j] == int(newton.JointType.REVOLUTE):
            world_axes.append(rp @ rotation_matrices(x_p[j, 3:]) @ axes[qd_start[j]])
        else:
            world_axes.append(None)
    return np.asarray(anchors), world_axes, child, joint_type


def derive_symmetry(sim: Simulation, group: CyclicGroup, r3: Representation) -> SceneSymmetry:
    """The action of ``group``'s generator on the scene, found by matching the model's geometry."""
    q_mat = r3(1).matrix()
    det = float(np.linalg.det(q_mat))
    positions, rotations = zero_configuration_frames(sim)
    anchors, axes, child, joint_type = _joint_frames(sim, positions, rotations)
    robot_joints = {}  # joint index within a world -> robot dof index
    for robot in sim.robots:
        for k, path in enumerate(robot.info.joint_paths):
            robot_joints[sim.world_joint_labels.index(path)] = robot.dof_offset + k
    labels = [label.rsplit("/", 1)[-1] for label in sim.world_joint_labels]
    robot_body = {b: i for i, r in enumerate(sim.robots) for b in r.link_bodies}

    image_joint = {}
    for j in range(len(labels)):
        if child[j] not in robot_body:
            continue
        best, best_err = -1, np.inf
        for k in range(len(labels)):
            if joint_type[k] != joint_type[j] or child[k] not in robot_body:
                continue
            err = np.linalg.norm(q_mat @ anchors[j] - anchors[k])
            err += np.linalg.norm(q_mat @ positions[child[j]] - positions[child[k]])
            if axes[j] is not None:
                err += 1.0 - abs(float(np.dot(det * q_mat @ axes[j], axes[k])))
            if err < best_err:
                best, best_err = k, err
        if best_err > MATCH_TOLERANCE:
            raise SymmetryError(
                f"joint {labels[j]} has no image under {r3.name}: the closest joint {labels[best]} is off by "
                f"{best_err:.2e} (tolerance {MATCH_TOLERANCE:g})"
            )
        if labels[best].split("_", 1)[-1] != labels[j].split("_", 1)[-1]:
            raise SymmetryError(f"joint {labels[j]} maps onto {labels[best]}, a joint of another name")
        image_joint[j] = best

    n = sim.robot_dofs
    perm, sign = [0] * n, [1.0] * n
    for j, k in image_joint.items():
        if j not in robot_joints:
            continue
        s = float(np.dot(det * q_mat @ axes[j], axes[k]))
        perm[robot_joints[k]] = robot_joints[j]
        sign[robot_joints[k]] = float(np.sign(s))
    joints = Representation(group, SignedPerm(tuple(perm), tuple(sign)), "joints")

    body_image = np.arange(sim.bodies_per_world)
    for j, k in image_joint.items():
        body_image[child[j]] = child[k]
    body_local = np.stack([rotations[b].T @ q_mat.T @ rotations[body_image[b]] for b in range(sim.bodies_per_world)])
    # Authored frames are mirrored or turned exactly, so m_b is a signed permutation; float32 poses
    # only blur it, and rounding restores the exact map the tests compare against.
    exact = np.round(body_local)
    off = np.abs(body_local - exact).max(axis=(1, 2))
    if off.max() > 1e-4:
        bad = int(off.argmax())
        raise SymmetryError(f"body {sim.world_body_labels[bad]}: its image's frame is not a signed axis permutation "
                            f"of the transformed frame (off by {off[bad]:.2e})")
    agent_perm = tuple(robot_body[int(body_image[r.link_bodies[0]])] for r in sim.robots)
    return SceneSymmetry(group, r3, rotation_rep(r3), joints, agent_perm, body_image, exact)


def agent_joint_representation(symmetry: SceneSymmetry, agent_dofs: int) -> Representation:
    """The action on one agent's own joint vector, seen by whichever agent holds a subtask.

    Agent a's joints in state s become agent g(a)'s joints in g.s, with the signs of g(a)'s block
    of the scene representation. That is one 22-D signed representation only if every block maps
    joint j onto joint j with the same signs, which is checked here.
    """
    gen = symmetry.joints(1)
    blocks = len(symmetry.agent_perm)
    signs = None
    for a in range(blocks):
        target = symmetry.agent_perm[a]
        for j in range(agent_dofs):
            if gen.perm[target * agent_dofs + j] != a * agent_dofs + j:
                raise SymmetryError(f"joint {j} of agent {a} does not map onto joint {j} of agent {target}")
        block = gen.sign[target * agent_dofs:(target + 1) * agent_dofs]
        if signs is not None and block != signs:
            raise SymmetryError("agents' joint signs differ: no single per-agent joint representation")
        signs = block
    return Representation(symmetry.group, SignedPerm(tuple(range(agent_dofs)), tuple(signs)), "agent_joints")
