"""Table-clean kernels: per-subtask observations, the placing counters and success, the reward terms.

Slot ``first`` places its cube (cube_a) in the tote straight away; slot ``second`` brings its cube
(cube_b) to a waiting point over its own side of the tote until the first cube is placed, then
places it too. Subtask ``k`` of world ``w`` is observed and rewarded from the arm that holds it,
``subtask_agent[w, k]``; cube k is always subtask k's, whichever arm that is.
"""

import warp as wp

from ...kernels.geometry import body_position, body_rotation, write_mat33, write_vec3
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
from ..observations import ABSENT, ARM_TERMS, LAST_ACTION, ObsLayout, ObsTerm, column_struct
from ..rewards import Penalty, RewardTable, RewardTerm

FIRST, SECOND = "first", "second"
# The release's terms and weights (per policy step); the penalties ramp with the curriculum to the
# paper's final values (collision -1000, energy -1e-3). Its collision term starts at -1e-6 and is
# -500 from stage 1; ours grows geometrically from -0.01, since a fingertip brushing the table while
# the hand closes round a cube on it is what an untrained grasp does.
REWARDS = RewardTable(
    RewardTerm("reach", 0.01),  # x 1 / weighted mean fingertip distance to the own cube (1/m)
    RewardTerm("lift", 1.0),  # x share of the way from the cube's start height to the tote point + 5 cm, grasped
    RewardTerm("to_tote", 10.0, (FIRST,)),  # x max(0, 0.3 - distance to the tote point), grasped, high enough
    RewardTerm("to_wait", 10.0, (SECOND,)),  # x max(0, 0.3 - distance to the current goal point), grasped, high
    RewardTerm("to_tote_after_first", 50.0, (SECOND,)),  # x max(0, 0.2 - distance to the tote point) once placed_1
    RewardTerm("placed", 2000.0),  # x 1 on the step the own cube counts as placed
    RewardTerm("retreat", 200.0),  # x max(0, 0.25 - palm distance to its retreat point), once placed
    RewardTerm("energy", Penalty(-1e-6, -1e-3)),  # x hand joints' power (W)
    RewardTerm("collision", Penalty(-0.01, -1000.0)),  # x 1 if a fingertip touches anything but its cube
)
REACH, LIFT, TO_TOTE, TO_WAIT, TO_TOTE_AFTER_FIRST, PLACED, RETREAT, ENERGY, COLLISION = REWARDS.columns(
    "reach", "lift", "to_tote", "to_wait", "to_tote_after_first", "placed", "retreat", "energy", "collision")
TermValues = REWARDS.vector
NUM_TERMS = wp.constant(len(REWARDS.names))

OWN = (ObsTerm("cube_position", "position"), ObsTerm("tote_position", "position"))
PRIVILEGED = (
    ObsTerm("cube_rotation", "rotation"), ObsTerm("cube_linear_velocity", "velocity"),
    ObsTerm("other_cube_position", "position"), ObsTerm("own_cube_placed", "scalar"),
    ObsTerm("first_cube_placed", "scalar"), ObsTerm("cube_mass", "scalar"), ObsTerm("friction", "scalar"),
)
FIRST_POLICY = ObsLayout(ARM_TERMS + OWN + (LAST_ACTION,))  # 84, the release's
SECOND_POLICY = ObsLayout(ARM_TERMS + OWN + (ObsTerm("goal_point", "position"), LAST_ACTION))  # 87
FIRST_CRITIC = ObsLayout(FIRST_POLICY.terms + PRIVILEGED)
SECOND_CRITIC = ObsLayout(SECOND_POLICY.terms + PRIVILEGED)
TableCleanColumns = column_struct("TableCleanColumns", __name__, FIRST_CRITIC, SECOND_CRITIC)

PLACED_STEPS = wp.constant(3)  # steps a cube must count as placed before it is "placed" (the release's)


@wp.struct
class TableCleanLayout:
    """The task's constants: bodies (world-local), the tote's geometry, thresholds."""

    cube_body: wp.array(dtype=int)  # (2,): cube_a (subtask first), cube_b (subtask second)
    cube_column: wp.array(dtype=int)  # (2,): their columns in the fingertip sensor's force matrix
    tote_body: int
    palm_body: wp.array(dtype=int)  # (agents,)
    retreat: wp.array(dtype=wp.vec3)  # (agents,): each arm's retreat point once its cube is placed
    tote_point_height: float  # the tote point T is the tote's start + (0, 0, this)
    wait_offset: wp.vec3  # the waiting point W = tote start + this, in the untransformed frame
    place_radius: wp.vec2  # a cube counts as placed within this of the tote (first, second)
    place_height: float  # ... below this height
    visit_radius: float  # ... once it has been within this of T
    tote_inner_half: wp.vec2  # (x, y) half extents of the tote's inside
    tote_rim: float  # height of the tote's rim above its base
    contact_threshold: float  # N


