"""Box-lift kernels: per-subtask observations, success and termination, and the reward terms.

Subtask ``k`` of world ``w`` is observed and rewarded from the arm that holds it,
``subtask_agent[w, k]``; written that way, the same code is correct in mirrored worlds. The
simulation is read through ``SimView``, the building blocks come from ``symdex.kernels.terms``.
"""

import warp as wp

from ...kernels.geometry import body_position, body_rotation, rotation_angle, write_mat33, write_vec3
from ...kernels.state import SimView
from ...kernels.terms import (
    EpisodeEnd,
    ObservationNoise,
    any_link_contact,
    clip_columns,
    clip_policy_columns,
    end_step,
    frame_alignment,
    goal_progress,
    hand_joint_power,
    joint_noise,
    noise_rng,
    noisy_position,
    object_noise,
    write_arm_actions,
    write_arm_block,
)
from ..observations import ARM_TERMS, LAST_ACTION, ObsLayout, ObsTerm, column_struct
from ..rewards import Penalty, RewardTable, RewardTerm

POLICY = ObsLayout(ARM_TERMS + (
    ObsTerm("box_position", "position"), ObsTerm("box_rotation", "rotation"),
    ObsTerm("side_position", "position"), ObsTerm("side_rotation", "rotation"),
    ObsTerm("box_half_length", "scalar"), LAST_ACTION,
))
CRITIC = ObsLayout(POLICY.terms + (
    ObsTerm("box_linear_velocity", "velocity"), ObsTerm("box_angular_velocity", "angular_velocity"),
    ObsTerm("other_palm_position", "position"), ObsTerm("other_palm_rotation", "rotation"),
    ObsTerm("box_mass", "scalar"), ObsTerm("box_friction", "scalar"),
))
BoxLiftColumns = column_struct("BoxLiftColumns", __name__, POLICY, CRITIC)

# Weights per policy step. Palm distance/rotation, the gated box orientation and the bonus are the
# release's. Progress is 100 (the release: 20): once both palms are aligned, the gated orientation
# term pays ~10 a step for holding still, and at 20 the lift (0.116 m to the goal, 2.3 a step at
# most) was not worth the risk of losing it: on the H200 at 4096 worlds, 76 iterations from the same
# aligned policy ended at 0.00 success with 20, and at 1.00 (evaluation, stage 0) after 35 with 100
# (BENCHMARKS.md, 2026-12-16). The collision penalty starts at -1 (the release: -10), which under an
# untrained policy (mostly the wrist brushing the box) outweighs the reach term (0.3 per metre) and
# drives the palms away; both penalties ramp with the curriculum to the paper's final values (Table
# 5: collision -1000, energy -1e-3). The success bonus is 5000 (the release: 2000): the scripted hold
# is paid 17.8 a step, which a world holding the box at the goal unfinished (tilted past the 0.5 rad
# tolerance) keeps earning, and with the time-out bootstrapped that is worth 17.8 / (1 - 0.99) = 1780,
# about the bonus. Trained on, success fell from 0.81 to 0.45 at stage 6 with 2000 and rose to 0.99
# with 5000 (H100, from the same checkpoint; docs/results.md). tests/holding.py checks the margin.
REWARDS = RewardTable(
    RewardTerm("palm_distance", 0.3),  # x -(palm grasping face to its grasp point on the box side, m)
    RewardTerm("palm_rotation", 0.05),  # x -(palm frame to its target frame, rad)
    RewardTerm("progress", 100.0),  # x (nearer the goal than the box started, m), both palms aligned
    RewardTerm("box_rotation", 4.0),  # x (2.5 - box frame to upright, rad), both palms aligned
    RewardTerm("arm_contact", Penalty(-1.0, -1000.0)),  # x (1 if an arm link 1-5 touches anything)
    RewardTerm("energy", Penalty(-1e-6, -1e-3)),  # x (hand joints' power, W)
    RewardTerm("success", 5000.0),  # x (1 on the step the hold completes)
)
PALM_DISTANCE, PALM_ROTATION, PROGRESS, BOX_ROTATION, ARM_CONTACT, ENERGY, SUCCESS = REWARDS.columns(
    "palm_distance", "palm_rotation", "progress", "box_rotation", "arm_contact", "energy", "success")
