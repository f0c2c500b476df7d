"""Four-arm-box's scripted solution: the pickers carry their cubes over the open flaps into the box,
the flap arms push their flaps shut.

Each arm plans as arm 0 would on the scene turned back by the group element that takes arm 0 to it.
The second picker waits over its side until the first cube has dropped, both pickers step out of
the way, and the flap arms, which pushed their flaps round their hinges against the opening torque
meanwhile, hold them shut.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ...sim.symmetry import rotation_matrices
from ..observations import PALM_SURFACE_POINT
from ..scripting import (CUBE_IN_PALM, HAND_CLOSED, HAND_OPEN, HAND_RELEASE, PlanError, PlanFollower, palm_down,
                         solve_palm_ik)
from . import FLAP_POINT, FourArmBoxConfig
from .scene import FLAP_OPEN, FOUR_ARM_BOX_OUTER

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from . import FourArmBoxEnv

CARRY_SETTLE = 8  # steps over the drop point before the hand opens
FALL_STEPS = 6  # steps from the first picker's opening until its cube is out of the second's way
FLAT_HAND = np.array(FourArmBoxConfig().flap_ready_q[6:])
# Flap angles the pushing palm passes through on the way shut (rad), then pressing on the shut flap.
FLAP_ARC = (FLAP_OPEN, 1.6, 1.25, 0.9, 0.55, 0.25, 0.0)


def turn(g):
    """R_z(90 g degrees)."""
    c, s = np.round(np.cos(np.pi / 2 * g)), np.round(np.sin(np.pi / 2 * g))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def arm0(sim, joints):
    """All robots' joints for the planning sim: arm 0's ``joints``, the others at their default."""
    q = np.clip(sim.default_q, *sim.joint_limits()).astype(np.float64)
    q[:22] = joints
    return q


def pick_plan(sim, start, cube_p, cube_yaw, drop_p):
    """Arm 0's waypoints (its 22 joints) for a cube at ``cube_p``: over it, down round it, close, up,
    over ``drop_p``, wait there, open, back up and out to its start. The fingers point along the cube
    face normal nearest +y, which keeps the wrist in reach."""
    yaw = cube_yaw + np.round((np.pi / 2 - cube_yaw) / (np.pi / 2)) * np.pi / 2
    rot = palm_down(yaw)

    def palm_for(cube_at, q_from):
        return solve_palm_ik(sim, np.asarray(cube_at) - rot @ CUBE_IN_PALM, rot, q_from)

    q_over = palm_for(cube_p + [0.0, 0.0, 0.07], arm0(sim, start))
    q_grasp = palm_for(cube_p, q_over)
    q_up = palm_for([cube_p[0], cube_p[1], drop_p[2]], q_grasp)
    q_drop = palm_for(drop_p, q_up)
    stops = [(q_over, HAND_OPEN, "over"), (q_grasp, HAND_OPEN, "descend"), (q_grasp, HAND_CLOSED, "close"),
             (q_up, HAND_CLOSED, "lift"), (q_drop, HAND_CLOSED, "carry"), (q_drop, HAND_CLOSED, "wait"),
             (q_drop, HAND_RELEASE, "release"), (q_up, HAND_OPEN, "retreat"), (start, HAND_OPEN, "out")]
    return [(np.concatenate([arm[:6], hand]), phase) for arm, hand, phase in stops]


def flap_plan(sim, start, hinge, closed_u, normal):
    """Arm 0's waypoints for a flap at its -x side: its palm face on the flap's push point, facing it,
    fingers towards the hinge, pushed round the hinge until the flap is shut, then pressing on it.
    ``hinge``, ``closed_u`` (across the box) and ``normal`` (the shut flap's outer face) are the
    flap's, turned into arm 0's frame."""
    def pose(theta, off):
        u = np.cos(theta) * closed_u + np.sin(theta) * normal
        n = np.cos(theta) * normal - np.sin(theta) * closed_u
        x, z = -n, -u
        rot = np.column_stack([x, np.cross(z, x), z])
        return hinge + FLAP_POINT[1] * u + (FLAP_POINT[2] + off) * n, rot

    q = arm0(sim, start)
    stops = []
    arc = [(FLAP_ARC[0], 0.06, "ready"), (FLAP_ARC[0], 0.03, "touch"), (FLAP_ARC[0], 0.03, "hold")]
    for theta, off, phase in arc + [(t, 0.0, "close") for t in FLAP_ARC[1:]] + [(0.0, -0.01, "press")]:
        p, rot = pose(theta, off)
        q = solve_palm_ik(sim, p, rot, q, point=PALM_SURFACE_POINT)
        stops.append((np.concatenate([q[:6], FLAT_HAND]), phase))
    return stops


def plan_world(env: FourArmBoxEnv, sim: Simulation, w: int, roles=("place", "flap")) -> list:
    """The waypoints of every arm of ``roles`` in world ``w`` (the others: None), from where its
    objects are: each arm plans as arm 0 would on the scene turned back by the element that takes
    arm 0 to it."""
    start = env.start_pose.numpy().astype(np.float64)
    poses = env.sim.body_poses()[w].astype(np.float64)
    agent = env.subtask_agent.numpy()[w]
    arm_element = env.arm_elements()
    plans = [None] * 4
    for k, name in enumerate(env.subtask_names):
        arm = agent[k]
        back = turn(-arm_element[arm])
        if not name.startswith(roles):
            continue
        if name.startswith("place"):
            cube = poses[env.layout.cube_body.numpy()[k // 2]]
            yaw = 2 * np.arctan2(cube[5], cube[6]) - np.pi / 2 * arm_element[arm]
            drop = env.goal_point.numpy()[w, k // 2].astype(np.float64)
            plans[arm] = pick_plan(sim, start[:22], back @ cube[:3], yaw, back @ drop)
        else:
            flap = poses[env.layout.flap_body.numpy()[k // 2]]
            box = poses[env.layout.box_body]
            frame = rotation_matrices(box[3:])
            # The flap's hinge frame at rest, shut: its own frame at angle 0 (the hinge turns its +y up).
            side = 1.0 if k == 3 else -1.0
            _, half_y, height = FOUR_ARM_BOX_OUTER
            hinge = box[:3] + frame @ [0.0, side * half_y, height]
            across = frame @ [0.0, -side, 0.0]
            # Arm 1's start is the flap arms' (the arms' joints map identically under the turns).
            plans[arm] = flap_plan(sim, start[22:44], back @ hinge, back @ across, back @ (frame @ [0.0, 0.0, 1.0]))
            if np.linalg.norm(flap[:3] - hinge) >= 1e-3:
                raise PlanError(f"world {w}'s flap {k // 2} is not at its hinge: it does not start shut")
    return plans




def scripted_solution(env: FourArmBoxEnv, world: int, planner: Simulation) -> PlanFollower:
    """Every arm's part in world ``world``, planned from where its cubes and flaps are now: the second
    picker opens its hand FALL_STEPS after the first did, the flap arms press on until both cubes
    are placed and both pickers are out."""
    plans = plan_world(env, planner, world)
    agent = env.subtask_agent.numpy()[world]
    first, second = agent[0], agent[2]
    released_at = [None]  # the episode step the first picker began to open

    def may_leave(arm, phase, there, steps, phases):
        now = int(env.episode_length.numpy()[world])
        if phase == "wait" and arm == second and (released_at[0] is None or now - released_at[0] < FALL_STEPS):
            return False
        if phase == "hold":
            placed = bool((env.placed.numpy()[world] >= 3).all())
            out = all(phases[a] == "out" and follower.there[a] > 0 for a in (first, second))
            if not (placed and out):
                return False
        leaving = there > (CARRY_SETTLE if phase == "carry" else 0)
        if leaving and arm == first and phase == "wait":
            released_at[0] = now
        return leaving

    follower = PlanFollower(env, world, plans, may_leave)
    return follower
