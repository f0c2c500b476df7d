"""Handover's scripted solution: the giver brings the bottle to H, the receiver takes it.

The giver goes down round the bottle (closing on the way), closes until its thumb and a finger
press, carries it to its handover pose and opens once the receiver holds it. The receiver waits
until the giver has grasped, comes over the bottle's handover pose, and once the giver's command
has arrived comes down onto the bottle where it then is and closes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ...sim.symmetry import rotation_matrices
from ..scripting import PlanFollower, palm_rotation, plan_for_arm, solve_palm_ik, turn_about
from . import GIVER_Q, HANDOVER_POINT, RECEIVER_Q

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from . import HandoverEnv

GIVER_GRASP = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # the start pose's palm frame
# The bottle's centre in the palm frame at the grasp: 9 cm out along the palm's normal (the thumb's
# tip reaches it there), 6 cm towards the thumb's side (the palm's origin as low as the ring finger
# clears the table: the hand round the bottle's lowest part, leaving its top half to the receiver)
# and 12 mm behind the knuckles (nearer the thumb, which closes on it as the fingers do).
GRASP_IN_PALM = np.array([0.09, 0.06, -0.012])
# The hand shape at which thumb and fingers first press the bottle in that grasp (measured; the
# receiver's pinch is the same). The giver's hand closes to 60 % of the way from its start shape
# while it slides down round the bottle; the receiver's starts half-way (RECEIVER_Q) and keeps that
# shape while it comes down onto the bottle, across its axis.
CONTACT = np.array([0.0, 0.77, 0.94, 0.87] * 3 + [1.39, 0.38, 0.0, 0.38])
CLOSED = np.array([0.0, 1.0, 1.0, 0.9] * 3 + [1.39, 1.0, 0.0, 0.6])
SQUEEZE = 0.1  # rad a hand joint closes further once grasped, to hold on through the carry
# Lifted, the bottle slides onto the palm's face (the thumb sweeps it there) and settles with its
# axis along the palm's y: its centre's place in the palm from then on.
SETTLED_IN_PALM = np.array([0.049, 0.045, -0.024])
# The giver's palm at handover: facing down and forward, the fingers 34 degrees up along +x. Of the
# poses that put the settled bottle within 3 cm of H with its axis within 12 degrees of H's (z-cos
# 0.98, H's counter and success need 0.95), the one the arm reaches from the grasp with the least
# travel of its busiest joint (joint 6's 1.5 rad, 31 steps at the action rate; turned exactly onto
# H's axis it is 2 rad): found by minimising that travel over the arm's joints offline.
CARRY_NORMAL, CARRY_FINGERS = np.array([0.56, 0.19, -0.80]), np.array([0.82, -0.07, 0.56])
CARRY_OFFSET = np.array([-0.012, -0.019, -0.018])  # the bottle's centre from H
# The receiver's pinch on the bottle at H: the point of the bottle's axis 6.5 cm from its centre
# towards the cap sits 9 cm out along the palm's normal and 12 mm behind the knuckles (as in the
# giver's grasp), its thumb's side towards the giver; the palm is turned 45 degrees about the axis
# from facing down, which keeps its wrist clear of the giver's forearm. It waits 5 cm above that
# while the giver comes.
RECEIVER_ALONG, RECEIVER_TURN, RECEIVER_BACK = 0.065, np.radians(-45.0), 0.05
PINCH_IN_PALM = np.array([0.09, 0.0, -0.012])


def part_closed(share):
    """The hand ``share`` of the way from the giver's start shape to CONTACT."""
    return np.asarray(GIVER_Q[6:]) + share * (CONTACT - np.asarray(GIVER_Q[6:]))


def carry_palm():
    """CARRY_NORMAL and CARRY_FINGERS as a rotation (the fingers made orthogonal to the normal)."""
    x = CARRY_NORMAL / np.linalg.norm(CARRY_NORMAL)
    z = CARRY_FINGERS - CARRY_FINGERS @ x * x
    return palm_rotation(x, z / np.linalg.norm(z))


def line_of_poses(planner: Simulation, start_q, waypoints, rotation) -> list[np.ndarray]:
    """The right arm's joints along straight palm paths through ``waypoints`` (5 cm apart at most)."""
    q, plan = start_q, []
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        for t in np.linspace(0, 1, int(np.ceil(np.linalg.norm(b - a) / 0.05)) + 1)[1:]:
            q = solve_palm_ik(planner, (1 - t) * a + t * b, rotation, q)
            plan.append(q[:6])
    return plan


def receiver_pinch(planner: Simulation, at, axis, q_from, back: float = 0.0) -> np.ndarray:
    """The receiver's arm joints (as the right arm's) for its pinch on a bottle centred at ``at``
    with its axis along ``axis`` (towards the cap), raised ``back`` off it."""
    y = -axis / np.linalg.norm(axis)
    down = np.array([0.0, 0.0, -1.0]) + y[2] * y  # straight down, square to the axis
    down /= np.linalg.norm(down)
    rotation = turn_about(axis, RECEIVER_TURN) @ palm_rotation(down, np.cross(down, y))
    palm = at + RECEIVER_ALONG * axis - rotation @ PINCH_IN_PALM
    q = solve_palm_ik(planner, palm, rotation, q_from)
    return (solve_palm_ik(planner, palm - back * down, rotation, q) if back else q)[:6]


