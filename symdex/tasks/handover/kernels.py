"""Handover kernels: per-subtask observations, the handover counters and success, the reward terms.

Subtask ``giver`` grasps the bottle standing on its side of the table, brings it to the handover
pose H (over the mirror plane, lying with its cap towards the receiver), lets go once the receiver
holds it and retreats; subtask ``receiver`` waits in its pre-grasp pose K over H, then takes the
bottle by its top and holds it at H. Subtask ``k`` of world ``w`` is observed and rewarded from
the arm that holds it, ``subtask_agent[w, k]``; H and K are the untransformed world's frames moved
by the world's group element.

The release's tip and distal links (if5 and if4, ...) are one body each here, the distal link
carrying its tip's collider: its GRASP8 (any finger's tip or distal link and the thumb's on the
bottle) is therefore ``grasped`` on the four fingertip bodies, and "all eight giver forces" are
their four.
"""

import warp as wp

from ...kernels.geometry import body_position, body_rotation, write_mat33, write_vec3
from ...kernels.state import GroupView, SimView
from ...kernels.terms import (
    EpisodeEnd,
    ObservationNoise,
    axis_alignment,
    clip_columns,
    clip_policy_columns,
    end_step,
    frame_alignment,
    goal_progress,
    grasped,
    hand_joint_power,
    hold_count,
    joint_noise,
    noise_rng,
    noisy_position,
    object_noise,
    released,
    touches_other_than,
    write_arm_actions,
    write_arm_block,
)
from ..observations import ARM_TERMS, LAST_ACTION, ObsLayout, ObsTerm, column_struct
from ..rewards import Penalty, RewardTable, RewardTerm

GIVER, RECEIVER = "giver", "receiver"
# The release's terms and weights (per policy step, tasks.md 5.5). It configures no energy or
# collision penalty for handover; both slots pay them here, ramping with the curriculum to the
# paper's final values (energy -1e-3, collision -1000) as in the other tasks. The success bonus is
# 20000 (the release: 3000): over the scripted hold the giver is paid 88 a step for having let go and
# the receiver 56 for holding the bottle at H, which a handover held short of success keeps earning,
# worth 88 / (1 - 0.99) = 8800 with the time-out bootstrapped (tests/holding.py).
REWARDS = RewardTable(
    RewardTerm("reach", 0.05, (GIVER,)),  # x 1 / weighted mean distance of tips and palm to the bottle's bottom (1/m)
    RewardTerm("to_handover", 10.0, (GIVER,)),  # x nearer H than the bottle started (m), carried, palm at the bottom
    RewardTerm("bottle_axis", 2.0, (GIVER,)),  # x sqrt 2 max(0, bottle axis . H's axis), carried, bottle raised
    RewardTerm("at_handover", 25.0, (GIVER,)),  # x 1 in the first 15 consecutive steps at H
    RewardTerm("let_go", 4.0, (GIVER,)),  # x (20 if let go, else -mean |force component|), passed, receiver holding
    RewardTerm("retreat", 200.0, (GIVER,)),  # x max(0, 0.5 - palm distance to its retreat point), let go, passed,
    # receiver holding
    RewardTerm("pre_align", 0.2, (RECEIVER,)),  # x -(palm angle to K + 2 palm distance to K), before the handover
    RewardTerm("fingers_at_rest", 1.0, (RECEIVER,)),  # x -|hand joints - their start|, before the handover
    RewardTerm("reach_top", 40.0, (RECEIVER,)),  # x max(0, 1 - weighted sum of tip distances to the top)
    RewardTerm("hold_at_handover", 20.0, (RECEIVER,)),  # x max(0, 0.33 - bottle distance to H), grasped
    RewardTerm("axis_at_handover", 5.0, (RECEIVER,)),  # x sqrt 2 max(0, bottle axis . H's axis), grasped
    RewardTerm("grasp_at_handover", 20.0, (RECEIVER,)),  # x 1 while grasping the bottle at H
    RewardTerm("success", 20000.0),  # x 1 on the step the task succeeds
    RewardTerm("energy", Penalty(-1e-6, -1e-3)),  # x hand joints' power (W)
    RewardTerm("collision", Penalty(-0.01, -1000.0)),  # x 1 if a fingertip touches anything but the bottle
)
(REACH, TO_HANDOVER, BOTTLE_AXIS, AT_HANDOVER, LET_GO, RETREAT, PRE_ALIGN, FINGERS_AT_REST, REACH_TOP,
 HOLD_AT_HANDOVER, AXIS_AT_HANDOVER, GRASP_AT_HANDOVER, SUCCESS, ENERGY, COLLISION) = REWARDS.columns(
    "reach", "to_handover", "bottle_axis", "at_handover", "let_go", "retreat", "pre_align", "fingers_at_rest",
    "reach_top", "hold_at_handover", "axis_at_handover", "grasp_at_handover", "success", "energy", "collision")
