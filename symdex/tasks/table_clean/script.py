"""Table-clean's scripted solution: both hands pick their cube top-down and drop it in the tote.

Each hand grasps its cube from the ready pose and carries it over its own half of the tote; the
second waits there until the first cube has dropped in, then lets go too.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..scripting import (CUBE_IN_PALM, HAND_CLOSED, HAND_OPEN, HAND_RELEASE, PlanFollower, palm_down, plan_for_arm,
                         solve_palm_ik)

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from . import TableCleanEnv

# The cube's centre while carried (it hangs 2-3 cm lower): at the tote point's height, where the
# reward pays the carry (above 0.25 m) and counts the visit to the tote point (within 8 cm) that a
# cube needs before it counts as placed; lower (0.22), the script succeeded unpaid for both.
CARRY_HEIGHT = 0.30
CARRY_SETTLE = 8  # steps over the drop point before the hand opens
FALL_STEPS = 6  # steps from the first hand's opening until its cube is out of the second's way


def pick_and_drop(planner: Simulation, cube_p, cube_yaw: float, drop_p, start: np.ndarray,
                  wait: bool = False) -> list[tuple[np.ndarray, str]]:
    """The right arm's waypoints (joints 0-21, hand included) on a cube at ``cube_p``: over it (the
    ready pose's 7 cm above the grasp), down round it, close, up to CARRY_HEIGHT, over ``drop_p``
    (with ``wait``, hovering there until told), open. The fingers point along the cube face normal
    nearest 120 degrees, which keeps joint 6 in reach."""
    yaw = cube_yaw + np.round((np.radians(120) - cube_yaw) / (np.pi / 2)) * np.pi / 2
    rot = palm_down(yaw)

    def palm_for(cube_at, q_from):
        return solve_palm_ik(planner, np.asarray(cube_at) - rot @ CUBE_IN_PALM, rot, q_from)

    q_over = palm_for(np.asarray(cube_p) + [0.0, 0.0, 0.07], start)
    q_grasp = palm_for(cube_p, q_over)
    q_up = palm_for([cube_p[0], cube_p[1], CARRY_HEIGHT], q_grasp)
    stops = [(q_over, HAND_OPEN, "over"), (q_grasp, HAND_OPEN, "descend"), (q_grasp, HAND_CLOSED, "close"),
             (q_up, HAND_CLOSED, "lift")]
    q_drop = palm_for([*drop_p[:2], CARRY_HEIGHT], q_up)
    stops.append((q_drop, HAND_CLOSED, "carry"))
    if wait:
        stops.append((q_drop, HAND_CLOSED, "wait"))
    stops.append((q_drop, HAND_RELEASE, "release"))
    return [(np.concatenate([arm[:6], hand]), phase) for arm, hand, phase in stops]


def scripted_solution(env: TableCleanEnv, world: int, planner: Simulation) -> PlanFollower:
    """The pick and place in world ``world``, planned from where its cubes and tote are now."""
    start = env.start_pose.numpy().astype(np.float64)
    poses = env.sim.body_poses()[world].astype(np.float64)
    cubes = [poses[b] for b in env.layout.cube_body.numpy()]  # subtask first's, then second's
    tote = env.initial_p.numpy()[world, 2].astype(np.float64)
    agents = env.subtask_agent_wp.numpy()[world]
    plans = [None, None]
    for k, cube in enumerate(cubes):
        yaw = 2 * np.arctan2(cube[5], cube[6])
        # Each drops on its own arm's half of the tote.
        plans[agents[k]] = plan_for_arm(env, agents[k], start, lambda view, cube=cube, yaw=yaw, k=k: pick_and_drop(
            planner, view @ cube[:3], view[1, 1] * yaw, view @ tote + [0.0, -0.03, 0.0], start, wait=k == 1))
    first_arm = agents[0]
    first_released = [0]  # steps since the first hand began to open

    def may_leave(arm, phase, there, steps, phases):
        if arm != first_arm:  # asked every step until it lets go itself
            first_released[0] += phases[first_arm] == "release"
        # The arm lags its command (the EMA, the PD): over the tote it settles before letting go.
        if phase == "carry":
            return there > CARRY_SETTLE
        if phase == "wait":
            return there > 0 and first_released[0] > FALL_STEPS
        return there > 0

    return PlanFollower(env, world, plans, may_leave)