def scripted_solution(env: HandoverEnv, world: int, planner: Simulation) -> PlanFollower:
    """The handover in world ``world``, each arm planned as the right arm on the scene seen through
    its view (the left arm's joints are the mirror image), the carry and the receiver's pinch planned
    on arrival from where the bottle then is."""
    sim, mirror = env.sim, env.symmetry.joints(1)
    space = env.space(int(env.element.numpy()[world])).matrix()
    start = env.start_pose.numpy().astype(np.float64)
    giver, receiver = (int(a) for a in env.subtask_agent[world])
    bottle_body = env.layout.bottle_body
    tips = env.tip_sensor.force_matrix.shape[0] // env.num_envs  # each world's rows, world by world
    tip_rows = [slice(world * tips + 4 * a, world * tips + 4 * a + 4) for a in (giver, receiver)]
    carried = {}

    def pressing(k):
        """Whether subtask k's arm has its thumb and a finger on the bottle (the env's grasp test)."""
        force = np.linalg.norm(env.tip_sensor.force_matrix.numpy()[tip_rows[k], 0], axis=-1)
        return bool(force[3] > 1.0 and force[:3].max() > 1.0)

    def seen(view, body):
        """A body's pose in the world seen through ``view``: position and rotation."""
        pose = sim.body_poses()[world, body].astype(np.float64)
        return view @ pose[:3], view @ rotation_matrices(pose[3:]) @ view

    def command_of(arm):
        """An arm's 22 joint commands as the right arm's (robot 0)."""
        command = sim.command.numpy()[world].astype(np.float64)
        return command[:22] if arm == 0 else mirror.apply(command)[:22]

    def giver_plan(view):
        bottle, _ = seen(view, bottle_body)
        palm, _ = seen(view, sim.robots[giver].palm_body)
        grasp = bottle - GIVER_GRASP @ GRASP_IN_PALM
        descent = line_of_poses(planner, start, [palm, np.array([grasp[0], grasp[1], palm[2]]), grasp], GIVER_GRASP)

        def carry(_):
            # From the palm as it grasped: the bottle, settled in it, within reach of H.
            command = command_of(giver)
            palm_rotation_now = seen(view, sim.robots[giver].palm_body)[1]
            palm_at_h = carry_palm() @ GIVER_GRASP.T @ palm_rotation_now
            at = np.asarray(HANDOVER_POINT) + CARRY_OFFSET - palm_at_h @ SETTLED_IN_PALM
            arm = solve_palm_ik(planner, at, palm_at_h, np.concatenate([command, start[22:]]))[:6]
            carried["target"] = np.concatenate([arm, command[6:] + np.clip(CLOSED - command[6:], -SQUEEZE, SQUEEZE)])
            return carried["target"]

        return ([(np.concatenate([q, part_closed(0.6)]), "descend") for q in descent[:-1]]
                + [(np.concatenate([descent[-1], CLOSED]), "close"), (carry, "carry"),
                   (lambda _: np.concatenate([carried["target"][:6], GIVER_Q[6:]]), "release")])

    def receiver_plan(view):
        handover = view @ space @ (np.asarray(HANDOVER_POINT) + CARRY_OFFSET), view @ space @ carry_palm()[:, 1]
        over = receiver_pinch(planner, *handover, np.concatenate([RECEIVER_Q, start[22:]]), RECEIVER_BACK)
        pinch = {}

        def down(_):
            at, rotation = seen(view, bottle_body)
            seed = np.concatenate([command_of(receiver), start[22:]])
            pinch["arm"] = receiver_pinch(planner, at, rotation[:, 2], seed)
            return np.concatenate([pinch["arm"], RECEIVER_Q[6:]])

        return [(np.asarray(RECEIVER_Q), "wait"), (np.concatenate([over, RECEIVER_Q[6:]]), "over"), (down, "down"),
                (lambda _: np.concatenate([pinch["arm"], CLOSED]), "take")]

    plans = [None, None]
    plans[giver] = plan_for_arm(env, giver, start, giver_plan)
    plans[receiver] = plan_for_arm(env, receiver, start, receiver_plan)

    def may_leave(arm, phase, there, steps, phases):
        # Every test reads the env's state at the step's start, so neither arm's decision waits on
        # the other's (the mirrored world steps its arms in the other order).
        if phase in ("close", "wait"):
            return pressing(0)
        if phase == "carry":
            return pressing(1)
        if phase == "over":
            return "target" in carried and np.abs(command_of(giver) - carried["target"]).max() < 1e-3
        return there > 0

    return PlanFollower(env, world, plans, may_leave, synchronised=True, passing=("descend",))
