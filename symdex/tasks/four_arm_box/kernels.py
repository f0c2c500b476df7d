"""Four-arm box kernels: per-subtask observations, the placing counters and success, the reward terms.

Two roles, each taken by two subtasks: a picker (``place_first``, ``place_second``) carries its cube
into the box, the second only after the first is in; a flap arm (``flap_a``, ``flap_b``) stands by
its open flap while the cubes go in, then pushes it shut against the opening torque and holds it.
Subtask ``k`` of world ``w`` is observed and rewarded from the arm that holds it,
``subtask_agent[w, k]``; its cube or flap is ``layout.item[k]``, whichever arm that is.
"""

import warp as wp

from ...kernels.geometry import body_position, body_rotation, normalized_joint, write_mat33, write_vec3
from ...kernels.randomization import stage_fraction
from ...kernels.state import GroupView, SimView
from ...kernels.terms import (
    EpisodeEnd,
    ObservationNoise,
    clip_columns,
    clip_policy_columns,
    end_step,
    grasped,
    hand_joint_power,
    joint_noise,
    lift_fraction,
    noise_rng,
    noisy_position,
    noisy_table_position,
    object_noise,
    released,
    touches_other_than,
    weighted_fingertip_reach,
    write_arm_actions,
    write_arm_block,
)
from ..observations import ARM_TERMS, LAST_ACTION, ObsLayout, ObsTerm, column_struct
from ..rewards import Penalty, RewardTable, RewardTerm

PLACE_FIRST, FLAP_A, PLACE_SECOND, FLAP_B = "place_first", "flap_a", "place_second", "flap_b"
PICKERS, FLAPS = (PLACE_FIRST, PLACE_SECOND), (FLAP_A, FLAP_B)
# Ours (the paper gives none): table-clean's picking terms and weights, a flap arm's bounded reach
# to its flap's push point, a small share for keeping its flap open while the cubes go in, then the
# share of the way shut and a bonus per step shut; the penalties ramp to the paper's final values.
# The success bonus (8000) is over twice what the scripted hold pays a step (a flap arm 30.6 with its
# flap shut, a picker 21.8 for having retreated) held forever, 30.6 / (1 - 0.99) = 3060, as a world
# that keeps the box short of success would with its time-out bootstrapped (tests/holding.py).
REWARDS = RewardTable(
    RewardTerm("reach", 0.01, PICKERS),  # x 1 / weighted mean fingertip distance to the own cube (1/m)
    RewardTerm("lift", 1.0, PICKERS),  # x share of the way from the cube's start height to its goal + 5 cm, grasped
    RewardTerm("to_goal", 10.0, PICKERS),  # x max(0, 0.3 - distance to the current goal point), grasped, high
    RewardTerm("placed", 2000.0, PICKERS),  # x 1 on the step the own cube counts as placed
    RewardTerm("retreat", 200.0, PICKERS),  # x max(0, 0.25 - palm distance to its retreat point), once placed
    RewardTerm("flap_reach", 5.0, FLAPS),  # x max(0, 0.3 - palm face distance to the flap's push point)
    RewardTerm("flap_open", 1.0, FLAPS),  # x flap angle / its open limit, until both cubes are placed
    RewardTerm("flap_close", 10.0, FLAPS),  # x share of the way shut, once both cubes are placed
    RewardTerm("flap_shut", 20.0, FLAPS),  # x 1 while shut, once both cubes are placed
    RewardTerm("success", 8000.0),  # x 1 on the step the task succeeds
    RewardTerm("energy", Penalty(-1e-6, -1e-3)),  # x hand joints' power (W)
    RewardTerm("collision", Penalty(-0.01, -1000.0)),  # x 1 if a fingertip touches anything but its cube or flap
)
(REACH, LIFT, TO_GOAL, PLACED, RETREAT, FLAP_REACH, FLAP_OPEN, FLAP_CLOSE, FLAP_SHUT, SUCCESS, ENERGY,
 COLLISION) = REWARDS.columns("reach", "lift", "to_goal", "placed", "retreat", "flap_reach", "flap_open",
                              "flap_close", "flap_shut", "success", "energy", "collision")
