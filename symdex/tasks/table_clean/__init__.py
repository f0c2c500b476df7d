"""Table-clean: both hands put their cube in the tote, the second only after the first.

The release's ``pickObject`` (tasks.md section 1), with its bugs fixed rather than copied: the cubes
rest on the table instead of starting half inside it, success is both cubes inside the tote and let
go for 5 consecutive steps now (the release's counters were cumulative, so a cube knocked out later
still succeeded), the collision penalty reaches its fingertip term in both slots. Ours too: the tote
is a heavy free body (5 kg), so that a reset can place it in every world (the release's is kinematic),
and cube masses are drawn per cube (the release gave every object one draw).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import warp as wp

from ...config import (Checked, Interval, NonNegativeFloat, NonNegativeInterval, PositiveFloat, PositiveInt,
                       PositiveInterval)
from ...sim.scene_description import CLEARANCE
from ..base import READY_Q, EnvConfig, Targets, TaskEnv
from ..objects import RandomizedObjects
from ..global_view import ARM_BLOCK, StudentLayout
from . import kernels
from .kernels import FIRST, FIRST_CRITIC, FIRST_POLICY, REWARDS, SECOND, SECOND_CRITIC, SECOND_POLICY
from .scene import CUBE_HALF, SCENE, TOTE_INNER_HALF, TOTE_MASS, TOTE_RIM

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from ..scripting import PlanFollower

TableCleanRewards = REWARDS.config_class("TableCleanRewards", "Table-clean's reward weights per policy step.")


@dataclass
class TableCleanRandomization(Checked):
    """Ranges at the last curriculum stage; stage 0 is each range's midpoint. Cube_b's are cube_a's
    mirrored (y negated), so the second cube starts on the other arm's side."""

    cube_x: Interval = (0.025, 0.225)  # the release's (0.10, 0.15) start +- the paper's 0.10
    cube_y: Interval = (-0.45, -0.25)
    cube_yaw: Interval = (-1.57, 1.57)  # the paper's orientation range (the release: +-pi)
    tote_x: Interval = (0.06, 0.14)  # the release's last stage
    tote_y: Interval = (-0.05, 0.0)  # towards the first arm, which stays the nearer one
    cube_mass: PositiveInterval = (0.02, 0.2)  # paper Table 5
    friction: NonNegativeInterval = (0.24, 1.6)
    object_force: NonNegativeFloat = 0.5  # N
    object_position_noise: NonNegativeFloat = 0.01  # m, uniform
    joint_position_noise: NonNegativeFloat = 0.005  # rad, normal


@dataclass
class TableCleanConfig(Checked):
    env: EnvConfig = field(default_factory=EnvConfig)
    rewards: TableCleanRewards = field(default_factory=TableCleanRewards)
    randomization: TableCleanRandomization = field(default_factory=TableCleanRandomization)
    tote_point_height: float = 0.30  # T = tote + (0, 0, 0.30)
    wait_offset: tuple[float, float, float] = (0.0, 0.20, 0.30)  # W = tote + this, over the second arm's side
    place_radius: tuple[PositiveFloat, PositiveFloat] = (0.15, 0.20)  # the release's (first, second)
    place_height: float = 0.2
    visit_radius: PositiveFloat = 0.08
    hold_steps: PositiveInt = 5
    drop_height: float = -0.2
    contact_threshold: NonNegativeFloat = 1.0  # N (the release's)
    # Where each arm's palm goes once its cube is placed (the right arm's; the left's is its mirror).
    retreat_point: tuple[float, float, float] = (0.0462, -0.3045, 0.4468)
    tote_mass: PositiveFloat = TOTE_MASS
    # The right arm's 22 joints at reset (the left's mirror them); None (from Python): the default pose.
    ready_q: tuple[float, ...] | None = READY_Q


