"""Relative joint-position actions: per-joint scale, limit-clamped accumulator, EMA on the target."""

import warp as wp


@wp.kernel
def relative_joint_targets(
    actions: wp.array2d(dtype=float),  # (worlds, robot dofs), policy output
    scale: wp.array(dtype=float),  # (robot dofs,) rad per step at |a| = 1
    lower: wp.array(dtype=float),  # (robot dofs,)
    upper: wp.array(dtype=float),
    alpha: float,
    action_clip: float,
    coord_index: wp.array2d(dtype=int),  # (worlds, robot dofs) -> Newton joint coordinate
    command: wp.array2d(dtype=float),  # accumulated command, clamped to the limits
    joint_target_q: wp.array(dtype=float),
):
    w, j = wp.tid()
    a = wp.clamp(actions[w, j], -action_clip, action_clip)
    # Clamping the accumulator keeps it from winding up past a limit, where the release's version
    # would need as many steps back before the joint moved again.
    c = wp.clamp(command[w, j] + scale[j] * a, lower[j], upper[j])
    command[w, j] = c
    k = coord_index[w, j]
    joint_target_q[k] = alpha * c + (1.0 - alpha) * joint_target_q[k]


@wp.kernel
def reset_robot_joints(
    reset_mask: wp.array(dtype=bool),  # (worlds,)
    q: wp.array2d(dtype=float),  # (worlds, robot dofs) new positions for the masked worlds
    qd: wp.array2d(dtype=float),
    lower: wp.array(dtype=float),
    upper: wp.array(dtype=float),
    coord_index: wp.array2d(dtype=int),
    dof_index: wp.array2d(dtype=int),
    command: wp.array2d(dtype=float),
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
    joint_target_q: wp.array(dtype=float),
):
    w, j = wp.tid()
    if not reset_mask[w]:
        return
    k = coord_index[w, j]
    qj = wp.clamp(q[w, j], lower[j], upper[j])
    joint_q[k] = qj
    joint_target_q[k] = qj
    joint_qd[dof_index[w, j]] = qd[w, j]
    command[w, j] = qj


@wp.kernel
def articulation_mask_from_worlds(
    world_mask: wp.array(dtype=bool), articulation_world: wp.array(dtype=int), out: wp.array(dtype=bool)
):
    i = wp.tid()
    w = articulation_world[i]
    out[i] = w >= 0 and world_mask[w]
