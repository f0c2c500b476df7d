"""The simulation arrays every task kernel reads, passed as one struct.

``Simulation.view()`` fills a ``SimView`` once: the state arrays it points at are the same buffers
after every policy step (see ``Simulation.simulate``), so the view, like a captured CUDA graph,
stays valid for the simulation's lifetime.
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
