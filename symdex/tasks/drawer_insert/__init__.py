"""Drawer-insert: one hand puts the toy in the drawer the other hand opens, then closes.

The release's ``insertDrawer`` (tasks.md section 2), its bugs fixed rather than copied: the toy
counts as let go by whichever arm holds the toy subtask (the release always read the right arm's
fingertips, so mirrored worlds never had to let go), and the energy and collision penalties are paid
(the release configured them for neither slot). The drawer arm's opening and closing terms count any
of its fingertips on the drawer (the release read the index's alone, which a hooked pull lifts off
the bar: the scripted pull was unpaid), and never pay for an opening below 0 (a drawer pressed
against its closed stop charged the hand touching it). Ours too: the drawer has no spring closing it
(see scene.py), and the cabinet, welded to the table, is placed per world at each
reset (its x and y drawn from the release's ranges, mirrored with the world).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import warp as wp

from ...config import (Checked, Interval, NonNegativeFloat, NonNegativeInterval, PositiveFloat, PositiveInt,
                       PositiveInterval)
from ...kernels.randomization import place_fixture, reset_object_joint, set_root_transforms
from ...sim.entities import Articulation
from ..base import READY_Q, EnvConfig, Targets, TaskEnv
from ..objects import RandomizedObjects
from ..global_view import ARM_BLOCK, StudentLayout
from . import kernels
from .kernels import DRAWER, DRAWER_CRITIC, DRAWER_POLICY, REWARDS, TOY, TOY_CRITIC, TOY_POLICY
from .scene import CABINET_POSITION, CABINET_ROT, HANDLE_OFFSET, SCENE, TOY_REST, TRAY_INSIDE

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from ..scripting import PlanFollower

# The right arm's start: the pick-and-place ready pose's open hand, its palm 7 cm above its grasp of
# the toy's nominal place with the fingers 45 degrees off the x-axis: half-way between grasping the
# toy across its width and hooking the handle from above (fingers along x), so whichever arm holds
# which subtask turns its wrist by 45 degrees; clear of the opening drawer.
READY_ARM_Q = (-0.1189, -0.8044, -0.2814, 2.169, -1.8848, -5.1379)
CABINET_ROTATION = (*CABINET_ROT[1:], CABINET_ROT[0])  # x, y, z, w: turned as the scene turns it

DrawerInsertRewards = REWARDS.config_class("DrawerInsertRewards", "Drawer-insert's reward weights per policy step.")


@dataclass
class DrawerInsertRandomization(Checked):
    """Ranges at the last curriculum stage; stage 0 is each range's midpoint."""

    toy_x: Interval = (-0.10, 0.20)  # the release's first stage (its last: -0.20 .. 0.30)
    toy_y: Interval = (-0.50, -0.20)  # the release's last stage
    toy_yaw: Interval = (-1.57, 1.57)  # the paper's orientation range (the release: +-pi)
    cabinet_x: Interval = (0.36, 0.44)  # the release's, every stage
    cabinet_y: Interval = (0.06, 0.14)  # on the drawer arm's side
    toy_mass: PositiveInterval = (0.02, 0.2)  # paper Table 5
    friction: NonNegativeInterval = (0.24, 1.6)
    object_force: NonNegativeFloat = 0.5  # N
    object_position_noise: NonNegativeFloat = 0.01  # m, uniform
    joint_position_noise: NonNegativeFloat = 0.005  # rad, normal


@dataclass
class DrawerInsertConfig(Checked):
    env: EnvConfig = field(default_factory=EnvConfig)
    rewards: DrawerInsertRewards = field(default_factory=DrawerInsertRewards)
    randomization: DrawerInsertRandomization = field(default_factory=DrawerInsertRandomization)
    goal_offset: tuple[float, float, float] = (-0.30, 0.0, 0.18)  # the toy's goal: cabinet + this
    closed: PositiveFloat = 0.1  # m of opening
    hold_steps: PositiveInt = 20
    drop_height: float = -0.2
    contact_threshold: NonNegativeFloat = 1.0  # N
    # The toy arm's retreat point once the toy is in (the right arm's; the release's, out of reach).
    retreat_point: tuple[float, float, float] = (-0.1277, -0.3174, 1.2583)
    ready_q: tuple[float, ...] | None = READY_ARM_Q + READY_Q[6:]  # the right arm's start (None: the default pose)