@wp.kernel
def table_clean_goal_points(
    reset_mask: wp.array(dtype=bool),
    layout: TableCleanLayout,
    element: wp.array(dtype=int),
    group: GroupView,
    initial_p: wp.array2d(dtype=wp.vec3),  # (worlds, objects): cube_a, cube_b, tote
    tote_point: wp.array(dtype=wp.vec3),
    wait_point: wp.array(dtype=wp.vec3),
    visited: wp.array2d(dtype=int),
    placed: wp.array2d(dtype=int),
):
    """At reset: the tote point and the waiting point from the tote's start (the waiting point over
    the second arm's side: turned by the world's group element), and the counters cleared."""
    w = wp.tid()
    if not reset_mask[w]:
        return
    tote = initial_p[w, 2]
    tote_point[w] = tote + wp.vec3(0.0, 0.0, layout.tote_point_height)
    wait_point[w] = tote + group.rotation[element[w]] * layout.wait_offset
    for k in range(2):
        visited[w, k] = 0
        placed[w, k] = 0


@wp.func
def goal_point(placed_first: int, tote_point: wp.vec3, wait_point: wp.vec3) -> wp.vec3:
    """The second subtask's current goal: the waiting point until the first cube is placed."""
    if placed_first >= PLACED_STEPS:
        return tote_point
    return wait_point