TermValues = REWARDS.vector
NUM_TERMS = wp.constant(len(REWARDS.names))

POLICY = ObsLayout(ARM_TERMS + (
    ObsTerm("bottle_position", "position"), ObsTerm("bottle_rotation", "rotation"),
    ObsTerm("handover_position", "position"), ObsTerm("handover_rotation", "rotation"), LAST_ACTION))  # 102
CRITIC = ObsLayout(POLICY.terms + (
    ObsTerm("bottle_linear_velocity", "velocity"), ObsTerm("bottle_angular_velocity", "angular_velocity"),
    ObsTerm("other_palm_position", "position"), ObsTerm("at_handover_steps", "scalar"),
    ObsTerm("reach_middle", "scalar"), ObsTerm("success_steps", "scalar"), ObsTerm("bottle_mass", "scalar"),
    ObsTerm("friction", "scalar"),
))
HandoverColumns = column_struct("HandoverColumns", __name__, POLICY, CRITIC)

# The release's gates on its counters: the bottle counts as passed on (reach_middle grows) while it
# has been at H for PASS_STEPS consecutive steps; the giver is paid for letting go and retreating
# once it has counted LET_GO_STEPS such steps (and, unlike the release, the receiver holds the
# bottle), and for being at H in the first AT_H_STEPS.
PASS_STEPS = wp.constant(5)
LET_GO_STEPS = wp.constant(10)
AT_H_STEPS = wp.constant(15)
# The receiver's reach pays within this weighted sum of tip distances to the bottle's top (weights
# 5.5 in all). The release's 0.6 ends 11 cm from the top on average; this hand waits over K with
# its tips 11-13 cm from a bottle at H (a sum of 0.68), where 0.6 paid nothing and had no gradient.
TOP_REACH = wp.constant(1.0)
# The giver carries the bottle while it grasps it (thumb and a finger) or while a fingertip touches it
# lifted this far (m) over its start: the scripted grasp's thumb sweeps the bottle onto the palm's
# face and leaves it 5 steps after the lift, so that the release's grasp test paid its carry to H on
# 3 of its 31 steps. 1 cm: a standing bottle tipped onto its base's edge rises 4.5 mm at most.
LIFTED = wp.constant(0.01)
COUNT_SCALE = wp.constant(20.0)  # the critic sees the counters in units of 20 steps, clipped to 1


@wp.struct
class HandoverLayout:
    """The task's constants: bodies (world-local), frames in the untransformed world, thresholds."""

    bottle_body: int
    bottle_column: int  # the bottle's column in the fingertip sensor's force matrix
    palm_body: wp.array(dtype=int)  # (agents,)
    retreat: wp.array(dtype=wp.vec3)  # (agents,): each arm's retreat point once it has let go, on its side
    handover_point: wp.vec3  # H
    handover_rotation: wp.mat33  # H's orientation: the bottle's axis towards the receiver
    pregrasp_point: wp.vec3  # K: the receiver's palm over the bottle's top at H
    pregrasp_rotation: wp.mat33
    bottom: wp.vec3  # the giver's target on the bottle, in its frame
    top: wp.vec3  # the receiver's
    goal_tolerance: float  # the bottle is at H within this (m) ...
    goal_cos: float  # ... with its axis within this cosine of H's
    success_radius: float  # success counts within this of H (m)
    grasp_gate: float  # the giver's progress counts with its palm within this of the bottom (m)
    raised_height: float  # the giver's axis term counts with the bottle above this (m)
    contact_threshold: float  # N