class DrawerInsertEnv(TaskEnv):
    scene = SCENE.name
    subtask_names = (TOY, DRAWER)  # toy: the right arm's in an unmirrored world
    obs_layout = TOY_POLICY
    critic_layout = TOY_CRITIC
    subtask_layouts = {DRAWER: (DRAWER_POLICY, DRAWER_CRITIC)}
    obs_columns = kernels.DrawerColumns
    student_layout = StudentLayout(ARM_BLOCK, ("toy_position", "drawer_opening", "handle_position", "handle_rotation"))
    reward_table = REWARDS

    def __init__(self, config: DrawerInsertConfig) -> None:
        self.task = config
        super().__init__(config.env)

    @property
    def config(self) -> DrawerInsertConfig:
        return self.task

    def _reset_pose(self) -> np.ndarray:
        if self.num_agents != 2:  # checked here, as this runs first (before _task_setup)
            raise ValueError(f"drawer-insert needs two arms, the scene has {self.num_agents}")
        return self._symmetric_start(self.task.ready_q, "drawer-insert ready_q")

    def _task_setup(self) -> None:
        sim, dev, t = self.sim, self.wp_device, self.task
        rnd = t.randomization
        self.objects = RandomizedObjects(self, ["/World/toy"], [(rnd.toy_x, rnd.toy_y, rnd.toy_yaw, TOY_REST)],
                                         [rnd.toy_mass], rnd.friction, rnd.object_force)
        self.cabinet = Articulation.find(sim, "/World/cabinet")
        if not self.cabinet.fixed or "slide" not in self.cabinet.joints:
            raise ValueError("drawer-insert's cabinet must be welded to the world and have a joint 'slide'")
        slide = self.cabinet.joints["slide"]
        mirror = np.array([1.0, -1.0, 1.0])
        retreat = [np.asarray(t.retreat_point) * (1.0 if side < 0 else mirror) for side in self.arm_sides()]
        layout = kernels.DrawerLayout()
        layout.toy_body = self.objects.objects[0].body
        layout.tray_body = self.cabinet.bodies["tray"]
        layout.palm_body = wp.array([r.palm_body for r in sim.robots], dtype=int, device=dev)
        layout.retreat = wp.array(np.asarray(retreat, np.float32), dtype=wp.vec3, device=dev)
        layout.handle_offset = wp.vec3(*HANDLE_OFFSET)
        layout.drawer_coord, layout.drawer_dof = slide.coord, slide.dof
        layout.drawer_max = slide.upper
        layout.goal_offset = wp.vec3(*t.goal_offset)
        layout.tray_inside_center, layout.tray_inside_half = (wp.vec3(*v) for v in TRAY_INSIDE)
        layout.closed = t.closed
        layout.contact_threshold = t.contact_threshold
        self.layout = layout
        self.view = sim.view()
        n = self.num_envs
        self.initial_p = self.objects.initial_p
        self.object_params = self.objects.params
        self.cabinet_pose = wp.zeros(n, dtype=wp.transform, device=dev)
        self.in_drawer = wp.zeros(n, dtype=bool, device=dev)
        tips = [b for r in sim.robots for b in r.fingertip_bodies]
        self.tip_sensor = sim.add_contact_sensor(tips, counterparts=[layout.toy_body, layout.tray_body])
        layout.toy_column, layout.tray_column = sim.counterpart_columns(self.tip_sensor,
                                                                        [layout.toy_body, layout.tray_body])
        self.tips = wp.array(tips, dtype=int, device=dev)
        self._in_drawer_t = wp.to_torch(self.in_drawer)

    def _task_reset(self, mask: wp.array) -> None:
        sim, rnd = self.sim, self.task.randomization
        wp.launch(place_fixture, dim=self.num_envs, device=self.wp_device, inputs=[
            mask, self.seed, self.reset_counter, self.stage, self.element, self.group_view, wp.vec2(*rnd.cabinet_x),
            wp.vec2(*rnd.cabinet_y), CABINET_POSITION[2], wp.quat(*CABINET_ROTATION)],
            outputs=[self.cabinet_pose])
        self._weld_cabinets()
        slide = self.cabinet.joints["slide"]
        wp.launch(reset_object_joint, dim=self.num_envs, device=self.wp_device, inputs=[
            mask, slide.coord, slide.dof, 0.0, sim.coords_per_world, sim.dofs_per_world],
            outputs=[sim.state_0.joint_q, sim.state_0.joint_qd])

    def _weld_cabinets(self) -> None:
        sim = self.sim
        wp.launch(set_root_transforms, dim=self.num_envs, device=self.wp_device, inputs=[
            self.cabinet_pose, self.cabinet.root_joint, len(sim.world_joint_labels)], outputs=[sim.model.joint_X_p])

    def _task_observations(self, obs: wp.array, critic: wp.array) -> None:
        sim = self.sim
        wp.launch(kernels.drawer_observations, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.view, self.layout, sim.coords_per_world, sim.dofs_per_world, self.subtask_agent_wp,
                          self.last_actions, self.cabinet_pose, self.in_drawer, self.object_params,
                          self.observation_noise(), self.columns],
                  outputs=[obs, critic])

    def _task_evaluate(self) -> None:
        t, sim = self.task, self.sim
        wp.launch(kernels.drawer_success, dim=self.num_envs, device=self.wp_device, inputs=[
            self.view, self.layout, sim.coords_per_world, self.subtask_agent_wp, self.tip_sensor.force_matrix,
            self.episode_end(t.hold_steps, t.drop_height)], outputs=[self.in_drawer])
        wp.launch(kernels.drawer_rewards, dim=(self.num_envs, self.num_subtasks), device=self.wp_device, inputs=[
            self.view, self.layout, sim.coords_per_world, self.subtask_agent_wp, self.tips,
            self.tip_sensor.force_matrix, self.tip_sensor.total_force, self.initial_p, self.cabinet_pose,
            self.in_drawer, self.success, self.weights],
            outputs=[self.terms, self.rewards])

    def _task_log(self) -> dict[str, torch.Tensor]:
        """The share of worlds with the toy let go in the drawer."""
        return {"task/toy_in_drawer": self._in_drawer_t.float().mean()}

    def scripted_solution(self, world: int, planner: Simulation) -> PlanFollower:
        """The task's scripted solution (``script.py``) for world ``world``, planned from where it is
        now on ``planner``, a one-world simulation of the scene. Raises PlanError where it cannot be."""
        from .script import scripted_solution

        return scripted_solution(self, world, planner)

    def targets(self) -> Targets:
        """The toy's goal over the open drawer: the cabinet's place plus the goal offset."""
        cabinet = self.cabinet_pose.numpy()[:, :3].astype(np.float64)
        return Targets((f"{TOY}/goal",), (cabinet + np.asarray(self.task.goal_offset))[:, None])

    def _task_arrays(self) -> dict[str, wp.array]:
        return {"initial_p": self.initial_p, "object_params": self.object_params, "cabinet_pose": self.cabinet_pose,
                "in_drawer": self.in_drawer}

    def _task_state_loaded(self) -> None:
        self._weld_cabinets()
