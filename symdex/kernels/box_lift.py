"""Box-lift kernels: per-subtask observations, reward terms, success and termination.

Every kernel reads Newton's state arrays (body_q, body_qd, joint_q, joint_qd) and the contact
sensor directly. Subtask ``k`` of world ``w`` is observed and rewarded from the arm that holds it,
``subtask_agent[w, k]``; written that way, the same code is correct in mirrored worlds.
"""

import warp as wp

from .geometry import body_position, body_rotation, normalized_joint, rotation_angle, write_mat33, write_vec3
from .randomization import STREAM_OBSERVATION_NOISE, stage_fraction, world_rng

# Reward term columns, in the order of BOX_LIFT_TERMS in symdex.tasks.box_lift.
TERM_PALM_DISTANCE = 0
TERM_PALM_ROTATION = 1
TERM_PROGRESS = 2
TERM_BOX_ROTATION = 3
TERM_ARM_CONTACT = 4
TERM_ENERGY = 5
TERM_SUCCESS = 6
NUM_TERMS = 7
TermVector = wp.types.vector(length=NUM_TERMS, dtype=float)


@wp.struct
class BoxLiftLayout:
    """Indices and constants the kernels share (world-local body indices, per-agent frames)."""

    bodies_per_world: int
    box_body: int
    palm_body: wp.array(dtype=int)  # (agents,)
    side_sign: wp.array(dtype=float)  # (agents,): -1 for the arm at y < 0, which faces the box's -y side
    approach: wp.array(dtype=wp.mat33)  # (agents,): target palm orientation in the box frame
    palm_point: wp.vec3  # centre of the palm's grasping face, in the palm frame
    half_length: float  # the box's half extent between the palms (box y)
    grasp_x: float  # box x of the grasp point (the grasping face's target centre; -x is towards the bases)
    agent_dofs: int
    arm_dofs: int
    goal: wp.vec3


@wp.func
def side_frame(layout: BoxLiftLayout, body_q: wp.array(dtype=wp.transform), base: int, agent: int):
    box_p = body_position(body_q, base + layout.box_body)
    box_r = body_rotation(body_q, base + layout.box_body)
    point = box_p + box_r * wp.vec3(layout.grasp_x, layout.side_sign[agent] * layout.half_length, 0.0)
    return point, box_r * layout.approach[agent]


@wp.func
def palm_contact_point(layout: BoxLiftLayout, body_q: wp.array(dtype=wp.transform), base: int, agent: int) -> wp.vec3:
    palm = base + layout.palm_body[agent]
    return body_position(body_q, palm) + body_rotation(body_q, palm) * layout.palm_point