@wp.func
def world_frame(group: GroupView, g: int, p: wp.vec3, r: wp.mat33):
    """A frame of the untransformed world in a world of group element g: (Q p, Q R Q^T)."""
    q = group.rotation[g]
    return q * p, q * r * wp.transpose(q)


@wp.func
def tip_row(w: int, agent: int) -> int:
    """First fingertip row of an arm in the fingertip sensor (4 per arm: if, mf, pf, th)."""
    return (w * 2 + agent) * 4


@wp.func
def z_axis(r: wp.mat33) -> wp.vec3:
    """A frame's local z-axis: the bottle's, from its base towards the cap."""
    return wp.vec3(r[0, 2], r[1, 2], r[2, 2])


@wp.func
def scaled_count(count: int) -> float:
    return wp.min(float(count) / COUNT_SCALE, 1.0)


@wp.kernel
def handover_reset(reset_mask: wp.array(dtype=bool), at_handover_steps: wp.array(dtype=int),
                   reach_middle: wp.array(dtype=int)):
    w = wp.tid()
    if reset_mask[w]:
        at_handover_steps[w] = 0
        reach_middle[w] = 0


@wp.kernel
def handover_observations(
    view: SimView,
    layout: HandoverLayout,
    subtask_agent: wp.array2d(dtype=int),
    element: wp.array(dtype=int),
    group: GroupView,
    last_actions: wp.array2d(dtype=float),
    at_handover_steps: wp.array(dtype=int),
    reach_middle: wp.array(dtype=int),
    success_steps: wp.array(dtype=int),
    object_params: wp.array2d(dtype=float),  # (worlds, 1 + 1): the bottle's mass, friction
    observation: ObservationNoise,
    columns: wp.array(dtype=HandoverColumns),  # (subtasks,)
    obs: wp.array2d(dtype=float),
    critic: wp.array2d(dtype=float),
):
    """Both subtasks see the same kinds (102 entries, the release's): the arm block, the bottle's
    pose, H's pose, the own last action."""
    w, k = wp.tid()
    row = k * subtask_agent.shape[0] + w
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    bottle = base + layout.bottle_body
    rng = noise_rng(observation, w, k)
    bottle_p, rng = noisy_position(body_position(view.body_q, bottle), object_noise(observation), rng)
    goal_p, goal_r = world_frame(group, element[w], layout.handover_point, layout.handover_rotation)
    cols = columns[k]
    write_arm_block(view, obs, row, cols.palm_position, cols.palm_rotation, cols.joint_position, cols.joint_velocity,
                    w, agent, layout.palm_body[agent], joint_noise(observation), rng)
    write_vec3(obs, row, cols.bottle_position, bottle_p)
    write_mat33(obs, row, cols.bottle_rotation, body_rotation(view.body_q, bottle))
    write_vec3(obs, row, cols.handover_position, goal_p)
    write_mat33(obs, row, cols.handover_rotation, goal_r)
    write_arm_actions(last_actions, obs, row, cols.last_action, w, agent, view.agent_dofs)
    clip_policy_columns(obs, critic, row, cols.policy_end, observation.clip)
    # Privileged: the bottle's twist, the other palm, the counters the rewards are gated on, the
    # sampled physics.
    twist = view.body_qd[bottle]
    write_vec3(critic, row, cols.bottle_linear_velocity, wp.spatial_top(twist))
    write_vec3(critic, row, cols.bottle_angular_velocity, wp.spatial_bottom(twist))
    write_vec3(critic, row, cols.other_palm_position, body_position(view.body_q, base + layout.palm_body[1 - agent]))
    critic[row, cols.at_handover_steps] = scaled_count(at_handover_steps[w])
    critic[row, cols.reach_middle] = scaled_count(reach_middle[w])
    critic[row, cols.success_steps] = scaled_count(success_steps[w])
    critic[row, cols.bottle_mass] = object_params[w, 0]
    critic[row, cols.friction] = object_params[w, 1]
    clip_columns(critic, row, cols.policy_end, cols.critic_end, observation.clip)


