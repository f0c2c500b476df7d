"""Threading's scripted solution: each hand picks its object top-down, then the drill's pin is servoed in.

Each hand pinches its object from above (index finger and thumb), the cube's carries it to the cube
goal, the drill's brings the pin tip in front of the hole and then, servoing on both objects'
poses, lines it up with the hole and pushes it in.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ...sim.symmetry import rotation_matrices
from ..scripting import (HAND_CLOSED, HAND_OPEN, PlanFollower, Servo, palm_down, palm_jacobian, plan_for_arm,
                         solve_palm_ik)
from . import HOUSING_IN_PALM
from .scene import HOLED_HALF, HOUSING, PIN_TIP

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from . import ThreadingEnv

# The grasped cube's centre in the palm frame: 9.25 cm out along the palm's normal, not 10.5. From
# 10.5 the pinch held the cube only on the convex collider's contacts, which draw it up to 11.7 cm
# as the fingers close; on the box-box primitive's (native_ccd off) it stays at 12.9 cm, slides out
# to 14 cm through the lift and carry and drops out of the hand when the carry stops. Reaching 1.25
# cm further down, both hold it (at 10.6 and 12.1 cm) and the pin goes in; 10 cm still drops it on the
# primitive, 9 cm lets the pin tip it in the pinch and out of the hole on the convex collider.
CUBE_IN_GRASP = np.array([0.0925, 0.015, -0.005])
GRASP_YAW = np.pi  # both palms face down with their fingers along -x, as at reset
# Index finger and thumb only: with the middle finger pressing too, the pinch is off its line and
# turns the object 25-35 degrees about the palm's normal as it lifts.
CUBE_PINCH = np.concatenate([HAND_CLOSED[:4] + [0.0, 0.25, 0.0, 0.0], HAND_OPEN[4:12], HAND_CLOSED[12:]])
DRILL_PINCH = np.concatenate([HAND_CLOSED[:4] + [0.0, 0.25, 0.3, 0.2], HAND_OPEN[4:12], HAND_CLOSED[12:]])
LIFT_HEIGHT = 0.2  # m: the grasped part's centre at least this high before it is carried
CARRY_SPEED = 0.75  # of the arm's full rate while carrying: faster, the pinched objects slip
IN_FRONT = 0.08  # m from the cube goal along the hole's axis: where the drill carries the pin tip
SERVO_GAIN = 0.5  # of the least-squares step, each policy step (the arm lags its command)
STANDOFF = 0.07  # m: the pin tip this far out from the cube's centre (2.5 cm out of the hole) until lined up
LINED_UP = 0.01  # m: the pin tip this near the hole's axis goes in (the pin has 9 mm to the hole's walls)
INSERTED = 0.015  # the servo's aim: the pin tip this far from the cube's centre, 3 cm into the hole


def pick_plan(planner: Simulation, at, grasp, hand, carry_to, start: np.ndarray,
              last: str) -> list[tuple[np.ndarray, str]]:
    """The right arm's stops for an object grasped at ``at`` (the grasped part's centre): over it (where
    the arm starts), down round it, close the pinch ``hand``, up 10 cm and to LIFT_HEIGHT at least,
    to ``carry_to``, then ``last`` (the phase holding there)."""
    rotation = palm_down(GRASP_YAW)

    def palm_for(point, q_from):
        return solve_palm_ik(planner, np.asarray(point) - rotation @ grasp, rotation, q_from)

    q_over = palm_for(at + [0.0, 0.0, 0.07], start)
    q_grasp = palm_for(at, q_over)
    q_up = palm_for([at[0], at[1], max(at[2] + 0.1, LIFT_HEIGHT)], q_grasp)
    q_carried = palm_for(carry_to, q_up)
    stops = [(q_over, HAND_OPEN, "over"), (q_grasp, HAND_OPEN, "descend"), (q_grasp, hand, "close"),
             (q_up, hand, "lift"), (q_carried, hand, "carry"), (q_carried, hand, last)]
    return [(np.concatenate([arm[:6], joints]), phase) for arm, joints, phase in stops]


def pin_servo(env: ThreadingEnv, world: int, drill_arm: int, jacobian: np.ndarray):
    """Targets for the drill arm's joints that move the pin tip onto the hole's axis with the pin
    along it, and then in along the axis to INSERTED from the cube's centre, from where both
    objects are now: a damped least-squares step of the palm's Jacobian (taken at the carry pose;
    the drill moves with the palm), added to the arm's command. Until the tip is within LINED_UP
    of the axis (or in the hole) it keeps STANDOFF out; along the axis it moves at most 1 cm a step."""
    layout, palm_body = env.layout, env.sim.robots[drill_arm].palm_body

    def targets(command):
        poses = env.sim.body_poses()[world].astype(np.float64)
        cube, drill, palm = poses[layout.cube_body], poses[layout.drill_body], poses[palm_body]
        cube_r, drill_r = rotation_matrices(cube[3:]), rotation_matrices(drill[3:])
        hole = cube_r[:, 2] * np.sign(cube_r[:, 2] @ (drill[:3] - cube[:3]))  # towards the drill
        tip = drill[:3] + drill_r @ np.asarray(PIN_TIP)
        out = (tip - cube[:3]) @ hole
        across = cube[:3] + out * hole - tip
        # A tip nearer the cube's centre along the axis than the cube's half size is in the hole, and stays in.
        aim = INSERTED if np.linalg.norm(across) < LINED_UP or out < HOLED_HALF else STANDOFF
        error = np.concatenate([across + np.clip(aim - out, -0.01, 0.01) * hole, np.cross(drill_r[:, 0], hole)])
        lever = tip - palm[:3]
        cross = np.array([[0.0, -lever[2], lever[1]], [lever[2], 0.0, -lever[0]], [-lever[1], lever[0], 0.0]])
        tip_jacobian = np.vstack([jacobian[:3] - cross @ jacobian[3:], jacobian[3:]])
        step = np.linalg.solve(tip_jacobian.T @ tip_jacobian + 1e-4 * np.eye(6), tip_jacobian.T @ error)
        moved = command.copy()
        moved[:6] += np.clip(SERVO_GAIN * step, -0.05, 0.05)
        return moved

    return targets


def scripted_solution(env: ThreadingEnv, world: int, planner: Simulation) -> PlanFollower:
    """The pick, carry and servoed insertion in world ``world``, planned from where its cube and drill are now."""
    start = env.start_pose.numpy().astype(np.float64)
    poses = env.sim.body_poses()[world].astype(np.float64)
    cube, drill = poses[env.layout.cube_body], poses[env.layout.drill_body]
    drill_r = rotation_matrices(drill[3:])
    cube_goal = env.cube_goal.numpy()[int(env.element.numpy()[world]), :3].astype(np.float64)
    cube_arm, drill_arm = env.subtask_agent_wp.numpy()[world]
    in_front = cube_goal + IN_FRONT * np.sign(drill[1] - cube[1]) * np.array([0.0, 1.0, 0.0])
    housing = drill[:3] + drill_r @ np.asarray(HOUSING)
    carried_housing = housing + in_front - (drill[:3] + drill_r @ np.asarray(PIN_TIP))
    plans = [None, None]
    plans[cube_arm] = plan_for_arm(env, cube_arm, start, lambda view: pick_plan(
        planner, view @ cube[:3], CUBE_IN_GRASP, CUBE_PINCH, view @ cube_goal, start, "hold"))
    plans[drill_arm] = plan_for_arm(env, drill_arm, start, lambda view: pick_plan(
        planner, view @ housing, np.asarray(HOUSING_IN_PALM), DRILL_PINCH, view @ carried_housing, start, "wait"))
    carried = start.copy()
    carried[22 * drill_arm:22 * drill_arm + 22] = plans[drill_arm][-1][0]
    plans[drill_arm].append((Servo(pin_servo(env, world, drill_arm, palm_jacobian(planner, carried, drill_arm))),
                             "insert"))

    def may_leave(arm, phase, there, steps, phases):
        if phase == "close":  # the fingers close on the object before their commands get where they aim
            return steps > 12
        if phase == "wait":  # the pin comes in once the cube is held at its goal
            return there > 0 and phases[cube_arm] == "hold"
        return there > 0

    return PlanFollower(env, world, plans, may_leave, {"lift": CARRY_SPEED, "carry": CARRY_SPEED})
