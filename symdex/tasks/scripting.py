"""Scripted solutions: plans of joint targets that solve a task through the policy's own action
interface, for the tests (the task is solvable as configured) and the dashboard (what a task looks
like before any policy exists).

An arm's plan is a list of stops, (22 joint targets, phase name), planned by inverse kinematics of
its palm on a planner (a one-world ``Simulation`` of the task's scene, so that planning leaves the
env's worlds alone). ``PlanFollower`` drives one world of an env along one plan per arm, one action
a step; ``follow_plans`` runs a whole episode of it. Each task's ``script`` module plans its
solution from where a world's objects are (``TaskEnv.scripted_solution``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ..sim.symmetry import rotation_matrices as quat_to_matrix
from .base import READY_Q

if TYPE_CHECKING:
    from ..sim.simulation import Simulation
    from .base import TaskEnv

HAND_OPEN = np.array(READY_Q[6:])  # pre-shaped open round a 7 cm cube (index, middle, ring, thumb)
HAND_CLOSED = np.array([-0.12, 1.22, 0.30, 0.0, 0.03, 1.16, 0.43, 0.0, 0.0, 0.7, 0.3, 0.0, 1.396, 0.63, 0.08, 0.85])
HAND_RELEASE = np.concatenate([HAND_OPEN[:12], [1.396, 0.63, 0.08, 0.2]])
CUBE_IN_PALM = np.array([0.11, 0.015, 0.0])  # the grasped cube's centre in the palm frame
MIRROR = np.diag([1.0, -1.0, 1.0])


class PlanError(ValueError):
    """A scripted solution cannot be planned from this start (a pose out of the arm's reach)."""


def solve_palm_ik(sim: Simulation, target_p, target_r, start, point=(0.0, 0.0, 0.0), iterations=200) -> np.ndarray:
    """Damped least squares on the right arm's six joints (robot 0) from ``start`` (all robots'
    joints), with Newton's FK in the loop (``sim.reset`` moves every world's robots: a planner's):
    the palm frame's ``point`` at ``target_p`` and its rotation ``target_r``. Raises PlanError
    where it does not get there."""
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
    if np.linalg.norm(residual(q)) >= 1e-4:
        raise PlanError(f"the palm cannot reach {np.round(target_p, 3).tolist()} (from arm joints "
                        f"{np.round(start[:6], 2).tolist()})")
    return q


def plan_for_arm(env: TaskEnv, arm: int, start: np.ndarray, plan: Callable[[np.ndarray], list]) -> list:
    """One arm's stops from ``plan(view)``, which plans for the right arm on the scene seen through
    ``view`` (points are mapped by it and yaws scaled by its [1, 1]): the right arm plans on the scene
    itself, the left on its mirror image, and takes the mirror image of those joints (of a stop
    planned on the way, see PlanFollower, once it is)."""
    if env.arm_sides()[arm] < 0:
        return plan(np.eye(3))
    mirror = env.symmetry.joints(1)

    def mirrored(q):
        return mirror.apply(np.concatenate([q, start[22:]]))[22:]

    return [((lambda e, q=q: mirrored(q(e))) if callable(q) else mirrored(q), phase) for q, phase in plan(MIRROR)]


def palm_down(fingers_yaw: float) -> np.ndarray:
    """Palm rotation: grasping face down, fingers horizontal along ``fingers_yaw``."""
    return palm_rotation([0.0, 0.0, -1.0], [np.cos(fingers_yaw), np.sin(fingers_yaw), 0.0])


def palm_rotation(normal, fingers) -> np.ndarray:
    """The palm frame's rotation from where its grasping face points (its x) and its fingers (its z)."""
    x, z = np.asarray(normal, dtype=np.float64), np.asarray(fingers, dtype=np.float64)
    return np.column_stack([x, np.cross(z, x), z])


def turn_about(axis, angle: float) -> np.ndarray:
    """Rotation matrix by ``angle`` about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def palm_jacobian(sim: Simulation, q: np.ndarray, arm: int, step: float = 1e-4) -> np.ndarray:
    """(6, 6): how arm ``arm``'s palm origin (rows 0-2, m) and rotation (rows 3-5, the angular
    velocity's axis-angle, rad) move per radian of each of its six arm joints at ``q`` (all robots'
    joints), by finite differences through Newton's FK (``sim.reset``: a planner's)."""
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


class Servo:
    """A stop whose targets follow what the arm sees: ``targets(command)`` (the arm's 22 joint
    commands) is asked every step while the arm is at it."""

    def __init__(self, targets: Callable[[np.ndarray], np.ndarray]) -> None:
        self.targets = targets

    def __call__(self, command: np.ndarray) -> np.ndarray:
        return self.targets(command)


MayLeave = Callable[[int, str, int, int, list[str]], bool]
"""``may_leave(arm, phase, there, steps, phases)``: whether an arm moves on from its stop."""


class PlanFollower:
    """Drives world ``world`` of ``env`` through the policy's action interface along one plan per
    arm: a list of (22 joint targets, phase name) stops. A stop's targets may instead be a function
    of the env, planned when the arm moves on to it (from where things are by then), or a Servo,
    asked every step. ``may_leave(arm, phase, there, steps, phases)`` says when an arm moves on from
    a stop: ``there`` counts the steps since its command reached the stop (0 until then), ``steps``
    those since it left the last one, ``phases`` holds every arm's current phase. ``speeds`` caps
    the action (the share of the joint's full rate) in the named phases. ``synchronised``: each
    arm's six arm joints reach a stop together (a straight line in joint space, the path its
    waypoints were planned on) instead of each at its full rate. Stops of the ``passing`` phases
    are waypoints: the arm moves on once its arm joints' command is within a step of one, at full
    pace (a waypoint reached exactly would cost a partial step), the hand shaping on the way."""

    def __init__(self, env: TaskEnv, world: int, plans: Sequence[list], may_leave: MayLeave,
                 speeds: dict[str, float] | None = None, synchronised: bool = False,
                 passing: Sequence[str] = ()) -> None:
        self.env, self.world, self.plans, self.may_leave = env, world, plans, may_leave
        self.speeds, self.synchronised, self.passing = speeds or {}, synchronised, tuple(passing)
        self._scale = env.sim.action_scale.numpy().astype(np.float64)
        self._lower, self._upper = env.sim.joint_limits()
        self.stops, self.there, self.steps = [0] * len(plans), [0] * len(plans), [0] * len(plans)
        self._targets: list[np.ndarray | None] = [None] * len(plans)
        for arm in range(len(plans)):
            self._enter(arm, 0)

    @property
    def phases(self) -> list[str]:
        return [plan[stop][1] for plan, stop in zip(self.plans, self.stops)]

    def _enter(self, arm: int, stop: int) -> None:
        self.stops[arm], self.there[arm], self.steps[arm] = stop, 0, 0
        q = self.plans[arm][stop][0]
        self._targets[arm] = None if isinstance(q, Servo) else np.clip(q(self.env) if callable(q) else q,
                                                                       self._lower[:22], self._upper[:22])

    def _target(self, arm: int, command: np.ndarray) -> np.ndarray:
        servo = self.plans[arm][self.stops[arm]][0]
        if isinstance(servo, Servo):
            return np.clip(servo(command), self._lower[:22], self._upper[:22])
        return self._targets[arm]

    def action(self) -> np.ndarray:
        """The world's action (all arms' joints) for the coming step, from its joint commands now."""
        command = self.env.sim.command.numpy()[self.world].astype(np.float64)
        action = np.zeros(self.env.num_actions)
        for arm, plan in enumerate(self.plans):
            arm_joints = slice(22 * arm, 22 * arm + 22)
            scale = self._scale[arm_joints]
            while (plan[self.stops[arm]][1] in self.passing and self.stops[arm] < len(plan) - 1
                   and np.all(np.abs(self._targets[arm] - command[arm_joints])[:6] <= scale[:6])):
                self._enter(arm, self.stops[arm] + 1)
            aim = self._target(arm, command[arm_joints])
            self.there[arm] = self.there[arm] + 1 if np.abs(aim - command[arm_joints]).max() < 1e-3 else 0
            self.steps[arm] += 1
            if self.stops[arm] < len(plan) - 1 and self.may_leave(arm, plan[self.stops[arm]][1], self.there[arm],
                                                                   self.steps[arm], self.phases):
                self._enter(arm, self.stops[arm] + 1)
                aim = self._target(arm, command[arm_joints])
            limit = self.speeds.get(plan[self.stops[arm]][1], 1.0)
            delta = (aim - command[arm_joints]) / scale
            if self.synchronised:
                delta[:6] /= max(1.0, np.abs(delta[:6]).max())
            action[arm_joints] = np.clip(delta, -limit, limit)
        return action


def follow_plans(follower: PlanFollower, on_step: Callable[[Any], Any] | None = None) -> tuple[int | None, list]:
    """Run ``follower``'s world through an episode (the env's other worlds get zero actions).
    Returns the step success came at (None if the episode ended first) and per step the phases and
    ``on_step(env)``."""
    env, world, trace = follower.env, follower.world, []
    for step in range(1, env.max_episode_length + 1):
        actions = np.zeros((env.num_envs, env.num_actions))
        actions[world] = follower.action()
        _, _, dones, extras = env.step(torch.as_tensor(actions, dtype=torch.float32))
        trace.append((follower.phases, on_step(env) if on_step else None))
        if bool(extras["success"][world]):
            return step, trace
        if bool(dones[world]):
            break
    return None, trace