@wp.kernel
def table_clean_observations(
    view: SimView,
    layout: TableCleanLayout,
    subtask_agent: wp.array2d(dtype=int),
    last_actions: wp.array2d(dtype=float),
    tote_point: wp.array(dtype=wp.vec3),
    wait_point: wp.array(dtype=wp.vec3),
    placed: wp.array2d(dtype=int),
    object_params: wp.array2d(dtype=float),  # (worlds, 3 + 1): masses, then friction
    observation: ObservationNoise,
    columns: wp.array(dtype=TableCleanColumns),  # (subtasks,)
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
    cube = base + layout.cube_body[k]
    cube_p, rng = noisy_position(body_position(body_q, cube), noise, rng)
    tote_p, rng = noisy_table_position(body_position(body_q, base + layout.tote_body), noise, rng)
    cols = columns[k]
    write_arm_block(view, obs, row, cols.palm_position, cols.palm_rotation, cols.joint_position, cols.joint_velocity,
                    w, agent, layout.palm_body[agent], joint_noise(observation), rng)
    write_vec3(obs, row, cols.cube_position, cube_p)
    write_vec3(obs, row, cols.tote_position, tote_p)
    if cols.goal_point != ABSENT:  # the second subtask's
        write_vec3(obs, row, cols.goal_point, goal_point(placed[w, 0], tote_point[w], wait_point[w]))
    write_arm_actions(last_actions, obs, row, cols.last_action, w, agent, view.agent_dofs)
    clip_policy_columns(obs, critic, row, cols.policy_end, observation.clip)
    # Privileged: the own cube's orientation and velocity, the other cube, the counters' state, the
    # sampled physics.
    write_mat33(critic, row, cols.cube_rotation, body_rotation(body_q, cube))
    write_vec3(critic, row, cols.cube_linear_velocity, wp.spatial_top(view.body_qd[cube]))
    write_vec3(critic, row, cols.other_cube_position, body_position(body_q, base + layout.cube_body[1 - k]))
    own_placed = float(0.0)
    first_placed = float(0.0)
    if placed[w, k] >= PLACED_STEPS:
        own_placed = 1.0
    if placed[w, 0] >= PLACED_STEPS:
        first_placed = 1.0
    critic[row, cols.own_cube_placed] = own_placed
    critic[row, cols.first_cube_placed] = first_placed
    critic[row, cols.cube_mass] = object_params[w, k]
    critic[row, cols.friction] = object_params[w, object_params.shape[1] - 1]
    clip_columns(critic, row, cols.policy_end, cols.critic_end, observation.clip)


@wp.func
def tip_row(w: int, agent: int) -> int:
    """First fingertip row of an arm in the fingertip sensor: 4 tips (if, mf, pf, th) per arm, arms
    in order, world by world."""
    return (w * 2 + agent) * 4


@wp.func
def in_tote(layout: TableCleanLayout, cube_p: wp.vec3, tote_p: wp.vec3) -> bool:
    d = cube_p - tote_p
    return wp.abs(d[0]) < layout.tote_inner_half[0] and wp.abs(d[1]) < layout.tote_inner_half[1] and \
        d[2] < layout.tote_rim and d[2] > 0.0


@wp.kernel
def table_clean_success(
    view: SimView,
    layout: TableCleanLayout,
    subtask_agent: wp.array2d(dtype=int),
    tip_force: wp.array2d(dtype=wp.vec3),  # (worlds * agents * 4, 2): each fingertip's force from each cube
    tote_point: wp.array(dtype=wp.vec3),
    episode: EpisodeEnd,
    visited: wp.array2d(dtype=int),
    placed: wp.array2d(dtype=int),
    newly_placed: wp.array2d(dtype=int),
):
    """The release's counters (a cube is visited once near the tote point, and counts as placed
    while released near the tote, low, visited; the second only after the first is placed) and a
    stricter success: both cubes inside the tote, released, for ``hold_steps`` consecutive steps,
    counted now rather than cumulatively. There is no success termination: the flag at the episode's
    end is what counts."""
    w = wp.tid()
    base = w * view.bodies_per_world
    tote_p = body_position(view.body_q, base + layout.tote_body)
    both_in = bool(True)
    fell = bool(False)
    for k in range(2):
        agent = subtask_agent[w, k]
        cube_p = body_position(view.body_q, base + layout.cube_body[k])
        free = released(tip_force, tip_row(w, agent), layout.cube_column[k], layout.contact_threshold)
        if wp.length(cube_p - tote_point[w]) < layout.visit_radius:
            visited[w, k] = visited[w, k] + 1
        counts = free and wp.length(cube_p - tote_p) < layout.place_radius[k] and cube_p[2] < layout.place_height
        counts = counts and visited[w, k] > 0 and (k == 0 or placed[w, 0] >= PLACED_STEPS)
        newly_placed[w, k] = 0
        if counts:
            placed[w, k] = placed[w, k] + 1
            if placed[w, k] == PLACED_STEPS:
                newly_placed[w, k] = 1
        both_in = both_in and free and in_tote(layout, cube_p, tote_p)
        fell = fell or cube_p[2] < episode.drop_height
    end_step(episode, w, both_in, fell)


@wp.kernel
def table_clean_rewards(
    view: SimView,
    layout: TableCleanLayout,
    subtask_agent: wp.array2d(dtype=int),
    tips: wp.array(dtype=int),  # (agents * 4,) world-local fingertip bodies, arm by arm (thumb last)
    tip_force: wp.array2d(dtype=wp.vec3),  # (worlds * agents * 4, 2) from each cube
    tip_total: wp.array(dtype=wp.vec3),  # (worlds * agents * 4,) every contact on each fingertip
    initial_p: wp.array2d(dtype=wp.vec3),
    tote_point: wp.array(dtype=wp.vec3),
    wait_point: wp.array(dtype=wp.vec3),
    placed: wp.array2d(dtype=int),
    newly_placed: wp.array2d(dtype=int),
    weights: wp.array2d(dtype=float),  # (subtasks, terms)
    terms: wp.array3d(dtype=float),
    rewards: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    cube_p = body_position(view.body_q, base + layout.cube_body[k])
    first_tip = tip_row(w, agent)
    column = layout.cube_column[k]
    holding = grasped(tip_force, first_tip, column, layout.contact_threshold)
    target = tote_point[w]
    values = TermValues()
    values[REACH] = weighted_fingertip_reach(view, w, tips, 4 * agent, cube_p, 1.5)
    if holding:
        values[LIFT] = lift_fraction(cube_p[2], initial_p[w, k][2], target[2], 0.05)
        if cube_p[2] > target[2] - 0.05:
            values[TO_TOTE] = wp.max(0.3 - wp.length(cube_p - target), 0.0)
            values[TO_TOTE_AFTER_FIRST] = wp.max(0.2 - wp.length(cube_p - target), 0.0) * float(
                placed[w, 0] >= PLACED_STEPS)
        goal = goal_point(placed[w, 0], target, wait_point[w])
        if cube_p[2] > goal[2] - 0.05:
            values[TO_WAIT] = wp.max(0.3 - wp.length(cube_p - goal), 0.0)
    values[PLACED] = float(newly_placed[w, k])
    if placed[w, k] >= PLACED_STEPS:
        palm = body_position(view.body_q, base + layout.palm_body[agent])
        values[RETREAT] = wp.max(0.25 - wp.length(palm - layout.retreat[agent]), 0.0)
    values[ENERGY] = hand_joint_power(view, w, agent)
    values[COLLISION] = touches_other_than(tip_force, tip_total, first_tip, column, layout.contact_threshold)
    total = float(0.0)
    for t in range(NUM_TERMS):
        v = weights[k, t] * values[t]
        terms[w, k, t] = v
        total = total + v
    rewards[w, k] = total
