"""Threading kernels: observations, the pin-in-hole success, and the reward terms.

Subtask ``cube`` picks the holed cube and turns its hole towards the drill at the cube goal;
subtask ``drill`` grips the drill by its handle and brings its pin into the hole at the drill goal.
Subtask ``k`` of world ``w`` is observed and rewarded from the arm that holds it,
``subtask_agent[w, k]``; goals and frames are the world's, turned by its group element at reset.
"""

import warp as wp

from ...kernels.geometry import body_position, body_rotation, rotation_angle, write_mat33, write_vec3
from ...kernels.state import SimView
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

CUBE, DRILL = "cube", "drill"
# The release's terms and weights (per policy step), two of them fixed: its drill orientation
# term 1 / error is unbounded and largest where the drill starts (here 1 / max(error, 0.1), at most
# 10), and its drill progress had no grasp gate (pushing the drill along the table paid). The drill
# arm's palm and reach terms measure from the top grasp of the housing that the arm starts over, not
# from the release's frame on the handle and the drill's origin (the package docstring says why).
# Energy and collision were configured and never paid; here they are, ramping to the paper's final
# values. The success bonus is 10000 (the release: 2000): over the scripted hold the arms are paid 48
# and 44 a step (pin_to_hole 40 of it), which holding the pin at the hole unthreaded keeps earning,
# worth 48 / (1 - 0.99) = 4800 with the time-out bootstrapped, more than 2000. Resumed from 287
# iterations at success 0, the bonus at 10000 took it to 1.00 in 50 iterations (H100; docs/results.md).
REWARDS = RewardTable(
    RewardTerm("reach_cube", 0.02, (CUBE,)),  # x 1 / weighted mean fingertip distance to the cube
    RewardTerm("lift_cube", 2.0, (CUBE,)),  # x share of the way up to the cube goal + 5 cm, grasped
    RewardTerm("cube_to_goal", 10.0, (CUBE,)),  # x nearer the cube goal than it started, grasped, above 0.2 m
    RewardTerm("cube_axis", 2.5, (CUBE,)),  # x sqrt2 max(0, cos) hole axis to the goal's, near it, grasped
    RewardTerm("palm_to_drill", 1.0, (DRILL,)),  # x -(palm grasping face to its top grasp of the housing, m)
    RewardTerm("palm_to_drill_rotation", 0.25, (DRILL,)),  # x -(palm frame to that grasp's frame, rad)
    RewardTerm("reach_drill", 0.01, (DRILL,)),  # x 1 / weighted mean fingertip distance to the drill's housing
    RewardTerm("drill_to_goal", 10.0, (DRILL,)),  # x nearer the drill goal than it started, grasped, upright-ish
    RewardTerm("drill_orientation", 0.4, (DRILL,)),  # x 1 / max(orientation error to the goal's, 0.1), lifted
    RewardTerm("pin_to_hole", 500.0),  # x max(0, 0.1 - pin tip to cube centre), both lifted
    RewardTerm("success", 10000.0),  # x 1 on the step the threading succeeds
    RewardTerm("energy", Penalty(-1e-6, -1e-3)),  # x hand joints' power (W)
    RewardTerm("collision", Penalty(-0.01, -1000.0)),  # x 1 if a fingertip touches anything but its object
)
(REACH_CUBE, LIFT_CUBE, CUBE_TO_GOAL, CUBE_AXIS, PALM_TO_DRILL, PALM_TO_DRILL_ROTATION, REACH_DRILL, DRILL_TO_GOAL,
 DRILL_ORIENTATION, PIN_TO_HOLE, SUCCESS, ENERGY, COLLISION) = REWARDS.columns(
    "reach_cube", "lift_cube", "cube_to_goal", "cube_axis", "palm_to_drill", "palm_to_drill_rotation", "reach_drill",
    "drill_to_goal", "drill_orientation", "pin_to_hole", "success", "energy", "collision")
TermValues = REWARDS.vector
NUM_TERMS = wp.constant(len(REWARDS.names))

POLICY = ObsLayout(ARM_TERMS + (
    ObsTerm("cube_position", "position"), ObsTerm("cube_rotation", "rotation"),
    ObsTerm("drill_position", "position"), ObsTerm("drill_rotation", "rotation"), LAST_ACTION))  # 102, the release's
CRITIC = ObsLayout(POLICY.terms + (
    ObsTerm("cube_linear_velocity", "velocity"), ObsTerm("drill_linear_velocity", "velocity"),
    ObsTerm("pin_tip", "position"), ObsTerm("cube_mass", "scalar"), ObsTerm("drill_mass", "scalar"),
    ObsTerm("friction", "scalar")))