class TableCleanEnv(TaskEnv):
    scene = SCENE.name
    subtask_names = (FIRST, SECOND)  # first: the right arm's in an unmirrored world
    obs_layout = FIRST_POLICY
    critic_layout = FIRST_CRITIC
    subtask_layouts = {SECOND: (SECOND_POLICY, SECOND_CRITIC)}
    obs_columns = kernels.TableCleanColumns
    # Each arm's cube is the one on its side, whichever slot the arm holds.
    student_layout = StudentLayout(ARM_BLOCK + ("cube_position",), ("tote_position", "goal_point"))
    reward_table = REWARDS

    def __init__(self, config: TableCleanConfig) -> None:
        self.task = config
        super().__init__(config.env)

    @property
    def config(self) -> TableCleanConfig:
        return self.task

    def _reset_pose(self) -> np.ndarray:
        if self.num_agents != 2:  # checked here, as this runs first (before _task_setup)
            raise ValueError(f"table-clean needs two arms, the scene has {self.num_agents}")
        return self._symmetric_start(self.task.ready_q, "table-clean ready_q")

    def _task_setup(self) -> None:
        sim, dev, t = self.sim, self.wp_device, self.task
        rnd = t.randomization
        mirrored_y = (-rnd.cube_y[1], -rnd.cube_y[0])
        self.objects = RandomizedObjects(
            self, ["/World/cube_a", "/World/cube_b", "/World/tote"],
            [(rnd.cube_x, rnd.cube_y, rnd.cube_yaw, CUBE_HALF + CLEARANCE),
             (rnd.cube_x, mirrored_y, rnd.cube_yaw, CUBE_HALF + CLEARANCE),
             (rnd.tote_x, rnd.tote_y, (0.0, 0.0), CLEARANCE)],
            [rnd.cube_mass, rnd.cube_mass, (t.tote_mass, t.tote_mass)], rnd.friction, rnd.object_force)
        cube_a, cube_b, tote = self.objects.objects
        n = self.num_envs
        mirror = np.array([1.0, -1.0, 1.0])
        retreat = [np.asarray(t.retreat_point) * (1.0 if side < 0 else mirror) for side in self.arm_sides()]
        layout = kernels.TableCleanLayout()
        layout.cube_body = wp.array([cube_a.body, cube_b.body], dtype=int, device=dev)
        layout.tote_body = tote.body
        layout.palm_body = wp.array([r.palm_body for r in sim.robots], dtype=int, device=dev)
        layout.retreat = wp.array(np.asarray(retreat, np.float32), dtype=wp.vec3, device=dev)
        layout.tote_point_height = t.tote_point_height
        layout.wait_offset = wp.vec3(*t.wait_offset)
        layout.place_radius = wp.vec2(*t.place_radius)
        layout.place_height = t.place_height
        layout.visit_radius = t.visit_radius
        layout.tote_inner_half = wp.vec2(*TOTE_INNER_HALF)
        layout.tote_rim = TOTE_RIM
        layout.contact_threshold = t.contact_threshold
        self.layout = layout
        self.view = sim.view()
        self.initial_p = self.objects.initial_p
        self.object_params = self.objects.params
        self.tote_point = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.wait_point = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.visited = wp.zeros((n, 2), dtype=int, device=dev)
        self.placed = wp.zeros((n, 2), dtype=int, device=dev)
        self.newly_placed = wp.zeros((n, 2), dtype=int, device=dev)
        tips = [b for r in sim.robots for b in r.fingertip_bodies]
        self.tip_sensor = sim.add_contact_sensor(tips, counterparts=[cube_a.body, cube_b.body])
        layout.cube_column = wp.array(sim.counterpart_columns(self.tip_sensor, [cube_a.body, cube_b.body]), dtype=int,
                                      device=dev)
        self.tips = wp.array(tips, dtype=int, device=dev)
        self._placed_t = wp.to_torch(self.placed)

    def _task_reset(self, mask: wp.array) -> None:
        wp.launch(kernels.table_clean_goal_points, dim=self.num_envs, device=self.wp_device, inputs=[
            mask, self.layout, self.element, self.group_view, self.initial_p],
            outputs=[self.tote_point, self.wait_point, self.visited, self.placed])

    def _task_observations(self, obs: wp.array, critic: wp.array) -> None:
        wp.launch(kernels.table_clean_observations, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.view, self.layout, self.subtask_agent_wp, self.last_actions, self.tote_point,
                          self.wait_point, self.placed, self.object_params, self.observation_noise(),
                          self.columns],
                  outputs=[obs, critic])

    def _task_evaluate(self) -> None:
        t = self.task
        wp.launch(kernels.table_clean_success, dim=self.num_envs, device=self.wp_device, inputs=[
            self.view, self.layout, self.subtask_agent_wp, self.tip_sensor.force_matrix, self.tote_point,
            self.episode_end(t.hold_steps, t.drop_height, ends_on_success=False)],
            outputs=[self.visited, self.placed, self.newly_placed])
        wp.launch(kernels.table_clean_rewards, dim=(self.num_envs, self.num_subtasks), device=self.wp_device, inputs=[
            self.view, self.layout, self.subtask_agent_wp, self.tips, self.tip_sensor.force_matrix,
            self.tip_sensor.total_force, self.initial_p, self.tote_point, self.wait_point, self.placed,
            self.newly_placed, self.weights],
            outputs=[self.terms, self.rewards])

    def _task_log(self) -> dict[str, torch.Tensor]:
        """How far the task got: the share of worlds whose first and second cube count as placed."""
        placed = (self._placed_t >= int(kernels.PLACED_STEPS)).float().mean(dim=0)
        return {"task/first_placed": placed[0], "task/second_placed": placed[1]}

    def scripted_solution(self, world: int, planner: Simulation) -> PlanFollower:
        """The task's scripted solution (``script.py``) for world ``world``, planned from where it is
        now on ``planner``, a one-world simulation of the scene. Raises PlanError where it cannot be."""
        from .script import scripted_solution

        return scripted_solution(self, world, planner)

    def targets(self) -> Targets:
        """The tote point both cubes go to, and the point the second arm waits at until the first is placed."""
        return Targets(("tote point", f"{SECOND}/wait point"),
                       np.stack([self.tote_point.numpy(), self.wait_point.numpy()], axis=1).astype(np.float64))

    def _task_arrays(self) -> dict[str, wp.array]:
        return {"initial_p": self.initial_p, "object_params": self.object_params, "tote_point": self.tote_point,
                "wait_point": self.wait_point, "visited": self.visited, "placed": self.placed,
                "newly_placed": self.newly_placed}
