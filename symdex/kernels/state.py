"""What every task kernel reads of the simulation and of the scene's symmetry, passed as structs.

``Simulation.view()`` fills a ``SimView`` once: the state arrays it points at are the same buffers
after every policy step (see ``Simulation.simulate``), so the view, like a captured CUDA graph,
stays valid for the simulation's lifetime. ``TaskEnv.group_view`` is the ``GroupView`` of the
env's group: how each element acts, looked up by the element a world's episode started from
(``TaskEnv.element``).
"""

import warp as wp


@wp.struct
class SimView:
    body_q: wp.array(dtype=wp.transform)  # (worlds * bodies,)
    body_qd: wp.array(dtype=wp.spatial_vector)
    joint_q: wp.array(dtype=float)  # (worlds * coordinates,)
    joint_qd: wp.array(dtype=float)  # (worlds * dofs,)
    joint_target_q: wp.array(dtype=float)  # PD targets, indexed like joint_q
    joint_ke: wp.array(dtype=float)  # PD gains, indexed like joint_qd
    joint_kd: wp.array(dtype=float)
    coord_index: wp.array2d(dtype=int)  # (worlds, robot dofs) -> index into joint_q
    dof_index: wp.array2d(dtype=int)  # (worlds, robot dofs) -> index into joint_qd
    joint_lower: wp.array(dtype=float)  # (robot dofs,)
    joint_upper: wp.array(dtype=float)
    bodies_per_world: int
    agent_dofs: int  # one arm's dofs: the arm's joints first, then its hand's
    arm_dofs: int


@wp.struct
class GroupView:
    """Each group element's action, indexed by element g (0: the identity)."""

    rotation: wp.array(dtype=wp.mat33)  # (order,): Q_g on space (positions, forces)
    det: wp.array(dtype=float)  # (order,): det Q_g, -1 for a reflection (transform_quat reads it)
    # (order, robot dofs): the joint representation, (g . q)[j] = joint_sign[g, j] * q[joint_perm[g, j]]
    joint_perm: wp.array2d(dtype=int)
    joint_sign: wp.array2d(dtype=float)
    agent_perm: wp.array2d(dtype=int)  # (order, agents): g hands subtask k to arm agent_perm[g, k]
    # The group's order when the worlds form orbits (world |G| i + g starts as g . world |G| i, see
    # EnvConfig.orbit), else 0.
    orbit: int
