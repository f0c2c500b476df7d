"""Drawer-insert kernels: per-subtask observations, the in-drawer test and success, the reward terms.

Subtask ``toy`` lifts the toy and puts it in the open drawer; subtask ``drawer`` pulls the drawer
open by its handle, then pushes it closed once the toy is inside. Subtask ``k`` of world ``w`` is
observed and rewarded from the arm that holds it, ``subtask_agent[w, k]``.
"""

import warp as wp

from ...kernels.geometry import body_position, body_rotation, normalized_joint, write_mat33, write_vec3
from ...kernels.state import SimView
from ...kernels.terms import (
    EpisodeEnd,
    ObservationNoise,
    clip_columns,
    clip_policy_columns,
    end_step,
    goal_progress,
    grasped,
    hand_joint_power,
    joint_noise,
    lift_fraction,
    noise_rng,
    noisy_position,
    object_noise,
    released,
    touches_other_than,
    weighted_fingertip_reach,
    write_arm_actions,
    write_arm_block,
)
from ..observations import ABSENT, ARM_TERMS, LAST_ACTION, ObsLayout, ObsTerm, column_struct
from ..rewards import Penalty, RewardTable, RewardTerm

TOY, DRAWER = "toy", "drawer"
# The release's terms and weights (per policy step). Its energy and collision terms never reached a
# subtask (tasks.md 2.4); here both slots pay them, ramping with the curriculum to the paper's final
# values (energy -1e-3, collision -1000). The success bonus is 25000 (the release: 5000): the toy arm
# is paid 101 a step with the toy let go in the drawer, and with the time-out bootstrapped a drawer
# left open is worth 101 / (1 - 0.99) = 10100 to it, twice the release's bonus (tests/holding.py).
REWARDS = RewardTable(
    RewardTerm("reach", 0.01, (TOY,)),  # x 1 / weighted mean fingertip distance to the toy (1/m)
    RewardTerm("lift", 5.0, (TOY,)),  # x share of the way from the toy's start height to the goal + 5 cm, grasped
    RewardTerm("to_goal", 50.0, (TOY,)),  # x nearer the goal over the drawer than the toy started, grasped, high
    RewardTerm("in_drawer", 100.0, (TOY,)),  # x 1 while the toy lies let go in the drawer
    RewardTerm("retreat", 1.0, (TOY,)),  # x 1 / distance of the palm to its (unreachable) retreat point, in drawer
    RewardTerm("reach_handle", 0.01, (DRAWER,)),  # x 1 / mean distance of index and middle tips to the handle
    RewardTerm("open", 10.0, (DRAWER,)),  # x drawer opening (m; held at the maximum once the toy is in), hand on it
    RewardTerm("close", 10.0, (DRAWER,)),  # x 10 (maximum - opening), hand on the drawer, toy in the drawer
    RewardTerm("success", 25000.0),  # x 1 on the step the task succeeds
    RewardTerm("energy", Penalty(-1e-6, -1e-3)),  # x hand joints' power (W)
    RewardTerm("collision", Penalty(-0.01, -1000.0)),  # x 1 if a fingertip touches anything but its object
)
(REACH, LIFT, TO_GOAL, IN_DRAWER, RETREAT, REACH_HANDLE, OPEN, CLOSE, SUCCESS, ENERGY,
 COLLISION) = REWARDS.columns("reach", "lift", "to_goal", "in_drawer", "retreat", "reach_handle", "open", "close",
                              "success", "energy", "collision")
TermValues = REWARDS.vector
NUM_TERMS = wp.constant(len(REWARDS.names))

TOY_POLICY = ObsLayout(ARM_TERMS + (ObsTerm("toy_position", "position"), ObsTerm("drawer_opening", "scalar"),
                                    LAST_ACTION))  # 82, the release's
DRAWER_POLICY = ObsLayout(ARM_TERMS + (
    ObsTerm("toy_position", "position"), ObsTerm("handle_position", "position"),
    ObsTerm("handle_rotation", "rotation"), ObsTerm("drawer_opening", "scalar"), LAST_ACTION))  # 94, the release's
PRIVILEGED = (
    ObsTerm("toy_rotation", "rotation"), ObsTerm("toy_linear_velocity", "velocity"),
    ObsTerm("cabinet_position", "position"), ObsTerm("drawer_speed", "scalar"), ObsTerm("toy_in_drawer", "scalar"),
    ObsTerm("toy_mass", "scalar"), ObsTerm("friction", "scalar"),
)
TOY_CRITIC = ObsLayout(TOY_POLICY.terms + PRIVILEGED)
DRAWER_CRITIC = ObsLayout(DRAWER_POLICY.terms + PRIVILEGED)
DrawerColumns = column_struct("DrawerColumns", __name__, TOY_CRITIC, DRAWER_CRITIC)