@wp.kernel
def handover_success(
    view: SimView,
    layout: HandoverLayout,
    subtask_agent: wp.array2d(dtype=int),
    element: wp.array(dtype=int),
    group: GroupView,
    tip_force: wp.array2d(dtype=wp.vec3),  # (worlds * agents * 4, 1): each fingertip's force from the bottle
    episode: EpisodeEnd,
    at_handover_steps: wp.array(dtype=int),
    reach_middle: wp.array(dtype=int),
):
    """The release's goal counter (consecutive steps at H) and reach_middle (steps at which H has
    been held for PASS_STEPS); success after ``hold_steps`` consecutive steps with the bottle near
    H and aligned, the giver let go and the receiver grasping (the paper's 20; the release ends at
    10), and the episode ends then."""
    w = wp.tid()
    bottle = w * view.bodies_per_world + layout.bottle_body
    bottle_p = body_position(view.body_q, bottle)
    goal_p, goal_r = world_frame(group, element[w], layout.handover_point, layout.handover_rotation)
    distance = wp.length(bottle_p - goal_p)
    aligned = wp.dot(z_axis(body_rotation(view.body_q, bottle)), z_axis(goal_r)) > layout.goal_cos
    at_handover_steps[w] = hold_count(at_handover_steps[w], aligned and distance < layout.goal_tolerance)
    if at_handover_steps[w] >= PASS_STEPS:
        reach_middle[w] = reach_middle[w] + 1
    column, threshold = layout.bottle_column, layout.contact_threshold
    let_go = released(tip_force, tip_row(w, subtask_agent[w, 0]), column, threshold)
    taken = grasped(tip_force, tip_row(w, subtask_agent[w, 1]), column, threshold)
    end_step(episode, w, aligned and distance < layout.success_radius and let_go and taken,
             bottle_p[2] < episode.drop_height)


@wp.func
def bottom_reach(view: SimView, w: int, tips: wp.array(dtype=int), first_tip: int, palm: int, target: wp.vec3
                 ) -> float:
    """The giver's reach: 1 / mean_i(w_i |target - link_i|) over the four fingertips and the palm,
    weighted 1, 1, 1, 1.5 (thumb) and 2 (palm)."""
    base = w * view.bodies_per_world
    total = 2.0 * wp.length(target - body_position(view.body_q, base + palm))
    for i in range(4):
        weight = float(1.0)
        if i == 3:
            weight = 1.5
        total = total + weight * wp.length(target - body_position(view.body_q, base + tips[first_tip + i]))
    return 5.0 / wp.max(total, 1e-6)


@wp.func
def top_reach(view: SimView, w: int, tips: wp.array(dtype=int), first_tip: int, target: wp.vec3) -> float:
    """The receiver's reach: max(0, TOP_REACH - sum_i w_i |target - tip_i|), weighted 1.5 (index),
    1, 1 and 2 (thumb): bounded, and nothing until the tips are within about 18 cm on average."""
    total = float(0.0)
    for i in range(4):
        weight = float(1.0)
        if i == 0:
            weight = 1.5
        if i == 3:
            weight = 2.0
        tip = body_position(view.body_q, w * view.bodies_per_world + tips[first_tip + i])
        total = total + weight * wp.length(target - tip)
    return wp.max(TOP_REACH - total, 0.0)


@wp.func
def mean_force_component(tip_force: wp.array2d(dtype=wp.vec3), first: int, column: int) -> float:
    """The mean absolute force component of four fingertips on the object (the let-go penalty)."""
    total = float(0.0)
    for i in range(4):
        f = tip_force[first + i, column]
        total = total + wp.abs(f[0]) + wp.abs(f[1]) + wp.abs(f[2])
    return total / 12.0


