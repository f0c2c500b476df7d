"""Handover: the hand beside the bottle picks it up and hands it to the other, which holds it at H.

The release's ``handover`` (tasks.md section 5), its bugs fixed rather than copied: the receiver's
"fingers at rest" target is its own start hand in every world (the release read the configured
default of whichever arm was the receiver, the giver's hand in mirrored worlds), success needs the
paper's 20 consecutive steps (the release's 10), ending the episode, and the giver is paid for
letting go (and its retreat) only once the receiver holds the bottle (the release paid it for
dropping the bottle after 15 steps at H). Other deviations, each for its reason (docs/results.md has
the evidence): H's counter counts the bottle at H within success's 8 cm (the release's 5 cm was
never met by the scripted handover, so its receiver was only ever charged for taking the bottle);
the receiver's reach pays from farther away (its waiting pose was outside the release's bound); the
giver's carry terms (to H, the bottle's axis) count the bottle as carried while it is grasped or,
lifted 1 cm over its start, touched by a fingertip (the release's grasp test alone: the scripted
grasp's thumb leaves the bottle, settled on the palm's face, 5 steps into the carry, which was paid
on 3 of its 31 steps); the receiver starts with its hand pre-shaped for its pinch (closing from open
took too long for the episode); the energy and collision penalties are paid to both slots, ramping
to the paper's final values (the release configures none for this task, the paper lists them for
all); the bottle's randomisation is the paper's final one (mass, position, yaw, friction, pushes,
observation noise) on the project's curriculum (the release has no curriculum and only scales the
mass once at start-up); an episode also ends when the bottle falls off the table; the start poses
are this project's (GIVER_Q, RECEIVER_Q: the release's are for its own arm and hand mount); the
bottle is scene.py's stand-in (the release's mesh is external), 0.25 kg nominal;
the release's tip and distal links are one body here (see kernels). The release's +-1 "mirrored"
flag at the end of its observation, read by no SYMDEX slice, is left out (102 entries, as its
slices).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import warp as wp

from ...config import (Checked, Cosine, Interval, NonNegativeFloat, NonNegativeInterval, PositiveFloat,
                       PositiveInt, PositiveInterval)
from ..base import EnvConfig, Targets, TaskEnv
from ..objects import RandomizedObjects
from ..global_view import ARM_BLOCK, StudentLayout
from . import kernels
from .kernels import CRITIC, GIVER, POLICY, RECEIVER, REWARDS
from .scene import BOTTLE_REST, SCENE

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from ..scripting import PlanFollower

# Frames of the untransformed world (rotations as matrices, columns the frame's axes). H: the
# bottle's axis along +y, towards the receiver (the release's roll -pi/2). K: the receiver's palm
# facing down (its grasping side, palm x, along -z), the fingers (palm z) along +x (the release's
# pitch +pi/2, which with this hand's palm frame is that pose).
HANDOVER_POINT = (0.15, 0.0, 0.25)
HANDOVER_ROTATION = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))
PREGRASP_POINT = (0.15, 0.07, 0.37)
PREGRASP_ROTATION = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0))
BOTTOM, TOP = (0.0, 0.0, -0.08), (0.0, 0.0, 0.07)  # the giver's and the receiver's targets on the bottle
# The right arm's joints 1-6 at reset as the giver and, in a mirrored world, as the receiver (the
# left arm starts from their mirror images). Giver: the palm's grasping side (palm x) towards the
# mirror plane (+y), the thumb's side (palm y) up, the fingers (palm z) along +x; the palm's origin
# (the knuckles) over the nominal bottle's axis in x, its grasping face 1.5 cm out from the bottle's
# side, 0.33 m up: every part of the hand 3 cm over the top of a bottle anywhere in its range.
# Descending 0.255 m puts the bottle between the palm and the thumb, for a wrap grasp of its lower
# half. Receiver: the palm in K's orientation 5 cm over K (tests/test_handover.py checks both).
GIVER_ARM_Q = (0.5311, -0.3518, -0.4455, -2.6085, -1.4901, 3.0941)
RECEIVER_ARM_Q = (1.0562, -0.3762, -0.8313, -2.0407, -1.3527, 1.1681)
# The hands' joints at reset (the right hand's, if mf pf th, four each). The giver's is shaped for
# that grasp: the fingers curled at levels 2-4, the thumb turned across the palm (jth1 just inside
# its upper limit) at the wrist end, so that the bottle fits between thumb and fingers. The
# receiver's is pre-shaped for its pinch, half-way from the giver's shape to where thumb and fingers
# first press the bottle: its "fingers at rest" term holds the hand at its start shape until the
# bottle has been passed on, and at the hand rate of 0.03 rad a step an open start hand took 24
# steps to close on the bottle, against 11 from this one: the scripted handover with it waiting
# open succeeded at step 108 of a 100-step episode, against 95 (docs/results.md). They differ, as the
# release's do, so that each arm's finger target is its own.
GIVER_HAND_Q = (0.0, 0.4, 0.6, 0.6) * 3 + (1.39, 0.0, 0.0, 0.0)
RECEIVER_HAND_Q = (0.0, 0.585, 0.77, 0.735) * 3 + (1.39, 0.19, 0.0, 0.19)
GIVER_Q = GIVER_ARM_Q + GIVER_HAND_Q
RECEIVER_Q = RECEIVER_ARM_Q + RECEIVER_HAND_Q

HandoverRewards = REWARDS.config_class("HandoverRewards", "Handover's reward weights per policy step.")


@dataclass
class HandoverRandomization(Checked):
    """Ranges at the last curriculum stage (the paper's final values, Table 5); stage 0 is each
    range's midpoint, the release's pose."""

    bottle_x: Interval = (0.10, 0.30)  # the release's (0.20, -0.25) start +- 0.10
    bottle_y: Interval = (-0.35, -0.15)
    bottle_yaw: Interval = (-1.57, 1.57)
    bottle_mass: PositiveInterval = (0.1, 0.4)
    friction: NonNegativeInterval = (0.24, 1.6)
    object_force: NonNegativeFloat = 0.5  # N
    object_position_noise: NonNegativeFloat = 0.01  # m, uniform
    joint_position_noise: NonNegativeFloat = 0.005  # rad, normal


@dataclass
class HandoverConfig(Checked):
    env: EnvConfig = field(default_factory=EnvConfig)
    rewards: HandoverRewards = field(default_factory=HandoverRewards)
    randomization: HandoverRandomization = field(default_factory=HandoverRandomization)
    # m: the bottle counts as at H (H's counter, which passes the bottle on and times the giver's
    # terms) within success's radius, not the release's 0.05: the scripted handover holds it 5-6.5 cm
    # off H, where success counts it, and with 0.05 the receiver's taking terms were never paid and
    # its waiting terms penalised the take.
    goal_tolerance: PositiveFloat = 0.08
    goal_cos: Cosine = 0.95  # ... with its axis this close to H's
    success_radius: PositiveFloat = 0.08  # m
    hold_steps: PositiveInt = 20
    grasp_gate: PositiveFloat = 0.15  # m, the giver's palm to the bottle's bottom
    raised_height: float = 0.17  # m, the bottle's centre for the giver's axis term
    drop_height: float = -0.2
    contact_threshold: NonNegativeFloat = 1.0  # N
    # Where the giver's palm goes once it has let go (the right arm's; the release's).
    retreat_point: tuple[float, float, float] = (0.0462, -0.5045, 0.4468)
    # The right arm's 22 joints at reset as the giver and, in a mirrored world, as the receiver (the
    # left arm's mirror them).
    giver_q: tuple[float, ...] = GIVER_Q
    receiver_q: tuple[float, ...] = RECEIVER_Q


class HandoverEnv(TaskEnv):
    scene = SCENE.name
    subtask_names = (GIVER, RECEIVER)  # giver: the right arm's in an unmirrored world
    obs_layout = POLICY
    critic_layout = CRITIC
    obs_columns = kernels.HandoverColumns
    student_layout = StudentLayout(ARM_BLOCK, ("bottle_position", "bottle_rotation", "handover_position",
                                               "handover_rotation"))
    reward_table = REWARDS

    def __init__(self, config: HandoverConfig) -> None:
        self.task = config
        super().__init__(config.env)

    @property
    def config(self) -> HandoverConfig:
        return self.task

    def _reset_pose(self) -> np.ndarray:
        return self._two_role_start(self.task.giver_q, self.task.receiver_q, "handover")

    def _task_setup(self) -> None:
        sim, dev, t = self.sim, self.wp_device, self.task
        rnd = t.randomization
        self.objects = RandomizedObjects(self, ["/World/bottle"],
                                         [(rnd.bottle_x, rnd.bottle_y, rnd.bottle_yaw, BOTTLE_REST)],
                                         [rnd.bottle_mass], rnd.friction, rnd.object_force)
        bottle = self.objects.objects[0]
        mirror = np.array([1.0, -1.0, 1.0])
        retreat = [np.asarray(t.retreat_point) * (1.0 if side < 0 else mirror) for side in self.arm_sides()]
        layout = kernels.HandoverLayout()
        layout.bottle_body = bottle.body
        layout.palm_body = wp.array([r.palm_body for r in sim.robots], dtype=int, device=dev)
        layout.retreat = wp.array(np.asarray(retreat, np.float32), dtype=wp.vec3, device=dev)
        layout.handover_point = wp.vec3(*HANDOVER_POINT)
        layout.handover_rotation = wp.mat33(*np.ravel(HANDOVER_ROTATION))
        layout.pregrasp_point = wp.vec3(*PREGRASP_POINT)
        layout.pregrasp_rotation = wp.mat33(*np.ravel(PREGRASP_ROTATION))
        layout.bottom, layout.top = wp.vec3(*BOTTOM), wp.vec3(*TOP)
        layout.goal_tolerance = t.goal_tolerance
        layout.goal_cos = t.goal_cos
        layout.success_radius = t.success_radius
        layout.grasp_gate = t.grasp_gate
        layout.raised_height = t.raised_height
        layout.contact_threshold = t.contact_threshold
        tips = [b for r in sim.robots for b in r.fingertip_bodies]
        self.tip_sensor = sim.add_contact_sensor(tips, counterparts=[bottle.body])
        (layout.bottle_column,) = sim.counterpart_columns(self.tip_sensor, [bottle.body])
        self.tips = wp.array(tips, dtype=int, device=dev)
        self.layout = layout
        self.view = sim.view()
        n = self.num_envs
        self.initial_p = self.objects.initial_p
        self.object_params = self.objects.params
        self.at_handover_steps = wp.zeros(n, dtype=int, device=dev)
        self.reach_middle = wp.zeros(n, dtype=int, device=dev)
        self._log_views = tuple(wp.to_torch(a) for a in (self.reach_middle, self.success_steps))

    def _task_reset(self, mask: wp.array) -> None:
        wp.launch(kernels.handover_reset, dim=self.num_envs, device=self.wp_device, inputs=[mask],
                  outputs=[self.at_handover_steps, self.reach_middle])

    def _task_observations(self, obs: wp.array, critic: wp.array) -> None:
        wp.launch(kernels.handover_observations, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.view, self.layout, self.subtask_agent_wp, self.element, self.group_view,
                          self.last_actions, self.at_handover_steps, self.reach_middle, self.success_steps,
                          self.object_params, self.observation_noise(), self.columns],
                  outputs=[obs, critic])

    def _task_evaluate(self) -> None:
        t = self.task
        wp.launch(kernels.handover_success, dim=self.num_envs, device=self.wp_device, inputs=[
            self.view, self.layout, self.subtask_agent_wp, self.element, self.group_view,
            self.tip_sensor.force_matrix, self.episode_end(t.hold_steps, t.drop_height)],
            outputs=[self.at_handover_steps, self.reach_middle])
        wp.launch(kernels.handover_rewards, dim=(self.num_envs, self.num_subtasks), device=self.wp_device, inputs=[
            self.view, self.layout, self.subtask_agent_wp, self.element, self.group_view, self.start_pose, self.tips,
            self.tip_sensor.force_matrix, self.tip_sensor.total_force, self.initial_p, self.at_handover_steps,
            self.reach_middle, self.success, self.weights],
            outputs=[self.terms, self.rewards])

    def _task_log(self) -> dict[str, torch.Tensor]:
        """How far the task got: the share of worlds whose bottle has been held at H for 5 steps
        (reach_middle > 0), and of those counting towards success."""
        reach_middle, success_steps = self._log_views
        return {"task/passed": (reach_middle > 0).float().mean(), "task/held": (success_steps > 0).float().mean()}

    def scripted_solution(self, world: int, planner: Simulation) -> PlanFollower:
        """The task's scripted solution (``script.py``) for world ``world``, planned from where it is
        now on ``planner``, a one-world simulation of the scene. Raises PlanError where it cannot be."""
        from .script import scripted_solution

        return scripted_solution(self, world, planner)

    def targets(self) -> Targets:
        """The handover point H, where both hands bring the bottle, as this world's group element moves it."""
        rotations = self.group_view.rotation.numpy().astype(np.float64)[self.element.numpy()]
        return Targets(("handover point",), (rotations @ np.asarray(HANDOVER_POINT))[:, None])

    def _task_arrays(self) -> dict[str, wp.array]:
        return {"initial_p": self.initial_p, "object_params": self.object_params,
                "at_handover_steps": self.at_handover_steps, "reach_middle": self.reach_middle}