TermValues = REWARDS.vector
NUM_TERMS = wp.constant(len(REWARDS.names))

PICK_POLICY = ObsLayout(ARM_TERMS + (ObsTerm("cube_position", "position"), ObsTerm("box_position", "position"),
                                     ObsTerm("goal_point", "position"), LAST_ACTION))  # 87
FLAP_POLICY = ObsLayout(ARM_TERMS + (ObsTerm("flap_point", "position"), ObsTerm("flap_angle", "scalar"),
                                     ObsTerm("box_position", "position"), ObsTerm("cubes_placed", "scalar"),
                                     LAST_ACTION))  # 86
PRIVILEGED = (
    ObsTerm("cube_a_position", "position"), ObsTerm("cube_b_position", "position"),
    ObsTerm("box_rotation", "rotation"), ObsTerm("flap_a_angle", "scalar"), ObsTerm("flap_b_angle", "scalar"),
    ObsTerm("first_placed", "scalar"), ObsTerm("second_placed", "scalar"), ObsTerm("cube_a_mass", "scalar"),
    ObsTerm("cube_b_mass", "scalar"), ObsTerm("friction", "scalar"),
)
PICK_CRITIC = ObsLayout(PICK_POLICY.terms + PRIVILEGED)
FLAP_CRITIC = ObsLayout(FLAP_POLICY.terms + PRIVILEGED)
FourArmColumns = column_struct("FourArmColumns", __name__, PICK_CRITIC, FLAP_CRITIC)

PLACED_STEPS = wp.constant(3)  # steps a cube must count as placed before it is "placed" (table-clean's)
PICK = wp.constant(0)  # a subtask's role
FLAP = wp.constant(1)


@wp.struct
class FourArmLayout:
    """The task's constants: bodies and joints (world-local), each subtask's role and item, the box's
    geometry, the goal offsets (untransformed frame) and thresholds."""

    role: wp.array(dtype=int)  # (subtasks,): PICK or FLAP
    item: wp.array(dtype=int)  # (subtasks,): the picker's cube (0 first, 1 second) or the flap arm's flap
    picker: wp.array(dtype=int)  # (2,): the subtask of the first and of the second cube
    cube_body: wp.array(dtype=int)  # (2,)
    flap_body: wp.array(dtype=int)  # (2,)
    flap_coord: wp.array(dtype=int)  # (2,) the hinges' coordinates (0 shut, growing as the flap opens)
    flap_dof: wp.array(dtype=int)
    item_column: wp.array(dtype=int)  # (subtasks,): its cube's or flap's column in the fingertip sensor
    box_body: int
    palm_body: wp.array(dtype=int)  # (agents,)
    retreat: wp.array(dtype=wp.vec3)  # (subtasks,): a placed picker's palm goes to box start + this (untransformed)
    drop_offset: wp.array(dtype=wp.vec3)  # (2,): each cube's goal point = box start + this (untransformed)
    wait_offset: wp.vec3  # the second cube waits at box start + this until the first is placed
    flap_point: wp.vec3  # the push point on a flap's outer face, in the flap frame
    palm_point: wp.vec3  # the palm's grasping-face centre, in the palm frame
    flap_open: float  # the hinges' upper limit (rad)
    flap_shut: float  # a flap counts as shut below this angle (rad)
    box_inner_half: float  # half the inside's x and y extent
    box_rim: float  # the rim's height above the box's base
    place_radius: float  # a cube counts as placed this near its goal's (x, y), in the box, let go
    contact_threshold: float  # N


@wp.func
def flap_angle(view: SimView, layout: FourArmLayout, w: int, coords_per_world: int, flap: int) -> float:
    return view.joint_q[w * coords_per_world + layout.flap_coord[flap]]


@wp.func
def flap_push_point(view: SimView, layout: FourArmLayout, base: int, flap: int) -> wp.vec3:
    b = base + layout.flap_body[flap]
    return body_position(view.body_q, b) + body_rotation(view.body_q, b) * layout.flap_point