@wp.kernel
def box_lift_observations(
    layout: BoxLiftLayout,
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
    coord_index: wp.array2d(dtype=int),
    dof_index: wp.array2d(dtype=int),
    joint_lower: wp.array(dtype=float),
    joint_upper: wp.array(dtype=float),
    subtask_agent: wp.array2d(dtype=int),
    last_actions: wp.array2d(dtype=float),
    object_params: wp.array2d(dtype=float),  # (worlds, 2): mass, friction
    noise_seed: int,
    noise_counter: wp.array(dtype=int),
    stage: wp.array(dtype=int),  # observation noise widens with the curriculum, none at stage 0
    object_noise_max: float,  # uniform half-width on the box position at the last stage [m]
    joint_noise_max: float,  # standard deviation on joint positions at the last stage [rad]
    clip: float,
    obs: wp.array2d(dtype=float),  # (subtasks * worlds, obs dim), row k * worlds + w
    critic: wp.array2d(dtype=float),  # (subtasks * worlds, critic dim)
):
    w, k = wp.tid()
    num_worlds = subtask_agent.shape[0]
    row = k * num_worlds + w
    agent = subtask_agent[w, k]
    other = 1 - agent
    base = w * layout.bodies_per_world
    rng = world_rng(noise_seed, noise_counter, w, STREAM_OBSERVATION_NOISE + k, 0)
    noise_scale = stage_fraction(stage[0])
    object_noise = object_noise_max * noise_scale
    joint_noise = joint_noise_max * noise_scale

    palm = base + layout.palm_body[agent]
    box = base + layout.box_body
    box_p = body_position(body_q, box) + object_noise * wp.vec3(
        2.0 * wp.randf(rng) - 1.0, 2.0 * wp.randf(rng) - 1.0, 2.0 * wp.randf(rng) - 1.0)
    side_p, side_r = side_frame(layout, body_q, base, agent)

    c = write_vec3(obs, row, 0, body_position(body_q, palm))
    c = write_mat33(obs, row, c, body_rotation(body_q, palm))
    first = agent * layout.agent_dofs
    for j in range(layout.agent_dofs):
        d = first + j
        q = joint_q[coord_index[w, d]] + joint_noise * wp.randn(rng)
        obs[row, c + j] = normalized_joint(q, joint_lower[d], joint_upper[d])
        obs[row, c + layout.agent_dofs + j] = joint_qd[dof_index[w, d]]
    c = c + 2 * layout.agent_dofs
    c = write_vec3(obs, row, c, box_p)
    c = write_mat33(obs, row, c, body_rotation(body_q, box))
    c = write_vec3(obs, row, c, side_p)
    c = write_mat33(obs, row, c, side_r)
    obs[row, c] = layout.half_length
    c = c + 1
    for j in range(layout.agent_dofs):
        obs[row, c + j] = last_actions[w, first + j]
    c = c + layout.agent_dofs
    for i in range(c):
        obs[row, i] = wp.clamp(obs[row, i], -clip, clip)
        critic[row, i] = obs[row, i]

    # Privileged: the box's twist, the other palm and the sampled physics. No elapsed time: time-outs
    # are bootstrapped with V(final observation), which at a time no stored sample has would be
    # the critic's guess.
    twist = body_qd[box]
    cc = write_vec3(critic, row, c, wp.spatial_top(twist))
    cc = write_vec3(critic, row, cc, wp.spatial_bottom(twist))
    other_palm = base + layout.palm_body[other]
    cc = write_vec3(critic, row, cc, body_position(body_q, other_palm))
    cc = write_mat33(critic, row, cc, body_rotation(body_q, other_palm))
    critic[row, cc] = object_params[w, 0]
    critic[row, cc + 1] = object_params[w, 1]
    for i in range(c, cc + 2):
        critic[row, i] = wp.clamp(critic[row, i], -clip, clip)


@wp.func
def palm_alignment(layout: BoxLiftLayout, body_q: wp.array(dtype=wp.transform), base: int, agent: int):
    """Distance from the palm's grasping face to its grasp point on the box, and angle to the target palm frame."""
    side_p, side_r = side_frame(layout, body_q, base, agent)
    distance = wp.length(palm_contact_point(layout, body_q, base, agent) - side_p)
    return distance, rotation_angle(body_rotation(body_q, base + layout.palm_body[agent]), side_r)


@wp.func
def palms_aligned(layout: BoxLiftLayout, body_q: wp.array(dtype=wp.transform), base: int, agent: int,
                  align_distance: float, align_angle: float) -> bool:
    distance, angle = palm_alignment(layout, body_q, base, agent)
    return distance < align_distance and angle < align_angle


