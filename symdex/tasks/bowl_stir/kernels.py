"""Bowl-stir kernels: observations, the bowl's hold counter and the stirring success, the reward terms.

Subtask ``beater`` picks the whisk, turns it head down over the bowl's goal and stirs the balls;
subtask ``bowl`` pushes the bowl to its goal in front of the robots and holds it there. Subtask
``k`` of world ``w`` is observed and rewarded from the arm that holds it, ``subtask_agent[w, k]``;
goals and the bowl arm's palm frame are the world's, turned by its group element.
"""

import warp as wp

from ...kernels.geometry import body_position, body_rotation, write_mat33, write_vec3
from ...kernels.state import GroupView, SimView
from ...kernels.terms import (
    EpisodeEnd,
    ObservationNoise,
    axis_agreement,
    clip_columns,
    clip_policy_columns,
    end_step,
    frame_alignment,
    goal_progress,
    grasped,
    hand_joint_power,
    hold_count,
    joint_noise,
    lift_fraction,
    noise_rng,
    noisy_position,
    object_noise,
    touches_other_than,
    weighted_fingertip_reach,
    write_arm_actions,
    write_arm_block,
)
from ..observations import ARM_TERMS, LAST_ACTION, ObsLayout, ObsTerm, column_struct
from ..rewards import Penalty, RewardTable, RewardTerm

BEATER, BOWL = "beater", "bowl"
# The release's terms and weights (per policy step), with its bugs fixed: the success bonus is paid
# once, on the step the stirring succeeds, which ends the episode (the release paid 100 every step
# the condition held and never ended it; 2000 once is threading's bonus), and the stir term pays for
# the balls' motion in the bowl relative to it (the release's absolute ball speeds paid for carrying
# the bowl, and for balls thrown out of it), only while the whisk's head is in the bowl (the bowl
# arm's push sets the balls rolling: with the head over the bowl that paid the beater for the other
# arm's work). Energy and collision, configured and never paid in the release, ramp to the paper's
# final values.
REWARDS = RewardTable(
    RewardTerm("reach", 0.01, (BEATER,)),  # x 1 / weighted mean fingertip distance to the whisk (1/m)
    RewardTerm("lift", 5.0, (BEATER,)),  # x share of the way up to the whisk goal + 5 cm, grasped
    RewardTerm("to_goal", 50.0, (BEATER,)),  # x nearer the whisk goal than it started, grasped, high enough
    RewardTerm("face_down", 20.0, (BEATER,)),  # x sqrt2 (1 + cos) / 2, handle-up axis to the goal's, near it, grasped
    RewardTerm("stir", 1000.0, (BEATER,)),  # x |sum over balls in the bowl of |v - v_bowl|_xy| (m/s), head in it
    RewardTerm("palm_to_bowl", 2.0, (BOWL,)),  # x -(palm grasping face to its push stance behind the bowl, m)
    RewardTerm("palm_to_bowl_rotation", 0.5, (BOWL,)),  # x -(palm frame to the stance's frame, rad)
    RewardTerm("bowl_to_goal", 10.0, (BOWL,)),  # x nearer the bowl goal than it started, upright
    RewardTerm("bowl_at_goal", 5.0, (BOWL,)),  # x 1 while the bowl is at its goal, upright
    RewardTerm("success", 2000.0),  # x 1 on the step the stirring succeeds
    RewardTerm("energy", Penalty(-1e-6, -1e-3)),  # x hand joints' power (W)
    RewardTerm("collision", Penalty(-0.01, -1000.0)),  # x 1 if a fingertip touches anything but its object
)
(REACH, LIFT, TO_GOAL, FACE_DOWN, STIR, PALM_TO_BOWL, PALM_TO_BOWL_ROTATION, BOWL_TO_GOAL, BOWL_AT_GOAL, SUCCESS,
 ENERGY, COLLISION) = REWARDS.columns(
    "reach", "lift", "to_goal", "face_down", "stir", "palm_to_bowl", "palm_to_bowl_rotation", "bowl_to_goal",
    "bowl_at_goal", "success", "energy", "collision")
TermValues = REWARDS.vector
NUM_TERMS = wp.constant(len(REWARDS.names))

BALL_TERMS = tuple(term for i in range(3) for term in (ObsTerm(f"ball{i}_position", "position"),
                                                         ObsTerm(f"ball{i}_linear_velocity", "velocity")))
BEATER_POLICY = ObsLayout(ARM_TERMS + (
    ObsTerm("whisk_position", "position"), ObsTerm("whisk_rotation", "rotation"), *BALL_TERMS,
    ObsTerm("whisk_goal_position", "position"), ObsTerm("whisk_goal_rotation", "rotation"), LAST_ACTION))  # 120