@wp.kernel
def handover_rewards(
    view: SimView,
    layout: HandoverLayout,
    subtask_agent: wp.array2d(dtype=int),
    element: wp.array(dtype=int),
    group: GroupView,
    start_pose: wp.array(dtype=float),  # the untransformed world's start joints
    tips: wp.array(dtype=int),  # (agents * 4,) world-local fingertip bodies, arm by arm (thumb last)
    tip_force: wp.array2d(dtype=wp.vec3),  # (worlds * agents * 4, 1) from the bottle
    tip_total: wp.array(dtype=wp.vec3),  # (worlds * agents * 4,) every contact on each fingertip
    initial_p: wp.array2d(dtype=wp.vec3),  # (worlds, 1): the bottle's start
    at_handover_steps: wp.array(dtype=int),
    reach_middle: wp.array(dtype=int),
    success: wp.array(dtype=bool),
    weights: wp.array2d(dtype=float),
    terms: wp.array3d(dtype=float),
    rewards: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    agent = subtask_agent[w, k]
    g = element[w]
    base = w * view.bodies_per_world
    bottle = base + layout.bottle_body
    bottle_p = body_position(view.body_q, bottle)
    bottle_r = body_rotation(view.body_q, bottle)
    palm_p = body_position(view.body_q, base + layout.palm_body[agent])
    goal_p, goal_r = world_frame(group, g, layout.handover_point, layout.handover_rotation)
    first_tip = tip_row(w, agent)
    column, threshold = layout.bottle_column, layout.contact_threshold
    holding = grasped(tip_force, first_tip, column, threshold)
    alignment = axis_alignment(z_axis(bottle_r), z_axis(goal_r))
    at_h = at_handover_steps[w]
    passed = reach_middle[w]
    values = TermValues()
    if k == 0:
        bottom = bottle_p + bottle_r * layout.bottom
        values[REACH] = bottom_reach(view, w, tips, 4 * agent, layout.palm_body[agent], bottom)
        carried = holding or (not released(tip_force, first_tip, column, threshold)
                              and bottle_p[2] > initial_p[w, 0][2] + LIFTED)
        if carried:
            if wp.length(palm_p - bottom) < layout.grasp_gate:
                values[TO_HANDOVER] = goal_progress(goal_p, initial_p[w, 0], bottle_p)
            if bottle_p[2] > layout.raised_height:
                values[BOTTLE_AXIS] = alignment
        if at_h >= 1 and at_h <= AT_H_STEPS:
            values[AT_HANDOVER] = 1.0
        # Letting go pays once the receiver holds the bottle: the release paid it (and the retreat)
        # after 15 steps at H whether or not anyone held it, for dropping it.
        taken = grasped(tip_force, tip_row(w, subtask_agent[w, 1]), column, threshold)
        if passed > LET_GO_STEPS and taken:
            if released(tip_force, first_tip, column, threshold):
                values[LET_GO] = 20.0
                values[RETREAT] = wp.max(0.5 - wp.length(palm_p - layout.retreat[agent]), 0.0)
            else:
                values[LET_GO] = -mean_force_component(tip_force, first_tip, column)
    else:
        if passed == 0:
            k_p, k_r = world_frame(group, g, layout.pregrasp_point, layout.pregrasp_rotation)
            distance, angle = frame_alignment(palm_p, body_rotation(view.body_q, base + layout.palm_body[agent]),
                                              k_p, k_r)
            values[PRE_ALIGN] = -(angle + 2.0 * distance)
            # The receiver's own start hand: its joints in this world's image of the start pose (the
            # release read the configured default of whichever arm was the receiver, in mirrored
            # worlds the giver's hand).
            spread = float(0.0)
            for j in range(view.arm_dofs, view.agent_dofs):
                d = agent * view.agent_dofs + j
                start = group.joint_sign[g, d] * start_pose[group.joint_perm[g, d]]
                spread = spread + wp.pow(view.joint_q[view.coord_index[w, d]] - start, 2.0)
            values[FINGERS_AT_REST] = -wp.sqrt(spread)
        else:
            values[REACH_TOP] = top_reach(view, w, tips, 4 * agent, bottle_p + bottle_r * layout.top)
            if holding:
                values[HOLD_AT_HANDOVER] = wp.max(0.33 - wp.length(goal_p - bottle_p), 0.0)
                values[AXIS_AT_HANDOVER] = alignment
        if holding and at_h >= 1:
            values[GRASP_AT_HANDOVER] = 1.0
    if success[w]:
        values[SUCCESS] = 1.0
    values[ENERGY] = hand_joint_power(view, w, agent)
    values[COLLISION] = touches_other_than(tip_force, tip_total, first_tip, column, threshold)
    total = float(0.0)
    for t in range(NUM_TERMS):
        v = weights[k, t] * values[t]
        terms[w, k, t] = v
        total = total + v
    rewards[w, k] = total