@wp.struct
class DrawerLayout:
    """The task's constants (world-local indices)."""

    toy_body: int
    tray_body: int
    palm_body: wp.array(dtype=int)  # (agents,)
    retreat: wp.array(dtype=wp.vec3)  # (agents,): the toy arm's retreat point, each arm on its side
    handle_offset: wp.vec3  # the handle bar's centre in the tray's frame
    drawer_coord: int  # the slide's coordinate (0 closed, growing as it opens)
    drawer_dof: int
    drawer_max: float  # its travel
    goal_offset: wp.vec3  # the toy's goal over the open drawer: cabinet + this (env axes)
    tray_inside_center: wp.vec3  # the tray's inside below its rim, in its frame: the toy counts as in
    tray_inside_half: wp.vec3  # the drawer with its centre there, let go
    closed: float  # the drawer counts as closed below this opening
    contact_threshold: float  # N
    toy_column: int  # the toy's and the tray's columns in the fingertip sensor's force matrix
    tray_column: int


@wp.func
def handle_pose(view: SimView, layout: DrawerLayout, base: int):
    tray = base + layout.tray_body
    rotation = body_rotation(view.body_q, tray)
    return body_position(view.body_q, tray) + rotation * layout.handle_offset, rotation


@wp.func
def drawer_opening(view: SimView, layout: DrawerLayout, w: int, coords_per_world: int) -> float:
    return view.joint_q[w * coords_per_world + layout.drawer_coord]