TermValues = REWARDS.vector
NUM_TERMS = wp.constant(len(REWARDS.names))


@wp.struct
class BoxLiftLayout:
    """The task's constants (world-local body indices, per-agent frames)."""

    box_body: int
    palm_body: wp.array(dtype=int)  # (agents,)
    side_sign: wp.array(dtype=float)  # (agents,): -1 for the arm at y < 0, which faces the box's -y side
    approach: wp.array(dtype=wp.mat33)  # (agents,): target palm orientation in the box frame
    palm_point: wp.vec3  # centre of the palm's grasping face, in the palm frame
    half_length: float  # the box's half extent between the palms (box y)
    grasp_x: float  # box x of the grasp point (the grasping face's target centre; -x is towards the bases)
    goal: wp.vec3


@wp.func
def side_frame(layout: BoxLiftLayout, body_q: wp.array(dtype=wp.transform), base: int, agent: int):
    """The grasp point on the box side facing ``agent`` and the palm's target frame there."""
    box_p = body_position(body_q, base + layout.box_body)
    box_r = body_rotation(body_q, base + layout.box_body)
    point = box_p + box_r * wp.vec3(layout.grasp_x, layout.side_sign[agent] * layout.half_length, 0.0)
    return point, box_r * layout.approach[agent]


@wp.func
def palm_alignment(layout: BoxLiftLayout, body_q: wp.array(dtype=wp.transform), base: int, agent: int):
    """Distance from the palm's grasping face to its grasp point on the box, and angle to the target palm frame."""
    side_p, side_r = side_frame(layout, body_q, base, agent)
    palm = base + layout.palm_body[agent]
    palm_r = body_rotation(body_q, palm)
    return frame_alignment(body_position(body_q, palm) + palm_r * layout.palm_point, palm_r, side_p, side_r)


@wp.func
def palms_aligned(layout: BoxLiftLayout, body_q: wp.array(dtype=wp.transform), base: int, agent: int,
                  align_distance: float, align_angle: float) -> bool:
    distance, angle = palm_alignment(layout, body_q, base, agent)
    return distance < align_distance and angle < align_angle


@wp.kernel
def box_lift_observations(
    view: SimView,
    layout: BoxLiftLayout,
    subtask_agent: wp.array2d(dtype=int),
    last_actions: wp.array2d(dtype=float),
    object_params: wp.array2d(dtype=float),  # (worlds, 2): mass, friction
    observation: ObservationNoise,
    columns: wp.array(dtype=BoxLiftColumns),  # (subtasks,)
    obs: wp.array2d(dtype=float),  # (subtasks * worlds, obs dim), row k * worlds + w
    critic: wp.array2d(dtype=float),  # (subtasks * worlds, critic dim)
):
    w, k = wp.tid()
    num_worlds = subtask_agent.shape[0]
    row = k * num_worlds + w
    agent = subtask_agent[w, k]
    other = 1 - agent
    base = w * view.bodies_per_world
    body_q = view.body_q
    rng = noise_rng(observation, w, k)
    box = base + layout.box_body
    box_p, rng = noisy_position(body_position(body_q, box), object_noise(observation), rng)
    side_p, side_r = side_frame(layout, body_q, base, agent)

    cols = columns[k]
    write_arm_block(view, obs, row, cols.palm_position, cols.palm_rotation, cols.joint_position, cols.joint_velocity,
                    w, agent, layout.palm_body[agent], joint_noise(observation), rng)
    write_vec3(obs, row, cols.box_position, box_p)
    write_mat33(obs, row, cols.box_rotation, body_rotation(body_q, box))
    write_vec3(obs, row, cols.side_position, side_p)
    write_mat33(obs, row, cols.side_rotation, side_r)
    obs[row, cols.box_half_length] = layout.half_length
    write_arm_actions(last_actions, obs, row, cols.last_action, w, agent, view.agent_dofs)
    clip_policy_columns(obs, critic, row, cols.policy_end, observation.clip)

    # Privileged: the box's twist, the other palm and the sampled physics. No elapsed time: time-outs
    # are bootstrapped with V(final observation), which at a time no stored sample has would be
    # the critic's guess.
    twist = view.body_qd[box]
    write_vec3(critic, row, cols.box_linear_velocity, wp.spatial_top(twist))
    write_vec3(critic, row, cols.box_angular_velocity, wp.spatial_bottom(twist))
    other_palm = base + layout.palm_body[other]
    write_vec3(critic, row, cols.other_palm_position, body_position(body_q, other_palm))
    write_mat33(critic, row, cols.other_palm_rotation, body_rotation(body_q, other_palm))
    critic[row, cols.box_mass] = object_params[w, 0]
    critic[row, cols.box_friction] = object_params[w, 1]
    clip_columns(critic, row, cols.policy_end, cols.critic_end, observation.clip)