BOWL_POLICY = ObsLayout(ARM_TERMS + (
    ObsTerm("bowl_position", "position"), ObsTerm("bowl_rotation", "rotation"),
    ObsTerm("bowl_linear_velocity", "velocity"), ObsTerm("bowl_goal_position", "position"),
    ObsTerm("bowl_goal_rotation", "rotation"), LAST_ACTION))  # 105, the release's
BEATER_CRITIC = ObsLayout(BEATER_POLICY.terms + (
    ObsTerm("bowl_position", "position"), ObsTerm("whisk_linear_velocity", "velocity"),
    ObsTerm("whisk_angular_velocity", "angular_velocity"), ObsTerm("bowl_held", "scalar"),
    ObsTerm("ball_mass", "scalar"), ObsTerm("friction", "scalar")))
BOWL_CRITIC = ObsLayout(BOWL_POLICY.terms + (
    ObsTerm("whisk_position", "position"), ObsTerm("bowl_angular_velocity", "angular_velocity"),
    ObsTerm("bowl_held", "scalar"), ObsTerm("friction", "scalar")))
BowlStirColumns = column_struct("BowlStirColumns", __name__, BEATER_CRITIC, BOWL_CRITIC)

NUM_BALLS = wp.constant(3)


@wp.struct
class BowlStirLayout:
    whisk_body: int
    bowl_body: int
    ball_body: wp.array(dtype=int)  # (3,)
    palm_body: wp.array(dtype=int)  # (agents,)
    palm_point: wp.vec3  # the palm's grasping face centre, in the palm frame
    push_stance: wp.vec2  # the bowl arm's palm target: this far behind the bowl's axis, this high over its bottom
    whisk_column: int  # in the fingertip sensor's force matrix
    bowl_column: int
    whisk_gate: float  # the whisk counts as at its goal within this
    whisk_upright: wp.vec2  # its axis' cos to the goal's for stirring, and for success
    bowl_gate: wp.vec2  # the bowl counts as at its goal within this, and within this for success
    bowl_upright: float  # ... with its axis' cos to the vertical above this
    bowl_hold_steps: int  # steps at its goal before the bowl counts as held
    bowl_inner: wp.vec2  # the bowl's inner radius at its rim and its rim height: a ball inside it is in
    head_tip: float  # the whisk's head's tip below its origin, along its axis
    head_in_bowl: wp.vec2  # the tip's greatest distance from the bowl's axis and height in the bowl's frame
    contact_threshold: float


@wp.func
def in_bowl(layout: BowlStirLayout, ball: wp.vec3, bowl: wp.vec3, bowl_r: wp.mat33) -> bool:
    """A ball's centre inside the bowl's rim cylinder, in the bowl's frame."""
    local = wp.transpose(bowl_r) * (ball - bowl)
    return wp.length(wp.vec2(local[0], local[1])) < layout.bowl_inner[0] and local[2] > 0.0 and \
        local[2] < layout.bowl_inner[1]


@wp.func
def head_in_bowl(layout: BowlStirLayout, whisk_p: wp.vec3, whisk_r: wp.mat33, bowl_p: wp.vec3,
                 bowl_r: wp.mat33) -> bool:
    """The whisk's head down in the bowl: its tip near the bowl's axis and below the rim, in the
    bowl's frame."""
    local = wp.transpose(bowl_r) * (whisk_p - layout.head_tip * (whisk_r * wp.vec3(0.0, 0.0, 1.0)) - bowl_p)
    return wp.length(wp.vec2(local[0], local[1])) < layout.head_in_bowl[0] and local[2] < layout.head_in_bowl[1]


@wp.func
def push_stance(layout: BowlStirLayout, bowl: wp.vec3, start: wp.vec3, goal: wp.vec3):
    """The bowl arm's palm target, the same for either arm (the mirror moves the line with the
    bowl and its goal): behind the bowl on the line from where the bowl started to its goal, the
    grasping face (palm x) along that line, the fingers (palm z) down."""
    line = wp.vec3(goal[0] - start[0], goal[1] - start[1], 0.0)
    ahead = line / wp.max(wp.length(line), 1e-6)
    down = wp.vec3(0.0, 0.0, -1.0)
    point = bowl - layout.push_stance[0] * ahead + wp.vec3(0.0, 0.0, layout.push_stance[1])
    return point, wp.matrix_from_cols(ahead, wp.cross(down, ahead), down)