@wp.kernel
def drawer_observations(
    view: SimView,
    layout: DrawerLayout,
    coords_per_world: int,
    dofs_per_world: int,
    subtask_agent: wp.array2d(dtype=int),
    last_actions: wp.array2d(dtype=float),
    cabinet: wp.array(dtype=wp.transform),  # (worlds,) the cabinet's pose this episode
    in_drawer: wp.array(dtype=bool),
    object_params: wp.array2d(dtype=float),  # (worlds, 1 + 1): the toy's mass, friction
    observation: ObservationNoise,
    columns: wp.array(dtype=DrawerColumns),  # (subtasks,)
    obs: wp.array2d(dtype=float),
    critic: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    row = k * subtask_agent.shape[0] + w
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    rng = noise_rng(observation, w, k)
    toy = base + layout.toy_body
    toy_p, rng = noisy_position(body_position(view.body_q, toy), object_noise(observation), rng)
    opening = normalized_joint(drawer_opening(view, layout, w, coords_per_world), 0.0, layout.drawer_max)
    cols = columns[k]
    write_arm_block(view, obs, row, cols.palm_position, cols.palm_rotation, cols.joint_position, cols.joint_velocity,
                    w, agent, layout.palm_body[agent], joint_noise(observation), rng)
    write_vec3(obs, row, cols.toy_position, toy_p)
    if cols.handle_position != ABSENT:  # the drawer subtask's
        handle_p, handle_r = handle_pose(view, layout, base)
        write_vec3(obs, row, cols.handle_position, handle_p)
        write_mat33(obs, row, cols.handle_rotation, handle_r)
    obs[row, cols.drawer_opening] = opening
    write_arm_actions(last_actions, obs, row, cols.last_action, w, agent, view.agent_dofs)
    clip_policy_columns(obs, critic, row, cols.policy_end, observation.clip)
    # Privileged: the toy's orientation and velocity, where the cabinet stands (the toy arm does not
    # observe it although it moves), the drawer's speed, whether the toy is in, the sampled physics.
    write_mat33(critic, row, cols.toy_rotation, body_rotation(view.body_q, toy))
    write_vec3(critic, row, cols.toy_linear_velocity, wp.spatial_top(view.body_qd[toy]))
    write_vec3(critic, row, cols.cabinet_position, wp.transform_get_translation(cabinet[w]))
    critic[row, cols.drawer_speed] = view.joint_qd[w * dofs_per_world + layout.drawer_dof]
    critic[row, cols.toy_in_drawer] = float(in_drawer[w])
    critic[row, cols.toy_mass] = object_params[w, 0]
    critic[row, cols.friction] = object_params[w, 1]
    clip_columns(critic, row, cols.policy_end, cols.critic_end, observation.clip)


@wp.func
def tip_row(w: int, agent: int) -> int:
    """First fingertip row of an arm in the fingertip sensor (4 per arm: if, mf, pf, th)."""
    return (w * 2 + agent) * 4


@wp.kernel
def drawer_success(
    view: SimView,
    layout: DrawerLayout,
    coords_per_world: int,
    subtask_agent: wp.array2d(dtype=int),
    tip_force: wp.array2d(dtype=wp.vec3),  # (worlds * agents * 4, 2): fingertip forces from the toy and the tray
    episode: EpisodeEnd,
    in_drawer: wp.array(dtype=bool),
):
    """The toy is in the drawer while the toy arm (whichever it is: the release always read the
    right arm's fingertips) has let go of it inside the tray, below its rim (the release's 0.2 m of
    the tray's origin also held for a toy left on top of the closed cabinet); success when that and a
    closed drawer hold for ``hold_steps`` consecutive steps."""
    w = wp.tid()
    base = w * view.bodies_per_world
    toy_p = body_position(view.body_q, base + layout.toy_body)
    let_go = released(tip_force, tip_row(w, subtask_agent[w, 0]), layout.toy_column, layout.contact_threshold)
    in_tray = wp.transform_point(wp.transform_inverse(view.body_q[base + layout.tray_body]), toy_p) - \
        layout.tray_inside_center
    inside = let_go and wp.abs(in_tray[0]) < layout.tray_inside_half[0] and \
        wp.abs(in_tray[1]) < layout.tray_inside_half[1] and wp.abs(in_tray[2]) < layout.tray_inside_half[2]
    in_drawer[w] = inside
    closed = drawer_opening(view, layout, w, coords_per_world) < layout.closed
    end_step(episode, w, inside and closed, toy_p[2] < episode.drop_height)


@wp.kernel
def drawer_rewards(
    view: SimView,
    layout: DrawerLayout,
    coords_per_world: int,
    subtask_agent: wp.array2d(dtype=int),
    tips: wp.array(dtype=int),  # (agents * 4,) world-local fingertip bodies, arm by arm (thumb last)
    tip_force: wp.array2d(dtype=wp.vec3),  # (worlds * agents * 4, 2) from the toy and the tray
    tip_total: wp.array(dtype=wp.vec3),
    initial_p: wp.array2d(dtype=wp.vec3),  # (worlds, 1): the toy's start
    cabinet: wp.array(dtype=wp.transform),
    in_drawer: wp.array(dtype=bool),
    success: wp.array(dtype=bool),
    weights: wp.array2d(dtype=float),
    terms: wp.array3d(dtype=float),
    rewards: wp.array2d(dtype=float),
):
    w, k = wp.tid()
    agent = subtask_agent[w, k]
    base = w * view.bodies_per_world
    first_tip = tip_row(w, agent)
    toy_p = body_position(view.body_q, base + layout.toy_body)
    goal = wp.transform_get_translation(cabinet[w]) + layout.goal_offset
    inside = in_drawer[w]
    values = TermValues()
    if k == 0:
        values[REACH] = weighted_fingertip_reach(view, w, tips, 4 * agent, toy_p, 1.5)
        if grasped(tip_force, first_tip, layout.toy_column, layout.contact_threshold):
            values[LIFT] = lift_fraction(toy_p[2], initial_p[w, 0][2], goal[2], 0.05)
            if toy_p[2] > goal[2] - 0.05:
                values[TO_GOAL] = goal_progress(goal, initial_p[w, 0], toy_p)
        if inside:
            values[IN_DRAWER] = 1.0
            palm = body_position(view.body_q, base + layout.palm_body[agent])
            values[RETREAT] = 1.0 / (wp.length(palm - layout.retreat[agent]) + 1e-6)
        values[COLLISION] = touches_other_than(tip_force, tip_total, first_tip, layout.toy_column,
                                               layout.contact_threshold)
    else:
        handle_p, handle_r = handle_pose(view, layout, base)
        index = body_position(view.body_q, base + tips[4 * agent])
        middle = body_position(view.body_q, base + tips[4 * agent + 1])
        values[REACH_HANDLE] = 2.0 / wp.max(wp.length(handle_p - index) + wp.length(handle_p - middle), 1e-6)
        # The hand on the drawer (its handle is part of the tray): any fingertip. The release read the
        # index's alone, and a hooked pull presses the bar with the middle and ring fingertips while
        # the index comes off it (along the scripted pull and hold: on it at 1 step of 18).
        on_drawer = not released(tip_force, first_tip, layout.tray_column, layout.contact_threshold)
        # Never below 0: a hand pressing the closed drawer against its stop (a few mm past it) is not
        # charged for touching it.
        opening = wp.max(drawer_opening(view, layout, w, coords_per_world), 0.0)
        if on_drawer:
            if inside:
                values[OPEN] = layout.drawer_max
                values[CLOSE] = 10.0 * (layout.drawer_max - opening)
            else:
                values[OPEN] = opening
        values[COLLISION] = touches_other_than(tip_force, tip_total, first_tip, layout.tray_column,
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