@wp.func
def placed_flag(placed: wp.array2d(dtype=int), w: int, cube: int) -> float:
    if placed[w, cube] >= PLACED_STEPS:
        return 1.0
    return 0.0


@wp.func
def cube_goal(layout: FourArmLayout, w: int, cube: int, placed: wp.array2d(dtype=int),
              goal_point: wp.array2d(dtype=wp.vec3), wait_point: wp.array(dtype=wp.vec3)) -> wp.vec3:
    """A picker's current goal: its drop point, for the second cube the waiting point until the first
    is placed."""
    if cube == 1 and placed[w, 0] < PLACED_STEPS:
        return wait_point[w]
    return goal_point[w, cube]


@wp.kernel
def four_arm_goal_points(
    reset_mask: wp.array(dtype=bool),
    layout: FourArmLayout,
    element: wp.array(dtype=int),
    group: GroupView,
    initial_p: wp.array2d(dtype=wp.vec3),  # (worlds, objects): cube_a, cube_b, the box
    goal_point: wp.array2d(dtype=wp.vec3),
    wait_point: wp.array(dtype=wp.vec3),
    placed: wp.array2d(dtype=int),
):
    """At reset: each cube's drop point and the second cube's waiting point from the box's start,
    turned by the world's group element, and the counters cleared."""
    w = wp.tid()
    if not reset_mask[w]:
        return
    box = initial_p[w, 2]
    rotation = group.rotation[element[w]]
    for c in range(2):
        goal_point[w, c] = box + rotation * layout.drop_offset[c]
        placed[w, c] = 0
    wait_point[w] = box + rotation * layout.wait_offset


