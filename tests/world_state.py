"""Writing a chosen state into every world of a task env (the kernel references' inputs), and the
rotation helpers those references share."""

import numpy as np


def angle(a, b):
    """The angle (rad) between two rotation matrices."""
    return np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))


def random_quat(rng):
    """A uniformly random unit quaternion (x, y, z, w)."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def matrix_to_quat(r):
    """x, y, z, w of a proper rotation matrix turned less than a half turn (the w > 0 branch)."""
    w = np.sqrt(max(1e-12, 1 + np.trace(r))) / 2
    return np.array([(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w])


def yaw_quat(yaw):
    """The quaternion (x, y, z, w) of a turn by ``yaw`` about the vertical."""
    return [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]


def write_worlds(env, q, joint_q, element=None, actions=None):
    """Start every world at rest from ``joint_q`` (the simulation's joint coordinates, the objects
    already written into it) with the robots at ``q`` and commanded to hold it; ``element``: each
    world's group element, its subtasks held by the arms that element says; ``actions``: the last
    actions the observations show. Then forward kinematics."""
    sim, n = env.sim, env.num_envs
    joint_q[sim._robot_coords] = q
    sim.state_0.joint_q.assign(joint_q)
    sim.state_0.joint_qd.zero_()
    sim.control.joint_target_q.assign(joint_q)
    sim.command.assign(q.astype(np.float32))
    if element is not None:
        env.element.assign(np.asarray(element, np.int32))
        env.subtask_agent_wp.assign(env.group_view.agent_perm.numpy()[np.asarray(element)])
    if actions is not None:
        env.last_actions.assign(actions.astype(np.float32))
    sim._reset_q.assign(q.astype(np.float32))
    sim._reset_qd.zero_()
    sim._reset_mask.assign(np.append(np.ones(n, bool), False))
    sim.reset_device()