@wp.kernel
def box_lift_success(
    layout: BoxLiftLayout,
    body_q: wp.array(dtype=wp.transform),
    goal_tolerance: float,
    goal_angle_tolerance: float,
    align_distance: float,
    align_angle: float,
    hold_steps: int,
    drop_height: float,
    episode_length: wp.array(dtype=int),
    max_episode_length: int,
    nonfinite: wp.array(dtype=bool),
    both_aligned: wp.array(dtype=bool),
    success_steps: wp.array(dtype=int),
    success: wp.array(dtype=bool),
    terminated: wp.array(dtype=bool),
    time_out: wp.array(dtype=bool),
):
    """A step counts towards success while the box is within the goal's position and orientation
    tolerances and both palms are aligned on its sides: held at the goal by the hands, not standing
    on its end there or resting on an arm."""
    w = wp.tid()
    base = w * layout.bodies_per_world
    box = base + layout.box_body
    box_p = body_position(body_q, box)
    aligned = palms_aligned(layout, body_q, base, 0, align_distance, align_angle) and palms_aligned(
        layout, body_q, base, 1, align_distance, align_angle)
    both_aligned[w] = aligned
    episode_length[w] = episode_length[w] + 1
    upright = rotation_angle(body_rotation(body_q, box), wp.identity(n=3, dtype=float)) < goal_angle_tolerance
    if aligned and upright and wp.length(box_p - layout.goal) < goal_tolerance:
        success_steps[w] = success_steps[w] + 1
    else:
        success_steps[w] = 0
    done_ok = success_steps[w] >= hold_steps
    success[w] = done_ok
    terminated[w] = done_ok or box_p[2] < drop_height or nonfinite[w]
    time_out[w] = (not terminated[w]) and episode_length[w] >= max_episode_length


@wp.kernel
def box_lift_rewards(
    layout: BoxLiftLayout,
    body_q: wp.array(dtype=wp.transform),
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
    coord_index: wp.array2d(dtype=int),
    dof_index: wp.array2d(dtype=int),
    joint_target_q: wp.array(dtype=float),
    joint_ke: wp.array(dtype=float),
    joint_kd: wp.array(dtype=float),
    link_force: wp.array(dtype=wp.vec3),  # contact sensor: (worlds * agents * links,)
    links_per_agent: int,
    contact_threshold: float,
    subtask_agent: wp.array2d(dtype=int),
    initial_box_p: wp.array(dtype=wp.vec3),
    success: wp.array(dtype=bool),
    both_aligned: wp.array(dtype=bool),  # from box_lift_success, this step
    weights: wp.array(dtype=float),  # (NUM_TERMS,), curriculum-scaled penalties included
    terms: wp.array3d(dtype=float),  # (worlds, subtasks, NUM_TERMS), weighted
    rewards: wp.array2d(dtype=float),  # (worlds, subtasks)
    palm_distances: wp.array2d(dtype=float),  # (worlds, subtasks), metres, for the task's log
    box_rise: wp.array(dtype=float),  # (worlds,), box height above its start, metres, for the log
):
    w, k = wp.tid()
    agent = subtask_agent[w, k]
    base = w * layout.bodies_per_world
    box = base + layout.box_body
    box_p = body_position(body_q, box)

    palm_distance, palm_angle = palm_alignment(layout, body_q, base, agent)
    palm_distances[w, k] = palm_distance
    if k == 0:
        box_rise[w] = box_p[2] - initial_box_p[w][2]
    # Progress and the box's orientation are paid only while both hands hold the box between them:
    # ungated, the orientation term pays most of its value for leaving an upright box alone.
    progress = float(0.0)
    box_orientation = float(0.0)
    if both_aligned[w]:
        progress = wp.max(wp.length(layout.goal - initial_box_p[w]) - wp.length(layout.goal - box_p), 0.0)
        box_orientation = 2.5 - rotation_angle(body_rotation(body_q, box), wp.identity(n=3, dtype=float))

    touching = float(0.0)
    first_link = (w * 2 + agent) * links_per_agent
    for i in range(links_per_agent):
        if wp.length(link_force[first_link + i]) > contact_threshold:
            touching = 1.0

    energy = float(0.0)
    for j in range(layout.arm_dofs, layout.agent_dofs):
        d = agent * layout.agent_dofs + j
        qi = coord_index[w, d]
        vi = dof_index[w, d]
        torque = joint_ke[vi] * (joint_target_q[qi] - joint_q[qi]) - joint_kd[vi] * joint_qd[vi]
        energy = energy + wp.abs(torque * joint_qd[vi])

    bonus = float(0.0)
    if success[w]:
        bonus = 1.0
    values = TermVector(-palm_distance, -palm_angle, progress, box_orientation, touching, energy, bonus)
    total = float(0.0)
    for t in range(NUM_TERMS):
        v = weights[t] * values[t]
        terms[w, k, t] = v
        total = total + v
    rewards[w, k] = total