ThreadingColumns = column_struct("ThreadingColumns", __name__, POLICY, CRITIC)


@wp.struct
class ThreadingLayout:
    cube_body: int
    drill_body: int
    palm_body: wp.array(dtype=int)  # (agents,)
    palm_point: wp.vec3  # the palm's grasping face centre, in the palm frame
    grasp_point: wp.array(dtype=wp.vec3)  # (agents,): where the drill arm's palm goes, in the drill frame
    grasp_frame: wp.array(dtype=wp.mat33)  # (agents,): the palm's target frame there
    housing: wp.vec3  # the housing's centre, in the drill frame: where the drill arm's fingertips go
    pin_tip: wp.vec3  # in the drill frame
    cube_column: int  # in the fingertip sensor's force matrix
    drill_column: int
    lifted: wp.vec2  # cube and drill heights above which the pin-to-hole term pays
    goal_gate: float  # the cube goal terms pay within this of the goal
    threaded: float  # the pin tip within this of the cube centre counts as threaded
    threaded_height: float  # ... with the cube above this height
    contact_threshold: float


@wp.kernel
def threading_observations(
    view: SimView,
    layout: ThreadingLayout,
    subtask_agent: wp.array2d(dtype=int),
    last_actions: wp.array2d(dtype=float),
    object_params: wp.array2d(dtype=float),  # (worlds, 2 + 1): cube mass, drill mass, friction
    observation: ObservationNoise,
    columns: wp.array(dtype=ThreadingColumns),  # (subtasks,)
    obs: wp.array2d(dtype=float),
    critic: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    row = k * subtask_agent.shape[0] + w
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    rng = noise_rng(observation, w, k)
    noise = object_noise(observation)
    cube, drill = base + layout.cube_body, base + layout.drill_body
    cube_p, rng = noisy_position(body_position(view.body_q, cube), noise, rng)
    drill_p, rng = noisy_position(body_position(view.body_q, drill), noise, rng)
    cols = columns[k]
    write_arm_block(view, obs, row, cols.palm_position, cols.palm_rotation, cols.joint_position, cols.joint_velocity,
                    w, agent, layout.palm_body[agent], joint_noise(observation), rng)
    write_vec3(obs, row, cols.cube_position, cube_p)
    write_mat33(obs, row, cols.cube_rotation, body_rotation(view.body_q, cube))
    write_vec3(obs, row, cols.drill_position, drill_p)
    write_mat33(obs, row, cols.drill_rotation, body_rotation(view.body_q, drill))
    write_arm_actions(last_actions, obs, row, cols.last_action, w, agent, view.agent_dofs)
    clip_policy_columns(obs, critic, row, cols.policy_end, observation.clip)
    # Privileged: both objects' velocities, the pin tip, the sampled physics.
    write_vec3(critic, row, cols.cube_linear_velocity, wp.spatial_top(view.body_qd[cube]))
    write_vec3(critic, row, cols.drill_linear_velocity, wp.spatial_top(view.body_qd[drill]))
    tip = body_position(view.body_q, drill) + body_rotation(view.body_q, drill) * layout.pin_tip
    write_vec3(critic, row, cols.pin_tip, tip)
    critic[row, cols.cube_mass] = object_params[w, 0]
    critic[row, cols.drill_mass] = object_params[w, 1]
    critic[row, cols.friction] = object_params[w, 2]
    clip_columns(critic, row, cols.policy_end, cols.critic_end, observation.clip)


@wp.func
def pin_tip(view: SimView, layout: ThreadingLayout, base: int) -> wp.vec3:
    drill = base + layout.drill_body
    return body_position(view.body_q, drill) + body_rotation(view.body_q, drill) * layout.pin_tip


@wp.kernel
def threading_success(
    view: SimView,
    layout: ThreadingLayout,
    episode: EpisodeEnd,
):
    """Threaded: the pin tip within ``threaded`` of the cube's centre with the cube up in the air,
    for ``hold_steps`` consecutive steps, which ends the episode."""
    w = wp.tid()
    base = w * view.bodies_per_world
    cube_p = body_position(view.body_q, base + layout.cube_body)
    drill_p = body_position(view.body_q, base + layout.drill_body)
    threaded = wp.length(pin_tip(view, layout, base) - cube_p) < layout.threaded and cube_p[2] > layout.threaded_height
    end_step(episode, w, threaded, cube_p[2] < episode.drop_height or drill_p[2] < episode.drop_height)


@wp.kernel
def threading_rewards(
    view: SimView,
    layout: ThreadingLayout,
    subtask_agent: wp.array2d(dtype=int),
    tips: wp.array(dtype=int),  # (agents * 4,) world-local fingertip bodies, arm by arm (thumb last)
    tip_force: wp.array2d(dtype=wp.vec3),  # (worlds * agents * 4, 2): fingertip forces from the cube and the drill
    tip_total: wp.array(dtype=wp.vec3),
    initial_p: wp.array2d(dtype=wp.vec3),  # (worlds, 2): the cube's and the drill's starts
    element: wp.array(dtype=int),
    cube_goal: wp.array(dtype=wp.transform),  # (group order,): the goal as each group element moves it
    drill_goal: wp.array(dtype=wp.transform),
    success: wp.array(dtype=bool),
    weights: wp.array2d(dtype=float),
    terms: wp.array3d(dtype=float),
    rewards: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    first_tip = (w * 2 + agent) * 4
    cube, drill = base + layout.cube_body, base + layout.drill_body
    cube_p, drill_p = body_position(view.body_q, cube), body_position(view.body_q, drill)
    cube_r, drill_r = body_rotation(view.body_q, cube), body_rotation(view.body_q, drill)
    values = TermValues()
    if k == 0:
        goal = wp.transform_get_translation(cube_goal[element[w]])
        goal_axis = wp.quat_rotate(wp.transform_get_rotation(cube_goal[element[w]]), wp.vec3(0.0, 0.0, 1.0))
        values[REACH_CUBE] = weighted_fingertip_reach(view, w, tips, 4 * agent, cube_p, 1.5)
        if grasped(tip_force, first_tip, layout.cube_column, layout.contact_threshold):
            values[LIFT_CUBE] = lift_fraction(cube_p[2], initial_p[w, 0][2], goal[2], 0.05)
            if cube_p[2] > layout.lifted[0] - 0.05:
                values[CUBE_TO_GOAL] = goal_progress(goal, initial_p[w, 0], cube_p)
            if wp.length(cube_p - goal) < layout.goal_gate:
                values[CUBE_AXIS] = axis_alignment(cube_r * wp.vec3(0.0, 0.0, 1.0), goal_axis)
        values[COLLISION] = touches_other_than(tip_force, tip_total, first_tip, layout.cube_column,
                                               layout.contact_threshold)
    else:
        goal = wp.transform_get_translation(drill_goal[element[w]])
        goal_r = wp.quat_to_matrix(wp.transform_get_rotation(drill_goal[element[w]]))
        palm = base + layout.palm_body[agent]
        palm_r = body_rotation(view.body_q, palm)
        distance, angle = frame_alignment(body_position(view.body_q, palm) + palm_r * layout.palm_point, palm_r,
                                          drill_p + drill_r * layout.grasp_point[agent],
                                          drill_r * layout.grasp_frame[agent])
        values[PALM_TO_DRILL] = -distance
        values[PALM_TO_DRILL_ROTATION] = -angle
        values[REACH_DRILL] = weighted_fingertip_reach(view, w, tips, 4 * agent, drill_p + drill_r * layout.housing,
                                                       1.5)
        error = rotation_angle(drill_r, goal_r)
        if grasped(tip_force, first_tip, layout.drill_column, layout.contact_threshold):
            if wp.dot(drill_r * wp.vec3(0.0, 0.0, 1.0), goal_r * wp.vec3(0.0, 0.0, 1.0)) > 0.75:
                values[DRILL_TO_GOAL] = goal_progress(goal, initial_p[w, 1], drill_p)
        if drill_p[2] > 0.13:
            values[DRILL_ORIENTATION] = 1.0 / wp.max(error, 0.1)
        values[COLLISION] = touches_other_than(tip_force, tip_total, first_tip, layout.drill_column,
                                               layout.contact_threshold)
    if cube_p[2] > layout.lifted[0] and drill_p[2] > layout.lifted[1]:
        values[PIN_TO_HOLE] = wp.max(0.1 - wp.length(pin_tip(view, layout, base) - cube_p), 0.0)
    if success[w]:
        values[SUCCESS] = 1.0
    values[ENERGY] = hand_joint_power(view, w, agent)
    total = float(0.0)
    for t in range(NUM_TERMS):
        v = weights[k, t] * values[t]
        terms[w, k, t] = v
        total = total + v
    rewards[w, k] = total
