"""Four-arm box: two arms put a cube each in a box whose flaps the other two hold open, then shut.

The paper's C4 demonstration (tasks.md section 6), which gives no sizes, forces, rewards or success
rule; ours, with reasons:

- Scene (scene.py, ``four_arm_box``): four right-handed arms at the sides of a 1.2 m
  square table, a 4 kg cardboard box of 0.24 x 0.24 x 0.14 m at its centre (heavy, so that a flap
  arm's push does not slide it) with two 0.235 x 0.118 m flaps hinged on the tops of two opposite
  walls, and two 0.072 m cubes (table-clean's, so its grasp carries over) in front of the picking arms,
  carried straight in between the open flaps.
- Force: a constant opening torque on each hinge, 0.1 N m at stage 0 growing to 0.25 N m (the
  flap's own weight gives at most 0.03 N m): it holds a flap open at its 1.9 rad stop, and shutting
  it takes about 3 N at the push point, 8 cm out on the flap.
- Roles: in the untransformed world arm 0 (-x) places cube_a, arm 1 (-y) works flap_a, arm 2 (+x)
  places cube_b, arm 3 (+y) works flap_b. The group element g of a world turns the whole start (box,
  cubes, goal points) by g quarter turns and hands subtask k to arm k + g: four subtask policies,
  each seeing every one of the four arms' places. The pickers are sequenced as in table-clean (the
  second waits over its half of the box until the first cube is in), so the hands never meet.
- Rewards (kernels.REWARDS): table-clean's picking terms; a flap arm's bounded palm reach to its
  flap's push point, the flap kept open until both cubes are placed, then the share of the way shut
  and a bonus per step shut; a success bonus; energy and fingertip collision penalties ramping to the
  paper's final values.
- Goals: each cube's drop point 0.33 m over the box, 3 cm from its centre towards its picker (the
  carrying hand clears the open flaps' edges at 0.25 m, and a cube released a few cm short of it,
  as a lagging arm does, still lands inside); the second cube waits 0.22 m out over its own side
  until the first is in.
  A cube counts as placed after 3 steps let go in the box within 8 cm (x, y) of its drop point.
- Success: both cubes placed and still let go in the box, and both flaps below 0.15 rad, for 10
  consecutive steps; it ends the episode. A cube below the table ends it too. A scripted solution
  (tests/test_four_arm_box.py) succeeds from all four rotations after about 155 steps.
- Episodes: 200 policy steps (10 s); resets uniform over the four rotations.
- Curriculum: the cube and box poses, the cube masses, friction, pushes and the observation noise
  widen to their ranges at the last stage, as in the two-arm tasks, and so does the opening torque.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import warp as wp

from ...config import (Checked, Interval, NonNegativeFloat, NonNegativeInterval, PositiveFloat, PositiveInt,
                       PositiveInterval)
from ...groups import quarter_turn_z
from ...kernels.randomization import reset_object_joint
from ...sim.entities import Articulation
from ...sim.scene_description import CLEARANCE
from ...sim.simulation import SimConfig, SolverConfig
from ..base import EnvConfig, Targets, TaskEnv
from ..objects import RandomizedObjects
from ..observations import PALM_SURFACE_POINT
from ..table_clean.scene import CUBE_HALF
from . import kernels
from .kernels import (FLAP, FLAP_A, FLAP_B, FLAP_CRITIC, FLAP_POLICY, PICK, PICK_CRITIC, PICK_POLICY, PLACE_FIRST,
                      PLACE_SECOND, REWARDS)
from .scene import BOX_INNER_HALF, FLAP_THICKNESS, FOUR_ARM_BOX_MASS, FOUR_ARM_BOX_OUTER, SCENE

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from ..scripting import PlanFollower

FLAP_POINT = (0.0, 0.08, FLAP_THICKNESS)  # the push point on a flap's outer face, 8 cm from its hinge (flap frame)
SUBTASKS = (PLACE_FIRST, FLAP_A, PLACE_SECOND, FLAP_B)  # subtask k is arm k's in an untransformed world
# Arm 0 as a picker: palm face down 7 cm above its grasp of the nominal cube_a, fingers along +y
# (table-clean's hand pre-shape); as a flap arm (its flap at -x, a quarter turn back from flap_a):
# palm face 6 cm off the open flap's push point, facing it. The arms' starts in an untransformed
# world are these, on arms 0 and 1, and their half-turn images on arms 2 and 3.
PICK_READY_Q = (-0.5841, -0.7495, -0.6069, 0.9914, -1.4923, -4.8316,
                -0.12, 1.05, 0.15, 0.0, 0.03, 1.0, 0.27, 0.0, 0.0, 0.7, 0.3, 0.0, 1.396, 0.63, 0.08, 0.55)
# The flap arm's hand flat (its default), fingers down towards the hinge and the wrist clear above the
# flap's free edge (beside the flap the wrist's capsule would knock it shut): the palm pushes it round.
FLAP_READY_Q = (0.0, -0.289, -0.342, 0.0, 0.2763, -4.7124,
                0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.27, 0.0, 0.0, 0.0)

FourArmBoxRewards = REWARDS.config_class("FourArmBoxRewards", "The four-arm box task's reward weights per step.")


def four_arm_env() -> EnvConfig:
    """The task's episode settings: resets uniform over C4's four elements, 10 s episodes and the
    elliptic friction cones that exact quarter-turn symmetry needs."""
    return EnvConfig(mirror_probability=0.75, episode_length=200,
                     sim=SimConfig(solver=SolverConfig(cone="elliptic", nconmax=160, njmax=640)))


@dataclass
class FourArmBoxRandomization(Checked):
    """Ranges at the last curriculum stage (untransformed frame); stage 0 is each range's midpoint.
    Cube_b's are cube_a's turned half a turn."""

    cube_x: Interval = (-0.30, -0.24)  # between the box (its side at -0.12) and arm 0
    cube_y: Interval = (-0.05, 0.05)
    cube_yaw: Interval = (-1.57, 1.57)
    box_x: Interval = (-0.02, 0.02)
    box_y: Interval = (-0.02, 0.02)
    box_yaw: Interval = (-0.1, 0.1)
    cube_mass: PositiveInterval = (0.02, 0.2)  # paper Table 5
    friction: NonNegativeInterval = (0.24, 1.6)
    flap_torque: tuple[NonNegativeFloat, NonNegativeFloat] = (0.1, 0.25)  # N m, stage 0 and the last stage
    object_force: NonNegativeFloat = 0.5  # N, on each cube and the box
    object_position_noise: NonNegativeFloat = 0.01  # m, uniform
    joint_position_noise: NonNegativeFloat = 0.005  # rad, normal


@dataclass
class FourArmBoxConfig(Checked):
    env: EnvConfig = field(default_factory=four_arm_env)
    rewards: FourArmBoxRewards = field(default_factory=FourArmBoxRewards)
    randomization: FourArmBoxRandomization = field(default_factory=FourArmBoxRandomization)
    # Goal points from the box's start (untransformed): each cube's drop point over the box, on its
    # picker's side of the centre, high enough that the hand carrying it clears the open flaps' edges
    # (0.25 m); the second cube's waiting point over its side, outside.
    drop_offsets: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-0.03, 0.0, 0.33),
                                                                                    (0.03, 0.0, 0.33))
    wait_offset: tuple[float, float, float] = (0.22, 0.0, 0.38)
    # A placed picker's palm goes here (box start + this, the first picker's; the second's is its
    # half-turn image), out of the flaps' way.
    retreat_offset: tuple[float, float, float] = (-0.30, 0.0, 0.35)
    place_radius: PositiveFloat = 0.08
    flap_shut: PositiveFloat = 0.15  # rad
    hold_steps: PositiveInt = 10
    drop_height: float = -0.2
    contact_threshold: NonNegativeFloat = 1.0  # N
    box_mass: PositiveFloat = FOUR_ARM_BOX_MASS
    # Arm 0's 22 joints at reset as a picker and as a flap arm (see PICK_READY_Q); None (from Python):
    # the default pose.
    pick_ready_q: tuple[float, ...] | None = PICK_READY_Q
    flap_ready_q: tuple[float, ...] | None = FLAP_READY_Q


class FourArmBoxEnv(TaskEnv):
    scene = SCENE.name
    space = quarter_turn_z()
    subtask_names = SUBTASKS
    obs_layout = PICK_POLICY
    critic_layout = PICK_CRITIC
    subtask_layouts = {name: (FLAP_POLICY, FLAP_CRITIC) for name in (FLAP_A, FLAP_B)}
    obs_columns = kernels.FourArmColumns
    reward_table = REWARDS

    def __init__(self, config: FourArmBoxConfig) -> None:
        self.task = config
        super().__init__(config.env)

    @property
    def config(self) -> FourArmBoxConfig:
        return self.task

    def _reset_pose(self) -> np.ndarray:
        if self.num_agents != 4:  # checked here, as this runs first (before _task_setup)
            raise ValueError(f"the four-arm box task needs four arms, the scene has {self.num_agents}")
        t = self.task
        # Arm 1's flap pose is arm 0's for its flap a quarter turn back: the arms' joints map identically.
        starts = {arm: q for arm, q in ((0, t.pick_ready_q), (1, t.flap_ready_q)) if q is not None}
        return self._start_pose(starts, (2,), "four-arm box ready poses")

    def _task_setup(self) -> None:
        sim, dev, t = self.sim, self.wp_device, self.task
        rnd = t.randomization
        turned_x, turned_y = (-rnd.cube_x[1], -rnd.cube_x[0]), (-rnd.cube_y[1], -rnd.cube_y[0])
        self.objects = RandomizedObjects(
            self, ["/World/cube_a", "/World/cube_b", "/World/box/carcass"],
            [(rnd.cube_x, rnd.cube_y, rnd.cube_yaw, CUBE_HALF + CLEARANCE),
             (turned_x, turned_y, rnd.cube_yaw, CUBE_HALF + CLEARANCE),
             (rnd.box_x, rnd.box_y, rnd.box_yaw, CLEARANCE)],
            [rnd.cube_mass, rnd.cube_mass, (t.box_mass, t.box_mass)], rnd.friction, rnd.object_force)
        cube_a, cube_b, box = self.objects.objects
        self.box = Articulation.find(sim, "/World/box")
        hinges = [self.box.joints.get(f"hinge_{f}") for f in ("a", "b")]
        if None in hinges or self.box.fixed:
            raise ValueError("the four-arm box must float and have joints 'hinge_a' and 'hinge_b'")
        flaps = [self.box.bodies["flap_a"], self.box.bodies["flap_b"]]
        layout = kernels.FourArmLayout()
        layout.role = wp.array([PICK, FLAP, PICK, FLAP], dtype=int, device=dev)
        layout.item = wp.array([0, 0, 1, 1], dtype=int, device=dev)
        layout.picker = wp.array([0, 2], dtype=int, device=dev)
        layout.cube_body = wp.array([cube_a.body, cube_b.body], dtype=int, device=dev)
        layout.flap_body = wp.array(flaps, dtype=int, device=dev)
        layout.flap_coord = wp.array([h.coord for h in hinges], dtype=int, device=dev)
        layout.flap_dof = wp.array([h.dof for h in hinges], dtype=int, device=dev)
        layout.box_body = box.body
        layout.palm_body = wp.array([r.palm_body for r in sim.robots], dtype=int, device=dev)
        retreat = np.asarray(t.retreat_offset)
        half_turn = self.space(2).matrix() @ retreat
        layout.retreat = wp.array(np.array([retreat, np.zeros(3), half_turn, np.zeros(3)], np.float32),  # flaps: none
                                  dtype=wp.vec3, device=dev)
        layout.drop_offset = wp.array(np.asarray(t.drop_offsets, np.float32), dtype=wp.vec3, device=dev)
        layout.wait_offset = wp.vec3(*t.wait_offset)
        layout.flap_point = wp.vec3(*FLAP_POINT)
        layout.palm_point = wp.vec3(*PALM_SURFACE_POINT)
        layout.flap_open = hinges[0].upper
        layout.flap_shut = t.flap_shut
        layout.box_inner_half = BOX_INNER_HALF
        layout.box_rim = FOUR_ARM_BOX_OUTER[2]
        layout.place_radius = t.place_radius
        layout.contact_threshold = t.contact_threshold
        tips = [b for r in sim.robots for b in r.fingertip_bodies]
        items = [cube_a.body, flaps[0], cube_b.body, flaps[1]]
        self.tip_sensor = sim.add_contact_sensor(tips, counterparts=items)
        layout.item_column = wp.array(sim.counterpart_columns(self.tip_sensor, items), dtype=int, device=dev)
        self.layout = layout
        self.hinges = hinges
        self.view = sim.view()
        n = self.num_envs
        self.tips = wp.array(tips, dtype=int, device=dev)
        self.initial_p = self.objects.initial_p
        self.object_params = self.objects.params
        self.goal_point = wp.zeros((n, 2), dtype=wp.vec3, device=dev)
        self.wait_point = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.placed = wp.zeros((n, 2), dtype=int, device=dev)
        self.newly_placed = wp.zeros((n, 2), dtype=int, device=dev)
        self._placed_t = wp.to_torch(self.placed)

    def _task_reset(self, mask: wp.array) -> None:
        sim = self.sim
        for hinge in self.hinges:  # open, at rest against the stop
            wp.launch(reset_object_joint, dim=self.num_envs, device=self.wp_device, inputs=[
                mask, hinge.coord, hinge.dof, hinge.upper, sim.coords_per_world, sim.dofs_per_world],
                outputs=[sim.state_0.joint_q, sim.state_0.joint_qd])
        wp.launch(kernels.four_arm_goal_points, dim=self.num_envs, device=self.wp_device, inputs=[
            mask, self.layout, self.element, self.group_view, self.initial_p],
            outputs=[self.goal_point, self.wait_point, self.placed])

    def _task_pre_physics(self) -> None:
        wp.launch(kernels.flap_torques, dim=self.num_envs, device=self.wp_device, inputs=[
            self.layout, self.stage, wp.vec2(*self.task.randomization.flap_torque), self.sim.dofs_per_world],
            outputs=[self.sim.control.joint_f])

    def _task_observations(self, obs: wp.array, critic: wp.array) -> None:
        wp.launch(kernels.four_arm_observations, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.view, self.layout, self.sim.coords_per_world, self.subtask_agent_wp, self.last_actions,
                          self.goal_point, self.wait_point, self.placed, self.object_params, self.observation_noise(),
                          self.columns],
                  outputs=[obs, critic])

    def _task_evaluate(self) -> None:
        t, sim = self.task, self.sim
        wp.launch(kernels.four_arm_success, dim=self.num_envs, device=self.wp_device, inputs=[
            self.view, self.layout, sim.coords_per_world, self.subtask_agent_wp, self.tip_sensor.force_matrix,
            self.goal_point, self.episode_end(t.hold_steps, t.drop_height)], outputs=[self.placed, self.newly_placed])
        wp.launch(kernels.four_arm_rewards, dim=(self.num_envs, self.num_subtasks), device=self.wp_device, inputs=[
            self.view, self.layout, sim.coords_per_world, self.subtask_agent_wp, self.element, self.group_view,
            self.tips, self.tip_sensor.force_matrix, self.tip_sensor.total_force, self.initial_p, self.goal_point,
            self.wait_point, self.placed, self.newly_placed, self.success, self.weights],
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
        """Each picker's drop point in the box, and the second picker's waiting point until the first is placed."""
        drops = self.goal_point.numpy().astype(np.float64)
        return Targets((f"{PLACE_FIRST}/drop point", f"{PLACE_SECOND}/drop point", f"{PLACE_SECOND}/wait point"),
                       np.concatenate([drops, self.wait_point.numpy()[:, None].astype(np.float64)], axis=1))

    def _task_arrays(self) -> dict[str, wp.array]:
        return {"initial_p": self.initial_p, "object_params": self.object_params, "goal_point": self.goal_point,
                "wait_point": self.wait_point, "placed": self.placed, "newly_placed": self.newly_placed}
