"""Scripted solutions in the tests: inverse kinematics of a palm pose from the right arm's six
joints, hand shapes, and a follower that drives the arms through the policy's action interface."""

import numpy as np
import torch

from symdex.sim.symmetry import rotation_matrices as quat_to_matrix
from symdex.tasks.base import READY_Q

HAND_OPEN = np.array(READY_Q[6:])  # pre-shaped open round a 7 cm cube (index, middle, ring, thumb)
HAND_CLOSED = np.array([-0.12, 1.22, 0.30, 0.0, 0.03, 1.16, 0.43, 0.0, 0.0, 0.7, 0.3, 0.0, 1.396, 0.63, 0.08, 0.85])
HAND_RELEASE = np.concatenate([HAND_OPEN[:12], [1.396, 0.63, 0.08, 0.2]])
CUBE_IN_PALM = np.array([0.11, 0.015, 0.0])  # the grasped cube's centre in the palm frame


def solve_palm_ik(sim, target_p, target_r, start, point=(0.0, 0.0, 0.0), iterations=200):
    """Damped least squares on the right arm's six joints (robot 0) from ``start`` (44 joints), with
    Newton's FK in the loop (``sim.reset`` moves every world's robots: plan before a run): the palm
    frame's ``point`` at ``target_p`` and its rotation ``target_r``."""
    palm = sim.robots[0].palm_body
    lower, upper = sim.joint_limits()
    q = np.clip(np.asarray(start, dtype=np.float64).copy(), lower, upper)

    def residual(qv):
        sim.reset(np.ones(sim.num_worlds, bool), np.tile(qv, (sim.num_worlds, 1)))
        b = sim.body_poses()[0, palm].astype(np.float64)
        r = quat_to_matrix(b[3:])
        return np.concatenate([b[:3] + r @ point - target_p, 0.1 * (r - target_r).ravel()])

    for _ in range(iterations):
        e = residual(q)
        if np.linalg.norm(e) < 1e-6:
            break
        jac = np.zeros((12, 6))
        for j in range(6):
            dq = np.zeros_like(q)
            dq[j] = 1e-4
            jac[:, j] = (residual(q + dq) - e) / 1e-4
        step = np.linalg.solve(jac.T @ jac + 1e-6 * np.eye(6), -jac.T @ e)
        q[:6] = np.clip(q[:6] + np.clip(step, -0.2, 0.2), lower[:6], upper[:6])
    assert np.linalg.norm(residual(q)) < 1e-4, f"IK did not reach {target_p} (from {start[:6]})"
    return q


MIRROR = np.diag([1.0, -1.0, 1.0])


def plan_for_arm(env, arm, start, plan):
    """One arm's stops from ``plan(view)``, which plans for the right arm on the scene seen through
    ``view`` (points are mapped by it and yaws scaled by its [1, 1]): the right arm plans on the scene
    itself, the left on its mirror image, and takes the mirror image of those joints (of a stop
    planned on the way, see follow_plans, once it is)."""
    if env.arm_sides()[arm] < 0:
        return plan(np.eye(3))
    mirror = env.symmetry.joints(1)

    def mirrored(q):
        return mirror.apply(np.concatenate([q, start[22:]]))[22:]

    return [((lambda e, q=q: mirrored(q(e))) if callable(q) else mirrored(q), phase) for q, phase in plan(MIRROR)]


def palm_down(fingers_yaw):
    """Palm rotation: grasping face down, fingers horizontal along ``fingers_yaw``."""
    return palm_rotation([0.0, 0.0, -1.0], [np.cos(fingers_yaw), np.sin(fingers_yaw), 0.0])


def palm_rotation(normal, fingers):
    """The palm frame's rotation from where its grasping face points (its x) and its fingers (its z)."""
    x, z = np.asarray(normal, dtype=np.float64), np.asarray(fingers, dtype=np.float64)
    return np.column_stack([x, np.cross(z, x), z])