@wp.kernel
def box_lift_success(
    view: SimView,
    layout: BoxLiftLayout,
    goal_tolerance: float,
    goal_angle_tolerance: float,
    align_distance: float,
    align_angle: float,
    episode: EpisodeEnd,
    both_aligned: wp.array(dtype=bool),
):
    """A step counts towards success while the box is within the goal's position and orientation
    tolerances and both palms are aligned on its sides: held at the goal by the hands, not standing
    on its end there or resting on an arm."""
    w = wp.tid()
    base = w * view.bodies_per_world
    box = base + layout.box_body
    box_p = body_position(view.body_q, box)
    aligned = palms_aligned(layout, view.body_q, base, 0, align_distance, align_angle) and palms_aligned(
        layout, view.body_q, base, 1, align_distance, align_angle)
    both_aligned[w] = aligned
    upright = rotation_angle(body_rotation(view.body_q, box), wp.identity(n=3, dtype=float)) < goal_angle_tolerance
    end_step(episode, w, aligned and upright and wp.length(box_p - layout.goal) < goal_tolerance,
             box_p[2] < episode.drop_height)


@wp.kernel
def box_lift_rewards(
    view: SimView,
    layout: BoxLiftLayout,
    link_force: wp.array(dtype=wp.vec3),  # contact sensor: (worlds * agents * links,)
    links_per_agent: int,
    contact_threshold: float,
    subtask_agent: wp.array2d(dtype=int),
    initial_box_p: wp.array(dtype=wp.vec3),
    success: wp.array(dtype=bool),
    both_aligned: wp.array(dtype=bool),  # from box_lift_success, this step
    weights: wp.array2d(dtype=float),  # (subtasks, terms), curriculum-scaled penalties included
    terms: wp.array3d(dtype=float),  # (worlds, subtasks, terms), weighted
    rewards: wp.array2d(dtype=float),  # (worlds, subtasks)
    palm_distances: wp.array2d(dtype=float),  # (worlds, subtasks), metres, for the task's log
    box_rise: wp.array(dtype=float),  # (worlds,), box height above its start, metres, for the log
):
    w, k = wp.tid()
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    box = base + layout.box_body
    box_p = body_position(view.body_q, box)

    palm_distance, palm_angle = palm_alignment(layout, view.body_q, base, agent)
    palm_distances[w, k] = palm_distance
    if k == 0:
        box_rise[w] = box_p[2] - initial_box_p[w][2]
    values = TermValues()
    values[PALM_DISTANCE] = -palm_distance
    values[PALM_ROTATION] = -palm_angle
    # Progress and the box's orientation are paid only while both hands hold the box between them:
    # ungated, the orientation term pays most of its value for leaving an upright box alone.
    if both_aligned[w]:
        values[PROGRESS] = goal_progress(layout.goal, initial_box_p[w], box_p)
        values[BOX_ROTATION] = 2.5 - rotation_angle(body_rotation(view.body_q, box), wp.identity(n=3, dtype=float))
    values[ARM_CONTACT] = any_link_contact(link_force, (w * 2 + agent) * links_per_agent, links_per_agent,
                                           contact_threshold)
    values[ENERGY] = hand_joint_power(view, w, agent)
    if success[w]:
        values[SUCCESS] = 1.0
    total = float(0.0)
    for t in range(NUM_TERMS):
        v = weights[k, t] * values[t]
        terms[w, k, t] = v
        total = total + v
    rewards[w, k] = total