@wp.kernel
def four_arm_observations(
    view: SimView,
    layout: FourArmLayout,
    coords_per_world: int,
    subtask_agent: wp.array2d(dtype=int),
    last_actions: wp.array2d(dtype=float),
    goal_point: wp.array2d(dtype=wp.vec3),
    wait_point: wp.array(dtype=wp.vec3),
    placed: wp.array2d(dtype=int),
    object_params: wp.array2d(dtype=float),  # (worlds, 3 + 1): cube masses, the box's, friction
    observation: ObservationNoise,
    columns: wp.array(dtype=FourArmColumns),  # (subtasks,)
    obs: wp.array2d(dtype=float),
    critic: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    row = k * subtask_agent.shape[0] + w
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    body_q = view.body_q
    rng = noise_rng(observation, w, k)
    noise = object_noise(observation)
    item = layout.item[k]
    box_p, rng = noisy_table_position(body_position(body_q, base + layout.box_body), noise, rng)
    if layout.role[k] == PICK:
        seen = body_position(body_q, base + layout.cube_body[item])
    else:
        seen = flap_push_point(view, layout, base, item)
    seen, rng = noisy_position(seen, noise, rng)
    cols = columns[k]
    write_arm_block(view, obs, row, cols.palm_position, cols.palm_rotation, cols.joint_position, cols.joint_velocity,
                    w, agent, layout.palm_body[agent], joint_noise(observation), rng)
    write_vec3(obs, row, cols.box_position, box_p)
    if layout.role[k] == PICK:
        write_vec3(obs, row, cols.cube_position, seen)
        write_vec3(obs, row, cols.goal_point, cube_goal(layout, w, item, placed, goal_point, wait_point))
    else:
        write_vec3(obs, row, cols.flap_point, seen)
        obs[row, cols.flap_angle] = normalized_joint(flap_angle(view, layout, w, coords_per_world, item), 0.0,
                                                     layout.flap_open)
        obs[row, cols.cubes_placed] = placed_flag(placed, w, 0) * placed_flag(placed, w, 1)
    write_arm_actions(last_actions, obs, row, cols.last_action, w, agent, view.agent_dofs)
    clip_policy_columns(obs, critic, row, cols.policy_end, observation.clip)
    # Privileged, the same for every subtask: both cubes, the box's orientation, both flaps, the
    # counters' state, the sampled physics.
    write_vec3(critic, row, cols.cube_a_position, body_position(body_q, base + layout.cube_body[0]))
    write_vec3(critic, row, cols.cube_b_position, body_position(body_q, base + layout.cube_body[1]))
    write_mat33(critic, row, cols.box_rotation, body_rotation(body_q, base + layout.box_body))
    critic[row, cols.flap_a_angle] = normalized_joint(flap_angle(view, layout, w, coords_per_world, 0), 0.0,
                                                      layout.flap_open)
    critic[row, cols.flap_b_angle] = normalized_joint(flap_angle(view, layout, w, coords_per_world, 1), 0.0,
                                                      layout.flap_open)
    critic[row, cols.first_placed] = placed_flag(placed, w, 0)
    critic[row, cols.second_placed] = placed_flag(placed, w, 1)
    critic[row, cols.cube_a_mass] = object_params[w, 0]
    critic[row, cols.cube_b_mass] = object_params[w, 1]
    critic[row, cols.friction] = object_params[w, object_params.shape[1] - 1]
    clip_columns(critic, row, cols.policy_end, cols.critic_end, observation.clip)


@wp.func
def tip_row(w: int, agent: int, agents: int) -> int:
    """First fingertip row of an arm in the fingertip sensor: 4 tips (if, mf, pf, th) per arm, arms
    in order, world by world."""
    return (w * agents + agent) * 4


@wp.func
def in_box(view: SimView, layout: FourArmLayout, base: int, cube_p: wp.vec3) -> bool:
    """The cube's centre inside the box, below its rim (in the box's own frame)."""
    box = base + layout.box_body
    d = wp.transpose(body_rotation(view.body_q, box)) * (cube_p - body_position(view.body_q, box))
    return wp.abs(d[0]) < layout.box_inner_half and wp.abs(d[1]) < layout.box_inner_half and d[2] > 0.0 and \
        d[2] < layout.box_rim


@wp.kernel
def four_arm_success(
    view: SimView,
    layout: FourArmLayout,
    coords_per_world: int,
    subtask_agent: wp.array2d(dtype=int),
    tip_force: wp.array2d(dtype=wp.vec3),  # (worlds * agents * 4, subtasks): each fingertip's force from each item
    goal_point: wp.array2d(dtype=wp.vec3),
    episode: EpisodeEnd,
    placed: wp.array2d(dtype=int),
    newly_placed: wp.array2d(dtype=int),
):
    """A cube counts as placed while it lies let go in the box near its drop point (the second only
    after the first is placed). Success: both cubes placed and both flaps shut for ``hold_steps``
    consecutive steps; it ends the episode, as a cube falling off the table does."""
    w = wp.tid()
    base = w * view.bodies_per_world
    agents = subtask_agent.shape[1]
    done_so_far = bool(True)
    fell = bool(False)
    for c in range(2):
        k = layout.picker[c]
        cube_p = body_position(view.body_q, base + layout.cube_body[c])
        free = released(tip_force, tip_row(w, subtask_agent[w, k], agents), layout.item_column[k],
                        layout.contact_threshold)
        goal = goal_point[w, c]
        near = wp.length(wp.vec2(cube_p[0] - goal[0], cube_p[1] - goal[1])) < layout.place_radius
        counts = free and near and in_box(view, layout, base, cube_p) and (c == 0 or placed[w, 0] >= PLACED_STEPS)
        newly_placed[w, c] = 0
        if counts:
            placed[w, c] = placed[w, c] + 1
            if placed[w, c] == PLACED_STEPS:
                newly_placed[w, c] = 1
        done_so_far = done_so_far and placed[w, c] >= PLACED_STEPS and free and in_box(view, layout, base, cube_p)
        done_so_far = done_so_far and flap_angle(view, layout, w, coords_per_world, c) < layout.flap_shut
        fell = fell or cube_p[2] < episode.drop_height
    end_step(episode, w, done_so_far, fell)


@wp.kernel
def four_arm_rewards(
    view: SimView,
    layout: FourArmLayout,
    coords_per_world: int,
    subtask_agent: wp.array2d(dtype=int),
    element: wp.array(dtype=int),
    group: GroupView,
    tips: wp.array(dtype=int),  # (agents * 4,) world-local fingertip bodies, arm by arm (thumb last)
    tip_force: wp.array2d(dtype=wp.vec3),
    tip_total: wp.array(dtype=wp.vec3),  # (worlds * agents * 4,) every contact on each fingertip
    initial_p: wp.array2d(dtype=wp.vec3),
    goal_point: wp.array2d(dtype=wp.vec3),
    wait_point: wp.array(dtype=wp.vec3),
    placed: wp.array2d(dtype=int),
    newly_placed: wp.array2d(dtype=int),
    success: wp.array(dtype=bool),
    weights: wp.array2d(dtype=float),  # (subtasks, terms)
    terms: wp.array3d(dtype=float),
    rewards: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    agent = subtask_agent[w, k]
    agents = subtask_agent.shape[1]
    base = w * view.bodies_per_world
    item = layout.item[k]
    first_tip = tip_row(w, agent, agents)
    column = layout.item_column[k]
    palm = base + layout.palm_body[agent]
    values = TermValues()
    if layout.role[k] == PICK:
        cube_p = body_position(view.body_q, base + layout.cube_body[item])
        goal = cube_goal(layout, w, item, placed, goal_point, wait_point)
        values[REACH] = weighted_fingertip_reach(view, w, tips, 4 * agent, cube_p, 1.5)
        if grasped(tip_force, first_tip, column, layout.contact_threshold):
            values[LIFT] = lift_fraction(cube_p[2], initial_p[w, item][2], goal[2], 0.05)
            if cube_p[2] > goal[2] - 0.05:
                values[TO_GOAL] = wp.max(0.3 - wp.length(cube_p - goal), 0.0)
        values[PLACED] = float(newly_placed[w, item])
        if placed[w, item] >= PLACED_STEPS:
            retreat = initial_p[w, 2] + group.rotation[element[w]] * layout.retreat[k]
            values[RETREAT] = wp.max(0.25 - wp.length(body_position(view.body_q, palm) - retreat), 0.0)
    else:
        face = body_position(view.body_q, palm) + body_rotation(view.body_q, palm) * layout.palm_point
        values[FLAP_REACH] = wp.max(0.3 - wp.length(face - flap_push_point(view, layout, base, item)), 0.0)
        angle = wp.clamp(flap_angle(view, layout, w, coords_per_world, item), 0.0, layout.flap_open)
        if placed[w, 0] >= PLACED_STEPS and placed[w, 1] >= PLACED_STEPS:
            values[FLAP_CLOSE] = 1.0 - angle / layout.flap_open
            if angle < layout.flap_shut:
                values[FLAP_SHUT] = 1.0
        else:
            values[FLAP_OPEN] = angle / layout.flap_open
    values[SUCCESS] = float(success[w])
    values[ENERGY] = hand_joint_power(view, w, agent)
    values[COLLISION] = touches_other_than(tip_force, tip_total, first_tip, column, layout.contact_threshold)
    total = float(0.0)
    for t in range(NUM_TERMS):
        v = weights[k, t] * values[t]
        terms[w, k, t] = v
        total = total + v
    rewards[w, k] = total


@wp.kernel
def flap_torques(
    layout: FourArmLayout,
    stage: wp.array(dtype=int),
    torque: wp.vec2,  # N m at stage 0 and at the last stage
    dofs_per_world: int,
    joint_f: wp.array(dtype=float),
):
    """The constant opening torque on both flaps, growing with the curriculum."""
    w = wp.tid()
    tau = torque[0] + (torque[1] - torque[0]) * stage_fraction(stage[0])
    for f in range(2):
        joint_f[w * dofs_per_world + layout.flap_dof[f]] = tau
