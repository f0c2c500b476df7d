"""Box-lift: both hands approach the box from its sides, lift it and hold it at a target pose.

Two subtasks, mirror images of each other: the arm holding subtask k aligns its palm with the box
side facing it and lifts with the other arm. Terms and weights follow the authors' release
(weights per policy step); kernels.REWARDS says where they differ. Two things are ours, as they
depend on the hand and its mount, which the release does not publish: where on the side the palm
goes (PALM_FACE_REAR_HALF: clear of the wrist) and the pose the arms start from (READY_ARM_Q).
A scripted squeeze-and-lift through the action interface succeeds with them (tests/test_box_lift.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import warp as wp

from ...config import (Checked, Interval, NonNegativeFloat, NonNegativeInterval, PositiveFloat, PositiveInt,
                       PositiveInterval)
from ...sim.entities import RigidObject
from ...sim.scene_description import CLEARANCE
from ...sim.simulation import ARM_JOINTS
from ...sim.symmetry import rotation_matrices
from ..base import EnvConfig, Targets, TaskEnv
from ..objects import RandomizedObjects
from ..global_view import ARM_BLOCK, StudentLayout
from ..observations import PALM_SURFACE_POINT
from . import kernels
from .kernels import CRITIC, POLICY, REWARDS
from .scene import SCENE

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from ..scripting import PlanFollower

# The palm's target orientation on the box's -y side, in the box frame (columns: palm x, y, z):
# the grasping side (+x, towards which the fingers flex) against the box, the thumb's side (+y) up,
# the fingers (+z) along the box's +x. This is the release's approach frame.
RIGHT_APPROACH = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# From that centre to the face's wrist end. The arm's flange (radius 0.04) stands 2.9 cm proud of
# the face from 1 cm behind that end, so a palm centred on the side would push it into the box:
# the target puts the face's wrist end at the box edge nearer the arms' bases (box -x), with the
# fingers along the side.
PALM_FACE_REAR_HALF = 0.0475
ARM_CONTACT_LINKS = 5  # arm links 1-5 (the release's collision set)
# The right arm's joints 1-6 at reset: the palm in the target orientation, its grasping face 6 cm
# out from and 15 cm above the nominal box's grasp point. From the release's default pose (made for
# its own hand mount, which is not public) our palms need 66-71 of the episode's 100 steps to reach
# a grasp at the arm's 0.05 rad/step, which leaves too few for the lift and the 20-step hold.
# (tests/test_box_lift.py's solve_palm_ik to that target reproduces it after a robot change.)
READY_ARM_Q = (0.97, -0.697, -0.486, 0.98, 1.69, 0.175)


BoxLiftRewards = REWARDS.config_class("BoxLiftRewards", "Box-lift's reward weights per policy step (kernels.REWARDS).")


@dataclass
class BoxLiftRandomization(Checked):
    """Ranges at the last curriculum stage (paper Table 5; release reset ranges)."""

    box_x: Interval = (0.0, 0.2)
    box_y: Interval = (-0.1, 0.1)
    box_yaw: Interval = (-0.7, 0.7)
    # The box starts at the ranges' midpoint at stage 0 and its spread widens with the curriculum (the
    # paper's "object poses are gradually introduced"): from the ready pose a fixed box is a short reach,
    # while over the full ranges an untrained policy never has both palms in the reward's gate.
    # False draws from the full ranges at every stage.
    pose_follows_curriculum: bool = True
    mass: PositiveInterval = (0.1, 0.5)
    friction: NonNegativeInterval = (0.24, 1.6)
    object_force: NonNegativeFloat = 0.5  # N
    object_position_noise: NonNegativeFloat = 0.01  # m, uniform
    joint_position_noise: NonNegativeFloat = 0.005  # rad, normal


@dataclass
class BoxLiftConfig(Checked):
    env: EnvConfig = field(default_factory=EnvConfig)
    rewards: BoxLiftRewards = field(default_factory=BoxLiftRewards)
    randomization: BoxLiftRandomization = field(default_factory=BoxLiftRandomization)
    goal: tuple[float, float, float] = (0.15, 0.0, 0.18)
    goal_tolerance: PositiveFloat = 0.05  # m, box centre to goal
    goal_angle_tolerance: PositiveFloat = 0.5  # rad, box orientation to the goal's (upright, unrotated)
    hold_steps: PositiveInt = 20
    align_distance: PositiveFloat = 0.1
    align_angle: PositiveFloat = 0.5
    drop_height: float = -0.2  # below the table top: the box fell off
    contact_threshold: NonNegativeFloat = 0.1  # N
    # None (from Python; TOML has no null): the robot's default pose.
    ready_arm_q: tuple[float, float, float, float, float, float] | None = READY_ARM_Q


class BoxLiftEnv(TaskEnv):
    scene = SCENE.name
    subtask_names = ("side_a", "side_b")  # side_a: the right arm's in an unmirrored world
    obs_layout = POLICY
    critic_layout = CRITIC
    obs_columns = kernels.BoxLiftColumns
    # The side facing an arm is that arm's: a global policy reads it per arm.
    student_layout = StudentLayout(ARM_BLOCK[:-1] + ("side_position", "side_rotation", ARM_BLOCK[-1]),
                                   ("box_position", "box_rotation", "box_half_length"))
    reward_table = REWARDS

    def __init__(self, config: BoxLiftConfig) -> None:
        self.task = config
        super().__init__(config.env)

    @property
    def config(self) -> BoxLiftConfig:
        return self.task

    def _reset_pose(self) -> np.ndarray:
        if self.num_agents != 2:  # checked here, as this runs first (before _task_setup)
            raise ValueError(f"box-lift needs two arms, the scene has {self.num_agents}")
        ready = self.task.ready_arm_q
        if ready is not None and len(ready) != ARM_JOINTS:
            raise ValueError(f"box-lift ready_arm_q needs {ARM_JOINTS} values (the right arm's), got {ready}")
        return self._symmetric_start(ready, "box-lift ready_arm_q")

    def _task_setup(self) -> None:
        sim, dev = self.sim, self.wp_device
        rnd = self.task.randomization
        self.box = RigidObject.find(sim, "/World/box")
        half = self.box.half_extents(sim)
        self.objects = RandomizedObjects(self, [self.box.path],
                                         [(rnd.box_x, rnd.box_y, rnd.box_yaw, half[2] + CLEARANCE)], [rnd.mass],
                                         rnd.friction, rnd.object_force, rnd.pose_follows_curriculum)
        n = self.num_envs
        sides = self.arm_sides()  # the right arm faces the box's -y side
        mirror = np.diag([1.0, -1.0, 1.0])
        approach = [RIGHT_APPROACH if side < 0 else mirror @ RIGHT_APPROACH @ mirror for side in sides]
        layout = kernels.BoxLiftLayout()
        layout.box_body = self.box.body
        layout.palm_body = wp.array([r.palm_body for r in sim.robots], dtype=int, device=dev)
        layout.side_sign = wp.array(sides, dtype=float, device=dev)
        layout.approach = wp.array(np.stack(approach).astype(np.float32), dtype=wp.mat33, device=dev)
        layout.palm_point = wp.vec3(*PALM_SURFACE_POINT)
        layout.half_length = half[1]
        layout.grasp_x = PALM_FACE_REAR_HALF - half[0]
        layout.goal = wp.vec3(*self.task.goal)
        self.layout = layout
        self.view = sim.view()
        self.box_half_extents = half
        self.box_coord = self.box.coord
        self.box_body = self.box.bodies(sim)
        self.initial_box_p = self.objects.initial_p.reshape((n,))
        self.object_params = self.objects.params
        self.both_aligned = wp.zeros(n, dtype=bool, device=dev)
        self.palm_distances = wp.zeros((n, self.num_subtasks), dtype=float, device=dev)
        self.box_rise = wp.zeros(n, dtype=float, device=dev)
        self._log_views = tuple(wp.to_torch(a) for a in (self.palm_distances, self.both_aligned, self.box_rise))
        links = [b for r in sim.robots for b in r.link_bodies[1:1 + ARM_CONTACT_LINKS]]
        self.link_force = sim.add_contact_sensor(links).total_force

    def _task_observations(self, obs: wp.array, critic: wp.array) -> None:
        wp.launch(kernels.box_lift_observations, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.view, self.layout, self.subtask_agent_wp, self.last_actions, self.object_params,
                          self.observation_noise(), self.columns],
                  outputs=[obs, critic])

    def _task_evaluate(self) -> None:
        t = self.task
        wp.launch(kernels.box_lift_success, dim=self.num_envs, device=self.wp_device, inputs=[
            self.view, self.layout, t.goal_tolerance, t.goal_angle_tolerance, t.align_distance, t.align_angle,
            self.episode_end(t.hold_steps, t.drop_height)], outputs=[self.both_aligned])
        wp.launch(kernels.box_lift_rewards, dim=(self.num_envs, self.num_subtasks), device=self.wp_device, inputs=[
            self.view, self.layout, self.link_force, ARM_CONTACT_LINKS, t.contact_threshold, self.subtask_agent_wp,
            self.initial_box_p, self.success, self.both_aligned, self.weights],
            outputs=[self.terms, self.rewards, self.palm_distances, self.box_rise])

    def _task_log(self) -> dict[str, torch.Tensor]:
        """Progress in the task's own terms: palm distance to the grasp points (m), the share of
        worlds with both palms aligned (the reward's gate), and how far the box was raised (m)."""
        distance, aligned, rise = self._log_views
        return {"task/palm_distance": distance.mean(), "task/both_aligned": aligned.float().mean(),
                "task/box_rise": rise.mean()}

    def _task_arrays(self) -> dict[str, wp.array]:
        return {"initial_box_p": self.initial_box_p, "object_params": self.object_params}

    def scripted_solution(self, world: int, planner: Simulation) -> PlanFollower:
        """The task's scripted solution (``script.py``) for world ``world``, planned from where it is
        now on ``planner``, a one-world simulation of the scene. Raises PlanError where it cannot be."""
        from .script import scripted_solution

        return scripted_solution(self, world, planner)

    def targets(self) -> Targets:
        """Each subtask's grasp point on the box side facing its arm (kernels.side_frame), and the box's goal."""
        box = self.sim.body_poses()[:, self.box.body].astype(np.float64)
        sides = self.layout.side_sign.numpy()[self.subtask_agent.cpu().numpy()]  # (worlds, subtasks)
        local = np.stack([np.full_like(sides, self.layout.grasp_x), sides * self.layout.half_length,
                          np.zeros_like(sides)], axis=-1)
        grasp = box[:, None, :3] + np.einsum("wij,wkj->wki", rotation_matrices(box[:, 3:]), local)
        goal = np.broadcast_to(np.asarray(self.task.goal, np.float64), (self.num_envs, 1, 3))
        return Targets((*(f"{name}/grasp point" for name in self.subtask_names), "box goal"),
                       np.concatenate([grasp, goal], axis=1))
