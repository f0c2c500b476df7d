"""Threading: one hand holds up the holed cube, the other threads the drill's pin into its hole.

The release's ``threading`` (tasks.md section 3) with its bugs fixed (the bounded drill orientation
term and the drill progress gated on a grasp, see kernels.REWARDS) and the paper's penalties paid.
Ours: the stand-in cube and drill of scene.py, the cube mass drawn from the paper's
range (the drill's stays 0.5 kg), and the start poses (CUBE_Q, DRILL_Q: each hand pre-shaped over a
top grasp of its object; the release's are for its own arm and hand mount and leave the thumb's
slow swing to the policy, 75 of the episode's 100 steps from our default pose). The drill arm's
palm target is that top grasp of the housing (RIGHT_GRASP_FRAME), and its fingertips reach for the
housing, not for the release's frame on the handle and the drill's origin: on the stand-in that
frame (a pistol grip from behind) lies pi rad and 0.26 m from where the arm starts, puts the 11.3 cm
palm across the 7 cm gap between the battery and the housing (1.8 cm into the battery), and charged
the top grasp that the start sets up 0.96 a step; a first GPU run's drill arm turned its palm
towards it and never moved the drill (docs/results.md). The pin-to-hole term needs the drill's
origin above 0.15 m, not the release's 0.20 (ThreadingConfig.lifted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from ...config import (Checked, Interval, NonNegativeFloat, NonNegativeInterval, PositiveFloat, PositiveInt,
                       PositiveInterval)
from ..base import READY_Q, EnvConfig, Targets, TaskEnv
from ..objects import RandomizedObjects
from ..global_view import ARM_BLOCK, StudentLayout
from ..observations import PALM_SURFACE_POINT
from . import kernels
from .kernels import CRITIC, CUBE, DRILL, POLICY, REWARDS
from .scene import CUBE_REST, DRILL_MASS, DRILL_REST, HOUSING, PIN_TIP, SCENE

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from ..scripting import PlanFollower

ROLLED = (-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))  # x, y, z, w: the cube on its side, its hole along +y
QUARTER = (0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5))  # the drill turned to point its pin at -y
# The right palm's top grasp of the housing (columns: palm x, y, z in the drill frame): its grasping
# face down (-z), its fingers across the housing (-y), the index finger and thumb pinching it with
# the housing's centre at HOUSING_IN_PALM (in the palm frame, 11 cm below the grasping face's plane).
RIGHT_GRASP_FRAME = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
HOUSING_IN_PALM = (0.11, 0.015, 0.0)
# Where that grasp puts the palm's grasping face centre, in the drill frame (the left arm's: its mirror).
RIGHT_GRASP_POINT = tuple((np.asarray(HOUSING) + RIGHT_GRASP_FRAME @ (np.asarray(PALM_SURFACE_POINT)
                                                                    - np.asarray(HOUSING_IN_PALM))).tolist())
# The right arm's joints at reset as the cube arm and, in a mirrored world, as the drill arm (the
# left arm starts from their mirror images): the palm face down, its fingers along -x, over a top
# grasp of the nominal cube (across its solid x faces, clear of the hole; 9.75 cm over it and 1.5 cm
# back) and of the nominal drill's housing (7 cm over it), the hand pre-shaped open as
# table-clean's (tests/test_threading.py checks both).
CUBE_ARM_Q = (0.3171, -0.9916, -1.3302, 0.3348, -1.8919, -4.603)
DRILL_ARM_Q = (0.4513, -1.0018, -1.5832, 0.5255, -2.0877, -4.4333)
CUBE_Q = CUBE_ARM_Q + READY_Q[6:]
DRILL_Q = DRILL_ARM_Q + READY_Q[6:]

ThreadingRewards = REWARDS.config_class("ThreadingRewards", "Threading's reward weights per policy step.")


@dataclass
class ThreadingRandomization(Checked):
    """Ranges at the last curriculum stage (the paper's final: position +-0.05, orientation +-0.75);
    stage 0 is each range's midpoint, the release's start."""

    cube_x: Interval = (0.05, 0.15)
    cube_y: Interval = (-0.35, -0.25)
    cube_yaw: Interval = (-0.75, 0.75)
    drill_x: Interval = (0.10, 0.20)
    drill_y: Interval = (0.15, 0.25)
    drill_yaw: Interval = (-0.75, 0.75)  # about its start, the pin towards -y
    cube_mass: PositiveInterval = (0.1, 0.3)  # paper Table 5
    friction: NonNegativeInterval = (0.24, 1.6)
    object_force: NonNegativeFloat = 0.5  # N
    object_position_noise: NonNegativeFloat = 0.01  # m, uniform
    joint_position_noise: NonNegativeFloat = 0.005  # rad, normal


@dataclass
class ThreadingConfig(Checked):
    env: EnvConfig = field(default_factory=EnvConfig)
    rewards: ThreadingRewards = field(default_factory=ThreadingRewards)
    randomization: ThreadingRandomization = field(default_factory=ThreadingRandomization)
    cube_goal: tuple[float, float, float] = (0.0, -0.15, 0.30)  # the cube on its side there (hole along +y)
    drill_goal: tuple[float, float, float] = (0.0, 0.05, 0.23)  # the drill level there, pin towards -y
    goal_gate: PositiveFloat = 0.1
    threaded: PositiveFloat = 0.03  # m, pin tip to cube centre
    threaded_height: float = 0.2  # m, the cube's centre above the table
    # Cube and drill heights for the pin-to-hole term. The release's drill height, 0.20 m, is 3 cm
    # under the drill's at its goal: the scripted solution's pinched drill, pitched up 9 degrees with
    # the pin in the hole of a cube held 1.5 cm under its goal, has its origin at 0.197-0.213 m over
    # the 20 threaded steps and under 0.20 for the last 5 of them from either start, where a 0.20
    # gate would drop the term from 41 a step to 0. With the cube above 0.25 m and the pin tip
    # within 0.1 m of it, the drill is off the table anyway.
    lifted: tuple[float, float] = (0.25, 0.15)
    hold_steps: PositiveInt = 20
    drop_height: float = -0.2
    contact_threshold: NonNegativeFloat = 1.0  # N
    drill_mass: PositiveFloat = DRILL_MASS
    cube_q: tuple[float, ...] = CUBE_Q
    drill_q: tuple[float, ...] = DRILL_Q


class ThreadingEnv(TaskEnv):
    scene = SCENE.name
    subtask_names = (CUBE, DRILL)  # cube: the right arm's in an unmirrored world
    obs_layout = POLICY
    critic_layout = CRITIC
    obs_columns = kernels.ThreadingColumns
    student_layout = StudentLayout(ARM_BLOCK, ("cube_position", "cube_rotation", "drill_position", "drill_rotation"))
    reward_table = REWARDS

    def __init__(self, config: ThreadingConfig) -> None:
        self.task = config
        super().__init__(config.env)

    @property
    def config(self) -> ThreadingConfig:
        return self.task

    def _reset_pose(self) -> np.ndarray:
        return self._two_role_start(self.task.cube_q, self.task.drill_q, "threading")

    def _task_setup(self) -> None:
        sim, dev, t = self.sim, self.wp_device, self.task
        rnd = t.randomization
        self.objects = RandomizedObjects(
            self, ["/World/holed_cube", "/World/drill"],
            [(rnd.cube_x, rnd.cube_y, rnd.cube_yaw, CUBE_REST, ROLLED),
             (rnd.drill_x, rnd.drill_y, rnd.drill_yaw, DRILL_REST, QUARTER)],
            [rnd.cube_mass, (t.drill_mass, t.drill_mass)], rnd.friction, rnd.object_force)
        cube, drill = self.objects.objects
        mirror = np.diag([1.0, -1.0, 1.0])
        right = [side < 0 for side in self.arm_sides()]
        layout = kernels.ThreadingLayout()
        layout.cube_body, layout.drill_body = cube.body, drill.body
        layout.palm_body = wp.array([r.palm_body for r in sim.robots], dtype=int, device=dev)
        layout.palm_point = wp.vec3(*PALM_SURFACE_POINT)
        layout.grasp_point = wp.array([RIGHT_GRASP_POINT if r else mirror @ RIGHT_GRASP_POINT for r in right],
                                      dtype=wp.vec3, device=dev)
        frames = [RIGHT_GRASP_FRAME if r else mirror @ RIGHT_GRASP_FRAME @ mirror for r in right]
        layout.grasp_frame = wp.array(np.stack(frames).astype(np.float32), dtype=wp.mat33, device=dev)
        layout.housing = wp.vec3(*HOUSING)
        layout.pin_tip = wp.vec3(*PIN_TIP)
        layout.lifted = wp.vec2(*t.lifted)
        layout.goal_gate = t.goal_gate
        layout.threaded = t.threaded
        layout.threaded_height = t.threaded_height
        layout.contact_threshold = t.contact_threshold
        tips = [b for r in sim.robots for b in r.fingertip_bodies]
        self.tip_sensor = sim.add_contact_sensor(tips, counterparts=[cube.body, drill.body])
        layout.cube_column, layout.drill_column = sim.counterpart_columns(self.tip_sensor, [cube.body, drill.body])
        self.layout = layout
        self.view = sim.view()
        self.tips = wp.array(tips, dtype=int, device=dev)
        self.initial_p = self.objects.initial_p
        self.object_params = self.objects.params
        self.cube_goal = self.goal_per_element(t.cube_goal, ROLLED)
        self.drill_goal = self.goal_per_element(t.drill_goal, QUARTER)

    def _task_observations(self, obs: wp.array, critic: wp.array) -> None:
        wp.launch(kernels.threading_observations, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.view, self.layout, self.subtask_agent_wp, self.last_actions, self.object_params,
                          self.observation_noise(), self.columns],
                  outputs=[obs, critic])

    def _task_evaluate(self) -> None:
        t = self.task
        wp.launch(kernels.threading_success, dim=self.num_envs, device=self.wp_device, inputs=[
            self.view, self.layout, self.episode_end(t.hold_steps, t.drop_height)])
        wp.launch(kernels.threading_rewards, dim=(self.num_envs, self.num_subtasks), device=self.wp_device, inputs=[
            self.view, self.layout, self.subtask_agent_wp, self.tips, self.tip_sensor.force_matrix,
            self.tip_sensor.total_force, self.initial_p, self.element, self.cube_goal, self.drill_goal,
            self.success, self.weights],
            outputs=[self.terms, self.rewards])

    def scripted_solution(self, world: int, planner: Simulation) -> PlanFollower:
        """The task's scripted solution (``script.py``) for world ``world``, planned from where it is
        now on ``planner``, a one-world simulation of the scene. Raises PlanError where it cannot be."""
        from .script import scripted_solution

        return scripted_solution(self, world, planner)

    def targets(self) -> Targets:
        """Where the cube and the drill go, as this world's group element moves the goals."""
        return Targets((f"{CUBE}/goal", f"{DRILL}/goal"),
                       np.stack([self._element_goal(self.cube_goal), self._element_goal(self.drill_goal)], axis=1))

    def _task_arrays(self) -> dict[str, wp.array]:
        return {"initial_p": self.initial_p, "object_params": self.object_params}
