"""Drawer-insert's scripted solution: one hand hooks the handle and pulls, the other drops the toy in.

One hand hooks its fingers behind the handle bar and pulls the drawer open, the other carries the
toy over it and lets go, and once the toy lies in the tray the first pushes the drawer shut.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ...sim.symmetry import rotation_matrices
from ..scripting import HAND_CLOSED, HAND_OPEN, PlanFollower, palm_down, palm_rotation, plan_for_arm, solve_palm_ik

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from . import DrawerInsertEnv

HOOK = np.array([0.0, 1.5, 0.5, 0.5] * 3 + [0.4, 0.3, 0.0, 0.0])  # fingers at right angles to the palm
CURL = HOOK + np.array([0.0, 0.0, 0.2, 0.2] * 3 + [0.0] * 4)  # their tips under the bar
TOY_GRASP = HAND_CLOSED + np.array([0.0, 0.25, 0.0, 0.0] * 3 + [0.0] * 4)  # the toy is narrower than a cube
TOY_IN_PALM = np.array([0.11, 0.015, 0.0])  # the grasped toy's centre in the palm frame
OPEN_TO = 0.15  # m: the tray's inside shows 0.14 m in front of the cabinet
PULL_SPEED = 0.7  # of the arm's full rate: faster, the hooked fingers slip off the bar
DROP_AT = 0.05  # m of opening when the toy arm moves on to drop the toy over the tray
TOY_DROP_HEIGHT = 0.25  # the toy's centre when let go: its bottom clears the front panel's top


def hook_point(planner: Simulation, start: np.ndarray) -> np.ndarray:
    """The hooked fingertips' mean (index, middle, ring) in the palm frame."""
    robot = planner.robots[0]
    q = start.copy()
    q[6:22] = HOOK
    planner.reset(np.ones(planner.num_worlds, bool), np.tile(q, (planner.num_worlds, 1)))
    poses = planner.body_poses()[0].astype(np.float64)
    palm = poses[robot.palm_body]
    rotation = rotation_matrices(palm[3:])
    return np.mean([rotation.T @ (poses[t, :3] - palm[:3]) for t in robot.fingertip_bodies[:3]], axis=0)


def open_and_close(planner: Simulation, cabinet, start: np.ndarray) -> list[tuple[np.ndarray, str]]:
    """The drawer arm's stops, as the right arm's, for a cabinet at ``cabinet``: up clear of the
    cabinet's corner, over the 4 cm behind the handle bar with the palm down and the fingers bent down
    into it, down, curled under the bar, pulled out, pushed shut."""
    point, rotation = hook_point(planner, start), palm_rotation([0.0, 0.0, -1.0], [1.0, 0.0, 0.0])
    gap_x, y = cabinet[0] - 0.17, cabinet[1]  # between the front panel (0.15 from the centre) and the bar

    def hook_at(x, y_, z, q_from):
        return solve_palm_ik(planner, np.array([x, y_, z]), rotation, q_from, point=point)

    stops, q = [], start
    for x, y_, z, phase in ((0.15, y - 0.15, 0.23, "raise"), (0.19, y - 0.07, 0.27, "raise"),
                            (gap_x - 0.01, y, 0.21, "over"), (gap_x, y, 0.16, "in"), (gap_x, y, 0.11, "in"),
                            (gap_x, y, 0.07, "in")):
        q = hook_at(x, y_, z, q)
        stops.append((q, HOOK, phase))
    pulled = hook_at(gap_x - OPEN_TO, y, 0.07, q)
    stops += [(q, CURL, "curl"), (pulled, CURL, "pull"), (pulled, CURL, "opened"),
              (hook_at(gap_x + 0.01, y, 0.07, pulled), CURL, "push")]
    return [(np.concatenate([arm[:6], hand]), phase) for arm, hand, phase in stops]


def pick_and_drop(planner: Simulation, toy, toy_yaw: float, cabinet, start: np.ndarray) -> list[tuple[np.ndarray, str]]:
    """The toy arm's stops, as the right arm's, for a toy at ``toy`` turned ``toy_yaw`` and a cabinet
    at ``cabinet``: over the toy, down round it (fingers across its width), close, up, over the opening
    tray in three legs, let go there (the hand opens on the last leg), up and away."""
    yaw = toy_yaw + np.pi / 2
    yaw += np.round((np.radians(120) - yaw) / np.pi) * np.pi  # the face pair nearest 120 degrees
    rotation = palm_down(yaw)

    def palm_for(at, q_from):
        return solve_palm_ik(planner, np.asarray(at) - rotation @ TOY_IN_PALM, rotation, q_from)

    lifted = np.array([toy[0], toy[1], TOY_DROP_HEIGHT + 0.03])
    drop = np.array([cabinet[0] - 0.17 - OPEN_TO + 0.11, cabinet[1] - 0.05, TOY_DROP_HEIGHT])
    q_over = palm_for(toy + [0.0, 0.0, 0.07], start)
    q_grasp = palm_for(toy, q_over)
    q_up = palm_for(lifted, q_grasp)
    q_first = palm_for(lifted + (drop - lifted) / 3, q_up)
    q_second = palm_for(lifted + 2 * (drop - lifted) / 3, q_first)
    q_drop = palm_for(drop, q_second)
    q_away = palm_for(drop + [0.0, 0.0, 0.06], q_drop)
    stops = [(q_over, HAND_OPEN, "over"), (q_grasp, HAND_OPEN, "descend"), (q_grasp, TOY_GRASP, "close"),
             (q_up, TOY_GRASP, "lift"), (q_first, TOY_GRASP, "carry"), (q_second, TOY_GRASP, "near_tray"),
             (q_drop, HAND_OPEN, "release"), (q_away, HAND_OPEN, "retreat")]
    return [(np.concatenate([arm[:6], hand]), phase) for arm, hand, phase in stops]


def scripted_solution(env: DrawerInsertEnv, world: int, planner: Simulation) -> PlanFollower:
    """The hook, pull, drop and push in world ``world``, planned from where its toy and cabinet are now.
    Done one motion at a time (a policy overlaps them), it takes most of the 100-step episode."""
    start = env.start_pose.numpy().astype(np.float64)
    toy = env.sim.body_poses()[world, env.layout.toy_body].astype(np.float64)
    toy_yaw = 2 * np.arctan2(toy[5], toy[6])
    cabinet = env.cabinet_pose.numpy()[world, :3].astype(np.float64)
    toy_arm = int(env.subtask_agent_wp.numpy()[world, 0])
    plans = [None, None]
    plans[toy_arm] = plan_for_arm(env, toy_arm, start, lambda view: pick_and_drop(
        planner, view @ toy[:3], view[1, 1] * toy_yaw, view @ cabinet, start))
    plans[1 - toy_arm] = plan_for_arm(env, 1 - toy_arm, start, lambda view: open_and_close(
        planner, view @ cabinet, start))
    slide = world * env.sim.coords_per_world + env.cabinet.joints["slide"].coord

    def opening():
        return float(env.sim.state_0.joint_q.numpy()[slide])

    def may_leave(arm, phase, there, steps, phases):
        if arm == toy_arm:  # the fingers close on the toy before their commands get where they aim
            return steps > 12 if phase == "close" else there > 0 and {
                "near_tray": opening() > DROP_AT, "release": steps > 4}.get(phase, True)
        # Curled under the bar, then hold the drawer open until the toy lies let go in the tray.
        return {"curl": steps > 3, "opened": bool(env.in_drawer.numpy()[world])}.get(phase, there > 0)

    return PlanFollower(env, world, plans, may_leave, {"pull": PULL_SPEED})