@wp.kernel
def bowl_stir_observations(
    view: SimView,
    layout: BowlStirLayout,
    subtask_agent: wp.array2d(dtype=int),
    last_actions: wp.array2d(dtype=float),
    element: wp.array(dtype=int),
    whisk_goal: wp.array(dtype=wp.transform),  # (group order,): the goal as each group element moves it
    bowl_goal: wp.array(dtype=wp.transform),
    bowl_hold: wp.array(dtype=int),
    ball_params: wp.array2d(dtype=float),  # (worlds, 3 + 1): the balls' masses, then the friction
    observation: ObservationNoise,
    columns: wp.array(dtype=BowlStirColumns),  # (subtasks,)
    obs: wp.array2d(dtype=float),
    critic: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    row = k * subtask_agent.shape[0] + w
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    rng = noise_rng(observation, w, k)
    noise = object_noise(observation)
    whisk, bowl = base + layout.whisk_body, base + layout.bowl_body
    g = element[w]
    cols = columns[k]
    held = float(0.0)
    if bowl_hold[w] >= layout.bowl_hold_steps:
        held = 1.0
    if k == 0:
        whisk_p, rng = noisy_position(body_position(view.body_q, whisk), noise, rng)
        ball_0, rng = noisy_position(body_position(view.body_q, base + layout.ball_body[0]), noise, rng)
        ball_1, rng = noisy_position(body_position(view.body_q, base + layout.ball_body[1]), noise, rng)
        ball_2, rng = noisy_position(body_position(view.body_q, base + layout.ball_body[2]), noise, rng)
        write_arm_block(view, obs, row, cols.palm_position, cols.palm_rotation, cols.joint_position,
                        cols.joint_velocity, w, agent, layout.palm_body[agent], joint_noise(observation), rng)
        write_vec3(obs, row, cols.whisk_position, whisk_p)
        write_mat33(obs, row, cols.whisk_rotation, body_rotation(view.body_q, whisk))
        write_vec3(obs, row, cols.ball0_position, ball_0)
        write_vec3(obs, row, cols.ball0_linear_velocity, wp.spatial_top(view.body_qd[base + layout.ball_body[0]]))
        write_vec3(obs, row, cols.ball1_position, ball_1)
        write_vec3(obs, row, cols.ball1_linear_velocity, wp.spatial_top(view.body_qd[base + layout.ball_body[1]]))
        write_vec3(obs, row, cols.ball2_position, ball_2)
        write_vec3(obs, row, cols.ball2_linear_velocity, wp.spatial_top(view.body_qd[base + layout.ball_body[2]]))
        write_vec3(obs, row, cols.whisk_goal_position, wp.transform_get_translation(whisk_goal[g]))
        write_mat33(obs, row, cols.whisk_goal_rotation, wp.quat_to_matrix(wp.transform_get_rotation(whisk_goal[g])))
        write_arm_actions(last_actions, obs, row, cols.last_action, w, agent, view.agent_dofs)
        clip_policy_columns(obs, critic, row, cols.policy_end, observation.clip)
        # Privileged: the bowl, the whisk's motion, whether the bowl is held, the sampled physics.
        write_vec3(critic, row, cols.bowl_position, body_position(view.body_q, bowl))
        write_vec3(critic, row, cols.whisk_linear_velocity, wp.spatial_top(view.body_qd[whisk]))
        write_vec3(critic, row, cols.whisk_angular_velocity, wp.spatial_bottom(view.body_qd[whisk]))
        critic[row, cols.bowl_held] = held
        critic[row, cols.ball_mass] = ball_params[w, 0]
        critic[row, cols.friction] = ball_params[w, ball_params.shape[1] - 1]
    else:
        bowl_p, rng = noisy_position(body_position(view.body_q, bowl), noise, rng)
        write_arm_block(view, obs, row, cols.palm_position, cols.palm_rotation, cols.joint_position,
                        cols.joint_velocity, w, agent, layout.palm_body[agent], joint_noise(observation), rng)
        write_vec3(obs, row, cols.bowl_position, bowl_p)
        write_mat33(obs, row, cols.bowl_rotation, body_rotation(view.body_q, bowl))
        write_vec3(obs, row, cols.bowl_linear_velocity, wp.spatial_top(view.body_qd[bowl]))
        write_vec3(obs, row, cols.bowl_goal_position, wp.transform_get_translation(bowl_goal[g]))
        write_mat33(obs, row, cols.bowl_goal_rotation, wp.quat_to_matrix(wp.transform_get_rotation(bowl_goal[g])))
        write_arm_actions(last_actions, obs, row, cols.last_action, w, agent, view.agent_dofs)
        clip_policy_columns(obs, critic, row, cols.policy_end, observation.clip)
        # Privileged: the whisk, the bowl's spin, whether it is held, the sampled friction.
        write_vec3(critic, row, cols.whisk_position, body_position(view.body_q, whisk))
        write_vec3(critic, row, cols.bowl_angular_velocity, wp.spatial_bottom(view.body_qd[bowl]))
        critic[row, cols.bowl_held] = held
        critic[row, cols.friction] = ball_params[w, ball_params.shape[1] - 1]
    clip_columns(critic, row, cols.policy_end, cols.critic_end, observation.clip)


@wp.func
def bowl_at(layout: BowlStirLayout, bowl_p: wp.vec3, bowl_r: wp.mat33, goal: wp.vec3, gate: float) -> bool:
    return wp.length(bowl_p - goal) < gate and bowl_r[2, 2] > layout.bowl_upright


@wp.kernel
def bowl_stir_success(
    view: SimView,
    layout: BowlStirLayout,
    element: wp.array(dtype=int),
    whisk_goal: wp.array(dtype=wp.transform),
    bowl_goal: wp.array(dtype=wp.transform),
    episode: EpisodeEnd,
    bowl_hold: wp.array(dtype=int),
):
    """The bowl's hold counter (steps in a row at its goal, upright), and success: the bowl near its
    goal, the whisk near its own head down with its head in the bowl, and every ball still in the
    bowl, for ``hold_steps`` consecutive steps, which ends the episode."""
    w = wp.tid()
    base = w * view.bodies_per_world
    g = element[w]
    bowl_p, bowl_r = body_position(view.body_q, base + layout.bowl_body), body_rotation(view.body_q,
                                                                                         base + layout.bowl_body)
    whisk_p, whisk_r = body_position(view.body_q, base + layout.whisk_body), body_rotation(
        view.body_q, base + layout.whisk_body)
    bowl_target = wp.transform_get_translation(bowl_goal[g])
    whisk_target = wp.transform_get_translation(whisk_goal[g])
    whisk_axis = wp.quat_rotate(wp.transform_get_rotation(whisk_goal[g]), wp.vec3(0.0, 0.0, 1.0))
    bowl_hold[w] = hold_count(bowl_hold[w], bowl_at(layout, bowl_p, bowl_r, bowl_target, layout.bowl_gate[0]))
    balls_in = bool(True)
    fell = bowl_p[2] < episode.drop_height or whisk_p[2] < episode.drop_height
    for i in range(NUM_BALLS):
        ball = body_position(view.body_q, base + layout.ball_body[i])
        balls_in = balls_in and in_bowl(layout, ball, bowl_p, bowl_r)
        fell = fell or ball[2] < episode.drop_height
    stirring = bowl_at(layout, bowl_p, bowl_r, bowl_target, layout.bowl_gate[1]) and \
        wp.length(whisk_p - whisk_target) < layout.whisk_gate and \
        wp.dot(whisk_r * wp.vec3(0.0, 0.0, 1.0), whisk_axis) > layout.whisk_upright[1] and balls_in and \
        head_in_bowl(layout, whisk_p, whisk_r, bowl_p, bowl_r)
    end_step(episode, w, stirring, fell)


@wp.kernel
def bowl_stir_rewards(
    view: SimView,
    layout: BowlStirLayout,
    subtask_agent: wp.array2d(dtype=int),
    tips: wp.array(dtype=int),  # (agents * 4,) world-local fingertip bodies, arm by arm (thumb last)
    tip_force: wp.array2d(dtype=wp.vec3),  # (worlds * agents * 4, 2): fingertip forces from the whisk and the bowl
    tip_total: wp.array(dtype=wp.vec3),
    initial_p: wp.array2d(dtype=wp.vec3),  # (worlds, 2): the whisk's and the bowl's starts
    element: wp.array(dtype=int),
    whisk_goal: wp.array(dtype=wp.transform),
    bowl_goal: wp.array(dtype=wp.transform),
    bowl_hold: wp.array(dtype=int),
    success: wp.array(dtype=bool),
    weights: wp.array2d(dtype=float),
    terms: wp.array3d(dtype=float),
    rewards: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    first_tip = (w * 2 + agent) * 4
    g = element[w]
    whisk, bowl = base + layout.whisk_body, base + layout.bowl_body
    whisk_p, bowl_p = body_position(view.body_q, whisk), body_position(view.body_q, bowl)
    whisk_r, bowl_r = body_rotation(view.body_q, whisk), body_rotation(view.body_q, bowl)
    values = TermValues()
    if k == 0:
        goal = wp.transform_get_translation(whisk_goal[g])
        goal_axis = wp.quat_rotate(wp.transform_get_rotation(whisk_goal[g]), wp.vec3(0.0, 0.0, 1.0))
        axis = whisk_r * wp.vec3(0.0, 0.0, 1.0)
        near = wp.length(whisk_p - goal) < layout.whisk_gate
        values[REACH] = weighted_fingertip_reach(view, w, tips, 4 * agent, whisk_p, 1.5)
        if grasped(tip_force, first_tip, layout.whisk_column, layout.contact_threshold):
            values[LIFT] = lift_fraction(whisk_p[2], initial_p[w, 0][2], goal[2], 0.05)
            if whisk_p[2] > goal[2] - 0.05:
                values[TO_GOAL] = goal_progress(goal, initial_p[w, 0], whisk_p)
            if near:
                values[FACE_DOWN] = axis_agreement(axis, goal_axis)
            if near and wp.dot(axis, goal_axis) > layout.whisk_upright[0] and bowl_hold[w] >= layout.bowl_hold_steps \
                    and head_in_bowl(layout, whisk_p, whisk_r, bowl_p, bowl_r):
                bowl_v = wp.spatial_top(view.body_qd[bowl])
                speed = wp.vec2(0.0, 0.0)
                for i in range(NUM_BALLS):
                    b = base + layout.ball_body[i]
                    if in_bowl(layout, body_position(view.body_q, b), bowl_p, bowl_r):
                        relative = wp.spatial_top(view.body_qd[b]) - bowl_v
                        speed = speed + wp.vec2(wp.abs(relative[0]), wp.abs(relative[1]))
                values[STIR] = wp.length(speed)
        values[COLLISION] = touches_other_than(tip_force, tip_total, first_tip, layout.whisk_column,
                                               layout.contact_threshold)
    else:
        goal = wp.transform_get_translation(bowl_goal[g])
        palm = base + layout.palm_body[agent]
        palm_r = body_rotation(view.body_q, palm)
        stance, stance_r = push_stance(layout, bowl_p, initial_p[w, 1], goal)
        distance, angle = frame_alignment(body_position(view.body_q, palm) + palm_r * layout.palm_point, palm_r,
                                          stance, stance_r)
        values[PALM_TO_BOWL] = -distance
        values[PALM_TO_BOWL_ROTATION] = -angle
        if bowl_r[2, 2] > layout.bowl_upright:
            values[BOWL_TO_GOAL] = goal_progress(goal, initial_p[w, 1], bowl_p)
        if bowl_at(layout, bowl_p, bowl_r, goal, layout.bowl_gate[0]):
            values[BOWL_AT_GOAL] = 1.0
        values[COLLISION] = touches_other_than(tip_force, tip_total, first_tip, layout.bowl_column,
                                               layout.contact_threshold)
    if success[w]:
        values[SUCCESS] = 1.0
    values[ENERGY] = hand_joint_power(view, w, agent)
    total = float(0.0)
    for t in range(NUM_TERMS):
        v = weights[k, t] * values[t]
        terms[w, k, t] = v
        total = total + v
    rewards[w, k] = total


@wp.kernel
def place_balls(
    reset_mask: wp.array(dtype=bool),
    element: wp.array(dtype=int),
    group: GroupView,
    bowl_start: wp.array2d(dtype=wp.vec3),  # (worlds, 2): the whisk's and the bowl's starts, just drawn
    offsets: wp.array(dtype=wp.vec3),  # (3,): each ball's start from the bowl's origin, untransformed
    ball_coord: wp.array(dtype=int),  # (3,): first coordinate of each ball's free joint, world-local
    ball_dof: wp.array(dtype=int),
    coords_per_world: int,
    dofs_per_world: int,
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
    ball_start: wp.array2d(dtype=wp.vec3),  # (worlds, 3)
    bowl_hold: wp.array(dtype=int),
):
    """The balls at rest on the bowl's floor, apart, where the bowl was put (each ball's offset is
    turned by the world's group element, so ball i of a transformed world is the image of ball i),
    and the bowl's hold counter cleared."""
    w = wp.tid()
    if not reset_mask[w]:
        return
    bowl_hold[w] = 0
    for i in range(NUM_BALLS):
        p = bowl_start[w, 1] + group.rotation[element[w]] * offsets[i]
        c = w * coords_per_world + ball_coord[i]
        for j in range(3):
            joint_q[c + j] = p[j]
        joint_q[c + 3] = 0.0
        joint_q[c + 4] = 0.0
        joint_q[c + 5] = 0.0
        joint_q[c + 6] = 1.0
        d = w * dofs_per_world + ball_dof[i]
        for j in range(6):
            joint_qd[d + j] = 0.0
        ball_start[w, i] = p
