"""Bowl-stir: one hand pushes the bowl of balls to the middle and holds it, the other stirs them with a whisk.

The release's ``stirBowl`` (tasks.md section 4) with its bugs fixed rather than copied: the three
balls start apart on the bowl's floor (the release's overlapped, and burst apart at every reset);
success ends the episode and its bonus is paid once (see kernels.REWARDS), and it needs the stirring
position held for ``hold_steps`` steps with every ball still in the bowl (the release counted any
single step); the stir term pays for the balls' motion relative to the bowl, balls in it only.
Success and the stir term also need the whisk's head down in the bowl (BowlStirConfig.head_in_bowl),
the paper's "beater aligned above the bowl and positioned for stirring": the release's success asked
only for the whisk's origin, 0.24 m above its head's tip, within 0.1 m of its goal with its axis
within 45 degrees of upright, which a head hanging beside the bowl or over its rim meets, and its
stir term paid for the balls that the bowl arm's push sets rolling.
Added as the paper lists (the release has none): the curriculum's randomisation of the start poses
(+-0.10 m; the whisk's +-0.075 m in y, so that its head stays on the table; its yaw +-0.6 rad), the
balls' masses (the paper's [0.02, 0.2] kg: it does not say which object, and the bowl and whisk, 1.0
and 0.25 kg, lie outside that range), friction, pushes on the bowl and the whisk (not on the 0.1 kg
balls, which a 0.5 N push would throw out), observation noise and the penalties.
Ours too: the stand-in bowl, whisk and balls of scene.py; the whisk lies with its
head towards the right arm, 5.5 cm nearer the middle than the release's (see WHISK_LYING); the
bowl's yaw is not drawn (it is round); the arms start from a ready pose over the objects (READY_Q).
The bowl arm's palm target is a stance behind the bowl for pushing it to its goal (PUSH_STANCE),
not a frame fixed on the bowl's side as the release's: that side pushes the bowl across the line
to its goal, and the frame's translation to this project (fingers down, the palm at the wall's
mid height) put the fingers through the table; 0.23 m and 2.1 rad from the start, it charged the
push that solves the task 0.82 a step, and a first GPU run's bowl arm stayed where it started
(docs/results.md). The beater's face-down term pays sqrt2 (1 + cos) / 2 of its handle axis to the
goal's, not the release's sqrt2 max(0, cos): a teacher that learnt to carry the whisk to its goal
held it head up there (cos about -0.6), where the release's term pays nothing for any turn, and
stirring and success need it head down (docs/results.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import warp as wp

from ...config import (Checked, Cosine, Interval, NonNegativeFloat, NonNegativeInt, NonNegativeInterval,
                       PositiveFloat, PositiveInt, PositiveInterval)
from ...sim.scene_description import CLEARANCE
from ..base import EnvConfig, Targets, TaskEnv
from ..objects import RandomizedObjects
from ..global_view import ARM_BLOCK, StudentLayout
from ..observations import PALM_SURFACE_POINT
from . import kernels
from .kernels import BEATER, BEATER_CRITIC, BEATER_POLICY, BOWL, BOWL_CRITIC, BOWL_POLICY, REWARDS
from .scene import (BOWL_DEPTH, BOWL_FLOOR, BOWL_MASS, BOWL_REST, BOWL_RIM, SCENE, STIR_BALL_RADIUS, STIR_BALL_RING,
                    WHISK_BLADE, WHISK_MASS, WHISK_REST, WHISK_TIP)

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from ..scripting import PlanFollower

# A ball's centre from the bowl's origin at the start: the authored scene's, a clearance above the
# floor (on it, the floor's contact would push the 0.5 mm overlap out at the first step).
BALL_REST = BOWL_FLOOR + STIR_BALL_RADIUS + CLEARANCE
BOWL_INNER = (BOWL_RIM, BOWL_DEPTH)  # the bowl's inner radius at its rim, and the rim's height
# The head's tip below the whisk's origin along its axis, and the blades' half-width.
WHISK_HEAD = (WHISK_TIP, WHISK_BLADE[1])
# Lying, its head towards the right arm (-y) and its handle towards the middle: turned onto its side
# (-90 degrees about x, its head-to-handle axis then along +y) with its blades turned -22.5 degrees
# about that axis, so that it rests on two of them and on its knob. Picked by the handle, it stands
# up head down by a quarter turn of the hand about x (the release's +90 degrees lay the head towards
# the middle, and the quarter turn had the hand reach round behind the handle).
_TILT, _SPIN = math.pi / 4, math.pi / 16
WHISK_LYING = (-math.sin(_TILT) * math.cos(_SPIN), -math.sin(_TILT) * math.sin(_SPIN),
               -math.cos(_TILT) * math.sin(_SPIN), math.cos(_TILT) * math.cos(_SPIN))  # x, y, z, w
# The bowl arm's palm target (kernels.push_stance): behind the bowl on the line from its start to its
# goal, the grasping face towards the goal, fingers down, the face's centre PUSH_STANCE[0] behind the
# bowl's axis and PUSH_STANCE[1] above its bottom: where the palm stands while the curled fingertips
# push the bowl's outer wall 6 cm above the table (script.py's scripted push).
PUSH_STANCE = (0.222, 0.147)
# The right arm's start: its palm face down 15 cm over the lying whisk's handle (fingers across it),
# the fingertips and the thumb's tip 6 cm apart for a pinch; the left arm's mirrors it, its
# fingertips over the bowl's rim and balls wherever the curriculum puts the bowl. From the robots'
# default pose the hands would sweep through the objects.
READY_Q = (0.8343, -0.4739, -0.3191, 3.9818, -1.6745, -4.5974,
           0.0, 1.0, 0.3, 0.2, 0.0, 1.0, 0.3, 0.2, 0.0, 1.0, 0.3, 0.2, 1.396, 0.2, 0.2, 0.9)

BowlStirRewards = REWARDS.config_class("BowlStirRewards", "Bowl-stir's reward weights per policy step.")


@dataclass
class BowlStirRandomization(Checked):
    """Ranges at the last curriculum stage; stage 0 is each range's midpoint, the release's start."""

    whisk_x: Interval = (0.0, 0.20)
    whisk_y: Interval = (-0.345, -0.195)  # its head's tip stays on the table
    whisk_yaw: Interval = (-0.6, 0.6)
    bowl_x: Interval = (0.0, 0.20)
    bowl_y: Interval = (0.10, 0.30)
    ball_mass: PositiveInterval = (0.02, 0.2)  # paper Table 5
    friction: NonNegativeInterval = (0.24, 1.6)
    object_force: NonNegativeFloat = 0.5  # N, on the bowl and the whisk
    object_position_noise: NonNegativeFloat = 0.01  # m, uniform
    joint_position_noise: NonNegativeFloat = 0.005  # rad, normal


@dataclass
class BowlStirConfig(Checked):
    # The solver's default capacities (100 contacts, 400 constraint rows per world) hold the busiest
    # states measured on CPU: 10 contacts at rest, 36 contacts and 92 rows with the whisk among the
    # balls, 52 and 89 with one hand pushing the bowl and the other closing on the whisk, at most 53
    # and 101 in the scripted solution's episodes (tests/test_bowl_stir.py).
    env: EnvConfig = field(default_factory=EnvConfig)
    rewards: BowlStirRewards = field(default_factory=BowlStirRewards)
    randomization: BowlStirRandomization = field(default_factory=BowlStirRandomization)
    whisk_goal: tuple[float, float, float] = (-0.10, 0.0, 0.28)  # head down (its handle axis up) there
    bowl_goal: tuple[float, float, float] = (-0.10, 0.0, BOWL_REST)  # the release's, on the table
    whisk_gate: PositiveFloat = 0.1
    whisk_upright: tuple[Cosine, Cosine] = (0.8, 0.7)  # axis cos for the stir term, and for success
    # Stirring (the stir term, success) needs the whisk's head down in the bowl: its tip, head_tip
    # below the whisk's origin along its axis, nearer the bowl's axis than the rim's inner radius less
    # the blades' half-width (the head clear of the rim, not straddling it) and below the rim's
    # height, in the bowl's frame, among the balls (their tops 2.5 mm below the rim). The tip, not the
    # blades' middle 6 cm above it: with the whisk at its goal the tip is 2 cm above the bowl's floor
    # and the blades' middle 2 cm above the rim, and the middle below the rim would leave the tip 2 mm
    # to spare over the floor.
    head_tip: float = WHISK_HEAD[0]
    head_in_bowl: tuple[PositiveFloat, float] = (BOWL_INNER[0] - WHISK_HEAD[1], BOWL_INNER[1])  # m: radius, height
    bowl_gate: tuple[PositiveFloat, PositiveFloat] = (0.05, 0.1)  # at its goal, and near enough for success
    bowl_upright: Cosine = 0.97
    bowl_hold_steps: NonNegativeInt = 5  # at its goal before stirring pays
    hold_steps: PositiveInt = 10  # stirring position held before success
    drop_height: float = -0.2
    contact_threshold: NonNegativeFloat = 1.0  # N
    whisk_mass: PositiveFloat = WHISK_MASS
    bowl_mass: PositiveFloat = BOWL_MASS
    # The right arm's 22 joints at reset (the left's mirror them); None (from Python): the default pose.
    ready_q: tuple[float, ...] | None = READY_Q


class BowlStirEnv(TaskEnv):
    scene = SCENE.name
    subtask_names = (BEATER, BOWL)  # beater: the right arm's in an unmirrored world
    obs_layout = BEATER_POLICY
    critic_layout = BEATER_CRITIC
    subtask_layouts = {BOWL: (BOWL_POLICY, BOWL_CRITIC)}
    obs_columns = kernels.BowlStirColumns
    # The student sees the poses a camera would give, not the objects' velocities.
    student_layout = StudentLayout(ARM_BLOCK, (
        "whisk_position", "whisk_rotation", *(f"ball{i}_position" for i in range(3)), "bowl_position",
        "bowl_rotation", "whisk_goal_position", "whisk_goal_rotation", "bowl_goal_position", "bowl_goal_rotation"))
    reward_table = REWARDS

    def __init__(self, config: BowlStirConfig) -> None:
        self.task = config
        super().__init__(config.env)

    @property
    def config(self) -> BowlStirConfig:
        return self.task

    def _reset_pose(self) -> np.ndarray:
        if self.num_agents != 2:  # checked here, as this runs first (before _task_setup)
            raise ValueError(f"bowl-stir needs two arms, the scene has {self.num_agents}")
        return self._symmetric_start(self.task.ready_q, "bowl-stir ready_q")

    def _task_setup(self) -> None:
        sim, dev, t = self.sim, self.wp_device, self.task
        rnd = t.randomization
        self.objects = RandomizedObjects(
            self, ["/World/whisk", "/World/bowl"],
            [(rnd.whisk_x, rnd.whisk_y, rnd.whisk_yaw, WHISK_REST, WHISK_LYING),
             (rnd.bowl_x, rnd.bowl_y, (0.0, 0.0), BOWL_REST)],
            [(t.whisk_mass, t.whisk_mass), (t.bowl_mass, t.bowl_mass)], rnd.friction, rnd.object_force)
        # The balls draw their masses and the world's friction (the same draw: one stream per purpose)
        # and are never pushed; place_balls puts them in the bowl.
        self.balls = RandomizedObjects(self, [f"/World/ball{i}" for i in range(3)],
                                       [((0.0, 0.0),) * 3 + (BOWL_REST + BALL_REST,)] * 3, [rnd.ball_mass] * 3, rnd.friction, 0.0)
        whisk, bowl = self.objects.objects
        layout = kernels.BowlStirLayout()
        layout.whisk_body, layout.bowl_body = whisk.body, bowl.body
        layout.ball_body = wp.array([b.body for b in self.balls.objects], dtype=int, device=dev)
        layout.palm_body = wp.array([r.palm_body for r in sim.robots], dtype=int, device=dev)
        layout.palm_point = wp.vec3(*PALM_SURFACE_POINT)
        layout.push_stance = wp.vec2(*PUSH_STANCE)
        layout.whisk_gate = t.whisk_gate
        layout.whisk_upright = wp.vec2(*t.whisk_upright)
        layout.bowl_gate = wp.vec2(*t.bowl_gate)
        layout.bowl_upright = t.bowl_upright
        layout.bowl_hold_steps = t.bowl_hold_steps
        layout.bowl_inner = wp.vec2(*BOWL_INNER)
        layout.head_tip = t.head_tip
        layout.head_in_bowl = wp.vec2(*t.head_in_bowl)
        layout.contact_threshold = t.contact_threshold
        tips = [b for r in sim.robots for b in r.fingertip_bodies]
        self.tip_sensor = sim.add_contact_sensor(tips, counterparts=[whisk.body, bowl.body])
        layout.whisk_column, layout.bowl_column = sim.counterpart_columns(self.tip_sensor, [whisk.body, bowl.body])
        self.layout = layout
        self.view = sim.view()
        self.tips = wp.array(tips, dtype=int, device=dev)
        self.initial_p = self.objects.initial_p
        self.whisk_goal = self.goal_per_element(t.whisk_goal, (0.0, 0.0, 0.0, 1.0))
        self.bowl_goal = self.goal_per_element(t.bowl_goal, (0.0, 0.0, 0.0, 1.0))
        self.bowl_hold = wp.zeros(self.num_envs, dtype=int, device=dev)
        ring = [(STIR_BALL_RING * math.cos(a), STIR_BALL_RING * math.sin(a), BALL_REST)
                for a in np.radians([0.0, 120.0, 240.0])]
        self.ball_offsets = wp.array(np.asarray(ring, np.float32), dtype=wp.vec3, device=dev)
        self._bowl_hold_t = wp.to_torch(self.bowl_hold)
        self._success_steps_t = wp.to_torch(self.success_steps)

    def _task_reset(self, mask: wp.array) -> None:
        self.balls.reset(mask)
        arrays = self.balls.set.arrays
        wp.launch(kernels.place_balls, dim=self.num_envs, device=self.wp_device, inputs=[
            mask, self.element, self.group_view, self.initial_p, self.ball_offsets, arrays.coord, arrays.dof,
            arrays.coords_per_world, arrays.dofs_per_world],
            outputs=[self.sim.state_0.joint_q, self.sim.state_0.joint_qd, self.balls.initial_p, self.bowl_hold])

    def _task_stage_changed(self) -> None:
        self.balls.stage_changed()

    def _task_observations(self, obs: wp.array, critic: wp.array) -> None:
        wp.launch(kernels.bowl_stir_observations, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.view, self.layout, self.subtask_agent_wp, self.last_actions, self.element,
                          self.whisk_goal, self.bowl_goal, self.bowl_hold, self.balls.params, self.observation_noise(),
                          self.columns],
                  outputs=[obs, critic])

    def _task_evaluate(self) -> None:
        t = self.task
        wp.launch(kernels.bowl_stir_success, dim=self.num_envs, device=self.wp_device, inputs=[
            self.view, self.layout, self.element, self.whisk_goal, self.bowl_goal,
            self.episode_end(t.hold_steps, t.drop_height)], outputs=[self.bowl_hold])
        wp.launch(kernels.bowl_stir_rewards, dim=(self.num_envs, self.num_subtasks), device=self.wp_device, inputs=[
            self.view, self.layout, self.subtask_agent_wp, self.tips, self.tip_sensor.force_matrix,
            self.tip_sensor.total_force, self.initial_p, self.element, self.whisk_goal, self.bowl_goal,
            self.bowl_hold, self.success, self.weights],
            outputs=[self.terms, self.rewards])

    def _task_log(self) -> dict[str, torch.Tensor]:
        """How far the task got: the share of worlds whose bowl is held at its goal, and whose
        stirring position holds."""
        return {"task/bowl_held": (self._bowl_hold_t >= self.task.bowl_hold_steps).float().mean(),
                "task/stirring": (self._success_steps_t > 0).float().mean()}

    def scripted_solution(self, world: int, planner: Simulation) -> PlanFollower:
        """The task's scripted solution (``script.py``) for world ``world``, planned from where it is
        now on ``planner``, a one-world simulation of the scene. Raises PlanError where it cannot be."""
        from .script import scripted_solution

        return scripted_solution(self, world, planner)

    def targets(self) -> Targets:
        """Where the whisk's head and the bowl go, as this world's group element moves the goals."""
        return Targets((f"{BEATER}/whisk goal", f"{BOWL}/bowl goal"),
                       np.stack([self._element_goal(self.whisk_goal), self._element_goal(self.bowl_goal)], axis=1))

    def _task_arrays(self) -> dict[str, wp.array]:
        return {"initial_p": self.initial_p, "object_params": self.objects.params, "ball_start": self.balls.initial_p,
                "ball_params": self.balls.params, "bowl_hold": self.bowl_hold}

    def _task_state_loaded(self) -> None:
        self.balls.state_loaded()
