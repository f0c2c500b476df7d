"""Bowl-stir's scripted solution: one hand wraps the whisk's handle and stands its head among the
balls in the bowl that the other pushes, and stirs them.

The beater's palm comes down face down over the lying handle, the fingers across it (the index
finger's side towards the knob) and the handle's axis, GRASP_BELOW the whisk's origin, between the
open fingers and the thumb (HANDLE_IN_PALM, in the palm frame: x the grasping face's normal, z along
the fingers). A pinch of the round handle between fingertips and thumb holds it by friction alone,
and it slid and swung out of every pinch tried as the hand lifted and turned it, so the fingers
curl round it instead (WRAP), sweep it off the table and hold it against the palm; the thumb's tip
then closes on the knob and the handle beside the index finger (LOCK), where the stir term's grasp
test wants a thumb. The hand moves on once the whisk's origin is WRAPPED from the palm's face with a
finger pressing on it (5 N).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ...sim.symmetry import rotation_matrices
from ..scripting import PlanError, PlanFollower, palm_down, palm_rotation, plan_for_arm, solve_palm_ik, turn_about
from . import WHISK_HEAD

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from . import BowlStirEnv

HANDLE_IN_PALM = np.array([0.103, 0.012, 0.004])
GRASP_BELOW = 0.03
WRAP = np.array([0.0, 1.6, 1.3, 1.0] * 3 + [1.396, 0.2, 0.45, 0.9])
LOCK = np.concatenate([WRAP[:12], [0.65, -0.1, 0.57, 1.72]])
WRAPPED = 0.035
# From the wrap the hand turns the whisk upright about a horizontal axis across it, head down, while
# it carries it towards the whisk's goal, along RISE_POINTS waypoints planned from where the whisk
# then sits in the hand: the first TURN_SHARE of them turn it (its head's lowest corner HEAD_CLEAR
# over the table), the rest hold it upright with its tip TIP_CLEAR over the table, above the bowl's
# 8 cm rim. There it waits for the bowl, then lowers its tip to 4 cm over the table (the whisk's
# origin at its goal height, over the bowl wherever that is) and circles it about the bowl's axis.
RISE_POINTS, TURN_SHARE, HEAD_CLEAR, TIP_CLEAR = 8, 0.7, 0.015, 0.11
STIR_RADIUS, STIR_POINTS, STIR_TURNS = 0.02, 8, 2
BOWL_THERE = 0.03  # m from its goal: the bowl is there for the whisk to come down into
PUSH_IN_PALM = np.array([0.12, 0.0, 0.04])  # the middle fingertip's front
BOWL_OUTER = 0.113  # the bowl's outer radius 6 cm above the table, where the fingertips push
# The bowl arm lifts its hand off the ready pose before it turns it upright behind the bowl: turning
# from the ready pose, its fingers swept through the bowl and, at the last stage, knocked it away.
RAISE = 0.08
SETTLE = {"descend": 3, "lower": 1}  # steps a stop is held after its command is reached
PASSING = ("reach", "raise", "rise", "stir")  # waypoints, moved on from within a step
ARM_STARTS = [None, (-0.1675, -0.7996, -0.7767, 1.4033, -1.567, -4.735), (0.0, -0.5, -1.0, 0.0, -1.0, 0.0)]


def reach(sim, point, rotation, q_from):
    """Palm IK from the previous pose, or else from one of a few arm starts (a push faces sideways)."""
    for start in ARM_STARTS:
        q0 = np.array(q_from, dtype=np.float64)
        if start is not None:
            q0[:6] = start
        try:
            return solve_palm_ik(sim, point, rotation, q0)
        except PlanError:
            continue
    raise PlanError(f"no arm start reaches {np.round(point, 3).tolist()}")


def upright(rotation, axis_in_palm):
    """The palm's ``rotation`` turned (the least) so that the whisk's axis, held at ``axis_in_palm``,
    points up."""
    axis = rotation @ axis_in_palm
    if axis[2] > 1 - 1e-9:
        return rotation
    return turn_about(np.cross(axis, [0.0, 0.0, 1.0]), np.arccos(np.clip(axis[2], -1.0, 1.0))) @ rotation


def planner_palm(planner, q):
    """The right arm's palm (position, rotation) at joints ``q`` (44), by the planner's FK."""
    planner.reset(np.ones(1, bool), q[None])
    p = planner.body_poses()[0, planner.robots[0].palm_body].astype(np.float64)
    return p[:3], rotation_matrices(p[3:])


def pushing_palm(centre, d):
    """The palm (origin, rotation) whose middle fingertip's front touches the outer wall of a bowl at
    ``centre`` 6 cm above the table, to push it along the horizontal unit ``d``: upright behind it,
    the grasping face along ``d``, fingers down."""
    rot = palm_rotation(d, [0.0, 0.0, -1.0])
    return np.array([centre[0], centre[1], 0.06]) - d * BOWL_OUTER - rot @ PUSH_IN_PALM, rot


def push_the_bowl(planner, bowl, goal, start, legs=6):
    """The right arm's stops on a bowl at ``bowl``: the hand raised RAISE off the start, upright
    behind the bowl (fingers down), down to 6 cm over the table, then along the line to ``goal`` in
    ``legs`` pieces, 1 cm past it."""
    d = np.append((np.asarray(goal[:2]) - bowl[:2]) / np.linalg.norm(np.asarray(goal[:2]) - bowl[:2]), 0.0)
    rot = palm_rotation(d, [0.0, 0.0, -1.0])

    def contact(centre):
        return pushing_palm(centre, d)[0]

    palm = planner_palm(planner, start)
    q = reach(planner, palm[0] + [0.0, 0.0, RAISE], palm[1], start)
    stops = [(q, "raise")]
    q = reach(planner, contact(bowl) - 0.02 * d + [0.0, 0.0, 0.10], rot, q)
    stops.append((q, "over"))
    q = reach(planner, contact(bowl) - 0.02 * d, rot, q)
    stops.append((q, "descend"))
    for i in range(1, legs + 1):
        q = reach(planner, contact(bowl + (np.asarray(goal) - bowl) * i / legs) + 0.01 * d * i / legs, rot, q)
        stops.append((q, "push"))
    return [(np.concatenate([arm[:6], start[6:22]]), phase) for arm, phase in stops]


def scripted_solution(env: BowlStirEnv, world: int, planner: Simulation) -> PlanFollower:
    """The wrap, stir and push in world ``world``, each arm planned as the right arm on the scene seen
    through its view (the left arm's joints are the mirror image), the stops after the grasp planned
    on arrival from where the whisk then sits in the hand, the bowl then lies."""
    sim, layout, tip = env.sim, env.layout, env.task.head_tip
    mirror = env.symmetry.joints(1)
    start = env.start_pose.numpy().astype(np.float64)
    beater_arm, bowl_arm = (int(a) for a in env.subtask_agent.numpy()[world])
    beater_palm = sim.robots[beater_arm].palm_body
    bowl_goal = env.targets().points[world, 1]
    tips = env.tip_sensor.force_matrix.shape[0] // env.num_envs  # each world's rows, world by world
    held = {}

    def pose(view, body):
        """A body's pose in the world seen through ``view``: position and rotation."""
        p = sim.body_poses()[world, body].astype(np.float64)
        return view @ p[:3], view @ rotation_matrices(p[3:]) @ view

    def command_of(arm):
        """An arm's 22 joint commands as the right arm's (robot 0), with the other arm's start."""
        command = sim.command.numpy()[world].astype(np.float64)
        return np.concatenate([command[:22] if env.arm_sides()[arm] < 0 else mirror.apply(command)[:22], start[22:]])

    def whisk_in_palm(view):
        """The beater's palm (position, rotation) and the whisk's origin and axis in the palm frame."""
        palm, palm_r = pose(view, beater_palm)
        whisk, whisk_r = pose(view, layout.whisk_body)
        return palm, palm_r, palm_r.T @ (whisk - palm), palm_r.T @ whisk_r[:, 2]

    def beater(view):
        whisk, whisk_r = pose(view, layout.whisk_body)
        axis = whisk_r[:, 2]  # head to handle
        rot = palm_down(np.arctan2(axis[1], axis[0]) - np.pi / 2)  # fingers across the handle
        handle = whisk - axis * GRASP_BELOW
        q_over = reach(planner, handle + [0.0, 0.0, 0.05] - rot @ HANDLE_IN_PALM, rot, start)
        q_grasp = reach(planner, handle - rot @ HANDLE_IN_PALM, rot, q_over)
        goal = view @ np.asarray(env.task.whisk_goal)

        def rise(k):
            def plan(_):
                if k == 0:
                    palm, palm_r, origin_in, axis_in = whisk_in_palm(view)
                    axis, origin = palm_r @ axis_in, palm + palm_r @ origin_in
                    across = np.cross(axis * [1.0, 1.0, 0.0], [0.0, 0.0, 1.0])
                    q, held["rise"] = command_of(beater_arm), []
                    for i in range(1, RISE_POINTS + 1):
                        share = i / RISE_POINTS
                        up = np.pi / 2 * min(1.0, share / TURN_SHARE)
                        r = turn_about(across, up - np.arcsin(np.clip(axis[2], -1.0, 1.0))) @ palm_r
                        height = max(origin[2], HEAD_CLEAR + tip * np.sin(up) + WHISK_HEAD[1] * np.cos(up))
                        if share >= TURN_SHARE:
                            r, height = upright(r, axis_in), max(height, TIP_CLEAR + tip)
                        to = origin[:2] + share * (goal[:2] - origin[:2])
                        q = reach(planner, np.array([to[0], to[1], height]) - r @ origin_in, r, q)
                        held["rise"].append(q)
                return np.concatenate([held["rise"][k][:6], LOCK])
            return plan

        def lower(_):
            _, palm_r, held["origin"], axis_in = whisk_in_palm(view)
            held["r"] = upright(palm_r, axis_in)
            bowl, _ = pose(view, layout.bowl_body)
            held["centre"] = np.array([bowl[0], bowl[1], goal[2]])
            held["q"] = reach(planner, held["centre"] - held["r"] @ held["origin"], held["r"], command_of(beater_arm))
            return np.concatenate([held["q"][:6], LOCK])

        def stir(k):
            def plan(_):
                a = 2 * np.pi * k / STIR_POINTS
                at = held["centre"] + STIR_RADIUS * np.array([np.cos(a), np.sin(a), 0.0])
                return np.concatenate([reach(planner, at - held["r"] @ held["origin"], held["r"], held["q"])[:6], LOCK])
            return plan

        return ([(np.concatenate([q_over[:6], start[6:22]]), "reach"),
                 (np.concatenate([q_grasp[:6], start[6:22]]), "descend"),
                 (np.concatenate([q_grasp[:6], WRAP]), "close")]
                + [(rise(k), "rise" if k < RISE_POINTS - 1 else "above") for k in range(RISE_POINTS)]
                + [(lower, "lower")] + [(stir(k % STIR_POINTS), "stir") for k in range(STIR_TURNS * STIR_POINTS + 1)])

    def bowl_plan(view):
        bowl, _ = pose(view, layout.bowl_body)
        return push_the_bowl(planner, bowl, view @ np.asarray(env.task.bowl_goal), start)

    plans = [None, None]
    plans[beater_arm] = plan_for_arm(env, beater_arm, start, beater)
    plans[bowl_arm] = plan_for_arm(env, bowl_arm, start, bowl_plan)

    def may_leave(arm, phase, there, steps, phases):
        if phase == "close":
            _, _, origin_in, _ = whisk_in_palm(np.eye(3))
            rows = slice(world * tips + 4 * beater_arm, world * tips + 4 * beater_arm + 3)
            pressing = np.linalg.norm(env.tip_sensor.force_matrix.numpy()[rows, layout.whisk_column], axis=-1)
            return origin_in[0] < WRAPPED and pressing.max() > 5.0
        if phase == "above":
            return there > 0 and np.linalg.norm(pose(np.eye(3), layout.bowl_body)[0] - bowl_goal) < BOWL_THERE
        return there > SETTLE.get(phase, 0)

    return PlanFollower(env, world, plans, may_leave, passing=PASSING, synchronised=True)