def turn_about(axis, angle):
    """Rotation matrix by ``angle`` about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


class Servo:
    """A stop whose targets follow what the arm sees: ``targets(command)`` (the arm's 22 joint
    commands) is asked every step while the arm is at it."""

    def __init__(self, targets):
        self.targets = targets

    def __call__(self, command):
        return self.targets(command)


def follow_plans(env, plans, may_leave, speeds=None, on_step=None, synchronised=False, passing=()):
    """Drive world 0 through the policy's action interface along one plan per arm: a list of
    (22 joint targets, phase name) stops. A stop's targets may instead be a function of the env,
    planned when the arm moves on to it (from where things are by then), or a Servo, asked every step.
    ``may_leave(arm, phase, there, steps, phases)`` says when an arm moves on from a stop: ``there``
    counts the steps since its command reached the stop (0 until then), ``steps`` those since it left
    the last one, ``phases`` holds every arm's current phase. ``speeds`` caps the action (the share of
    the joint's full rate) in the named phases. ``synchronised``: each arm's six arm joints reach a
    stop together (a straight line in joint space, the path its waypoints were planned on) instead of
    each at its full rate. Stops of the ``passing`` phases are waypoints: the arm moves on once its arm
    joints' command is within a step of one, at full pace (a waypoint reached exactly would cost a
    partial step), the hand shaping on the way. Returns the step success came at (None if the episode
    ended first) and per step the phases and ``on_step``."""
    scale = env.sim.action_scale.numpy().astype(np.float64)
    lower, upper = env.sim.joint_limits()
    speeds = speeds or {}

    stops, there, steps, trace = [0] * len(plans), [0] * len(plans), [0] * len(plans), []
    targets = [None] * len(plans)

    def enter(arm, stop):
        stops[arm], there[arm], steps[arm] = stop, 0, 0
        q = plans[arm][stop][0]
        targets[arm] = None if isinstance(q, Servo) else np.clip(q(env) if callable(q) else q, lower[:22], upper[:22])

    def target(arm, command):
        servo = plans[arm][stops[arm]][0]
        return np.clip(servo(command), lower[:22], upper[:22]) if isinstance(servo, Servo) else targets[arm]

    for arm in range(len(plans)):
        enter(arm, 0)
    for step in range(1, env.max_episode_length + 1):
        command = env.sim.command.numpy()[0].astype(np.float64)
        action = np.zeros(env.num_actions)
        for arm, plan in enumerate(plans):
            arm_joints = slice(22 * arm, 22 * arm + 22)
            while (plan[stops[arm]][1] in passing and stops[arm] < len(plan) - 1
                   and np.all(np.abs(targets[arm] - command[arm_joints])[:6] <= scale[arm_joints][:6])):
                enter(arm, stops[arm] + 1)
            aim = target(arm, command[arm_joints])
            there[arm] = there[arm] + 1 if np.abs(aim - command[arm_joints]).max() < 1e-3 else 0
            steps[arm] += 1
            phases = [p[s][1] for p, s in zip(plans, stops)]
            if stops[arm] < len(plan) - 1 and may_leave(arm, plan[stops[arm]][1], there[arm], steps[arm], phases):
                enter(arm, stops[arm] + 1)
                aim = target(arm, command[arm_joints])
            limit = speeds.get(plan[stops[arm]][1], 1.0)
            delta = (aim - command[arm_joints]) / scale[arm_joints]
            if synchronised:
                delta[:6] /= max(1.0, np.abs(delta[:6]).max())
            action[arm_joints] = np.clip(delta, -limit, limit)
        _, _, dones, extras = env.step(torch.as_tensor(action, dtype=torch.float32)[None])
        trace.append(([p[s][1] for p, s in zip(plans, stops)], on_step(env) if on_step else None))
        if bool(extras["success"][0]):
            return step, trace
        if bool(dones[0]):
            break
    return None, trace


def palm_jacobian(sim, q, arm, step=1e-4):
    """(6, 6): how arm ``arm``'s palm origin (rows 0-2, m) and rotation (rows 3-5, the angular
    velocity's axis-angle, rad) move per radian of each of its six arm joints at ``q`` (44 joints),
    by finite differences through Newton's FK (``sim.reset``: compute it before a run)."""
    palm = sim.robots[arm].palm_body

    def pose(qv):
        sim.reset(np.ones(sim.num_worlds, bool), np.tile(qv, (sim.num_worlds, 1)))
        b = sim.body_poses()[0, palm].astype(np.float64)
        return b[:3], quat_to_matrix(b[3:])

    p0, r0 = pose(q)
    jac = np.zeros((6, 6))
    for j in range(6):
        dq = np.zeros_like(q)
        dq[22 * arm + j] = step
        p, r = pose(q + dq)
        turn = r @ r0.T
        jac[:3, j] = (p - p0) / step
        jac[3:, j] = np.array([turn[2, 1] - turn[1, 2], turn[0, 2] - turn[2, 0], turn[1, 0] - turn[0, 1]]) / (2 * step)
    return jac
