"""What every SYMDEX task env shares: the episode loop around a batched Simulation.

A task subclass declares its scene, subtasks, observation layouts, reward terms and kernels; this
base runs the step (actions -> PD targets -> physics -> task kernels -> resets) on device, keeps the
per-world episode buffers, mirrors worlds at reset with the group action on agent-task pairs, and
exposes its buffers as zero-copy torch tensors; what it hands a caller (observations, rewards, dones)
is copied out of them, in the shape of ``symdex.learning.vec_env``.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any, NamedTuple

import newton
import numpy as np
import torch
import warp as wp
from tensordict import TensorDict

from ..config import Checked, PositiveFloat, PositiveInt, Probability, between
from ..groups import Representation, mirror_xz
from ..kernels.geometry import signed_permutation_rows
from ..kernels.randomization import MAX_STAGE, advance_counter, reset_episodes
from ..kernels.state import GroupView
from ..kernels.terms import EpisodeEnd, ObservationNoise
from ..learning.vec_env import SubtaskSpec
from ..sim.simulation import CAPACITY_OVERFLOWS, OVERFLOW_GROUPS, SimConfig, Simulation
from ..sim.symmetry import SceneSymmetry, agent_joint_representation, derive_symmetry
from .global_view import StudentLayout
from .observations import ObsLayout, subtask_columns
from .rewards import RewardTable

if TYPE_CHECKING:
    from .objects import RandomizedObjects


# The right arm's ready pose for the tasks that pick from the table: its palm face down 7 cm above
# its grasp of table-clean's 7.2 cm cube at its nominal place (fingers along +y), the hand pre-shaped
# open round it (index, middle, ring, thumb). The release's starts are
# made for its own hand mount; from our default pose the thumb's swing alone takes 38 of an
# episode's 100 steps.
READY_Q = (-0.1675, -0.7996, -0.7767, 1.4033, -1.567, -4.735,
           -0.12, 1.05, 0.15, 0.0, 0.03, 1.0, 0.27, 0.0, 0.0, 0.7, 0.3, 0.0, 1.396, 0.63, 0.08, 0.55)

# rad/s or m/s: a world with a joint faster than this has diverged even where its numbers are still
# finite. Teachers acting move joints at up to 44 rad/s and objects at up to 117 (threading, CPU),
# random bang-bang actions at stage 10 at up to 15 and 64 (every task, CPU). A threading world that
# blew up on the GPU reached about 1e7, and its energy penalty, -2.5e6 on the iteration's mean,
# ruined the drill critic's return statistics for good.
DIVERGED_SPEED = 1e3


class Targets(NamedTuple):
    """Where a task wants things to go, in every world (the dashboard's markers, and checks of them)."""

    names: tuple[str, ...]  # one per point: "<subtask>/<what>" for a subtask's own target, else "<what>"
    points: np.ndarray  # (worlds, points, 3) float64: world-frame positions (every world simulated at the origin)


@dataclass
class EnvConfig(Checked):
    num_envs: PositiveInt = 16
    device: str = "cpu"
    seed: int = 0
    episode_length: PositiveInt = 100  # policy steps (5 s at 20 Hz)
    # The chance that a reset starts from a transformed state (for C2 the mirror image; for a larger
    # group the non-identity elements are equally likely), and whether the first reset may.
    mirror_probability: Probability = 0.5
    mirror_first_reset: bool = True
    obs_clip: PositiveFloat = 50.0
    curriculum_stage: Annotated[int, between(0, MAX_STAGE)] = 0
    # Capture the step once and replay it: a CUDA graph on a GPU, Warp's CPU graph on a CPU (its
    # launches replayed from C++, without Python's cost per launch; the same numbers as eager).
    cuda_graph: bool = True
    # Group orbits for viewing and symmetry checks: world |G| i + e always starts (and is pushed) as
    # the image of world |G| i under group element e; needs a multiple of |G| worlds; observation
    # noise is off.
    orbit: bool = False
    sim: SimConfig = field(default_factory=SimConfig)


class TaskEnv(ABC):
    """Base of the task envs; see the module docstring. Subclasses fill the ``_task_*`` hooks."""

    scene: str
    subtask_names: tuple[str, ...]
    obs_layout: ObsLayout
    critic_layout: ObsLayout
    # Subtasks whose observations differ from (obs_layout, critic_layout): name -> (policy, critic).
    # Every subtask's rows live in one buffer as wide as the widest; each subtask sees its own columns.
    subtask_layouts: dict[str, tuple[ObsLayout, ObsLayout]] = {}
    # The observation kernel's column struct, a wp.struct (observations.column_struct over the
    # layouts above): ``self.columns`` holds one per subtask, filled from its layouts, which the
    # kernel writes by.
    obs_columns: object
    # What a global policy (a distilled student) reads of the policy observations, per arm and once
    # (tasks/global_view.py); None: the task offers no global view.
    student_layout: StudentLayout | None = None
    # The task's free objects, if it has them (set in _task_setup): the base resets, re-draws,
    # pushes and restores them before each of the task's own hooks.
    objects: RandomizedObjects | None = None
    # How the scene's symmetry group acts on space: the xz mirror (C2) for the two-arm tasks.
    space: Representation = mirror_xz()
    reward_table: RewardTable  # its config must hold a ``rewards`` field made by reward_table.config_class
    # Where and how the step runs, and the seed, which a checkpoint's env state restores.
    resumable_settings = frozenset({"env.device", "env.cuda_graph", "env.seed"})

    def __init__(self, env: EnvConfig) -> None:
        self.cfg = env
        order = self.space.group.order
        if env.orbit and env.num_envs % order:
            raise ValueError(f"orbit mode groups the worlds by {order}: num_envs must be a multiple of {order}, "
                             f"got {env.num_envs}")
        if env.sim.solver.cone == "pyramidal" and self._space_permutes_axes():
            raise ValueError(f"{type(self).__name__}'s {self.space.group} turns the axes into each other: it needs "
                             "env.sim.solver.cone = \"elliptic\" (pyramidal friction cones are only mirror-symmetric)")
        unset = SimConfig()
        for name, owner in (("scene", "the task"), ("num_worlds", "env.num_envs"), ("device", "env.device")):
            if getattr(env.sim, name) != getattr(unset, name):
                raise ValueError(f"env.sim.{name} is set by {owner}: leave it out (got {getattr(env.sim, name)!r})")
        sim_cfg = SimConfig(**{**env.sim.__dict__, "scene": self.scene, "num_worlds": env.num_envs, "device": env.device})
        self.sim = Simulation(sim_cfg)
        self.wp_device = self.sim.device
        self.device = torch.device("cuda", self.wp_device.ordinal) if self.wp_device.is_cuda else torch.device("cpu")
        self.num_envs = env.num_envs
        self.num_agents = len(self.sim.robots)
        self.agent_action_dim = len(self.sim.robots[0].joint_names)
        self.num_actions = self.sim.robot_dofs
        self.max_episode_length = env.episode_length
        self.group = self.space.group
        self.symmetry: SceneSymmetry = derive_symmetry(self.sim, self.group, self.space)
        self.agent_joint_rep: Representation = agent_joint_representation(self.symmetry, self.agent_action_dim)
        self.subtasks = self._subtask_specs()
        self.num_subtasks = len(self.subtasks)
        self.columns = subtask_columns(self.obs_columns, [self.layouts(name) for name in self.subtask_names],
                                       self.agent_action_dim, self.wp_device)
        n, k = self.num_envs, self.num_subtasks
        # Buffer widths: the widest subtask's (box-lift's subtasks all have the same).
        self.obs_dim = max(spec.obs_dim for spec in self.subtasks)
        self.critic_dim = max(spec.critic_obs_dim for spec in self.subtasks)
        dev = self.wp_device

        def zeros(shape, dtype=float):
            return wp.zeros(shape, dtype=dtype, device=dev)

        self.seed = int(env.seed)
        self.reset_counter = zeros(1, int)
        self.step_counter = zeros(1, int)
        self.stage_counter = zeros(1, int)
        self.stage = zeros(1, int)
        self.element = zeros(n, int)  # the group element each world's episode started from
        self.allow_mirror = wp.array(np.full(n, env.mirror_first_reset), dtype=bool, device=dev)
        self.subtask_agent_wp = zeros((n, k), int)
        self.episode_length = zeros(n, int)
        self.success_steps = zeros(n, int)
        self.last_actions = zeros((n, self.num_actions))
        self.obs = zeros((k * n, self.obs_dim))
        self.critic = zeros((k * n, self.critic_dim))
        self.final_obs = zeros((k * n, self.obs_dim))
        self.final_critic = zeros((k * n, self.critic_dim))
        self.rewards = zeros((n, k))
        self.term_names = self.reward_table.names
        self.terms = zeros((n, k, len(self.term_names)))
        self.success = zeros(n, bool)
        self.terminated = zeros(n, bool)
        self.time_out = zeros(n, bool)
        self.done = zeros(n, bool)
        self.ended_element = zeros(n, int)
        self.diverged = zeros(n, bool)
        self.actions_in = zeros((n, self.num_actions))
        self._graph = None
        self._graph_failed = False
        self._transform_maps: dict[tuple[str, str, int], tuple[wp.array, wp.array]] = {}
        self.group_view = self._group_view()
        self.start_pose = wp.array(self._reset_pose().astype(np.float32), dtype=float, device=dev)
        self._task_setup()
        self._torch_views()
        self.set_curriculum_stage(env.curriculum_stage)
        self.reset()

    def _group_view(self) -> GroupView:
        """Each element's action on space, on the robots' joints and on the agents, for the kernels."""
        dev, elements = self.wp_device, self.group.elements
        joints = [self.symmetry.joints(g) for g in elements]
        agents = [tuple(range(self.num_agents))]
        for _ in elements[1:]:
            agents.append(tuple(self.symmetry.agent_perm[a] for a in agents[-1]))
        space = [self.space(g).matrix() for g in elements]
        view = GroupView()
        view.rotation = wp.array(np.array(space, np.float32), dtype=wp.mat33, device=dev)
        view.det = wp.array(np.array([np.linalg.det(m) for m in space], np.float32), dtype=float, device=dev)
        view.joint_perm = wp.array(np.array([j.perm for j in joints], np.int32), dtype=int, device=dev)
        view.joint_sign = wp.array(np.array([j.sign for j in joints], np.float32), dtype=float, device=dev)
        view.agent_perm = wp.array(np.array(agents, np.int32), dtype=int, device=dev)
        view.orbit = self.group.order if self.cfg.orbit else 0
        return view

    @classmethod
    def _space_permutes_axes(cls) -> bool:
        return any(cls.space(g).perm != tuple(range(cls.space.dim)) for g in cls.space.group.elements)

    # --- declared by tasks --------------------------------------------------------------------
    @abstractmethod
    def _task_setup(self) -> None:
        """Allocate the task's buffers and kernel constants (called once, before the first reset)."""

    def _task_reset(self, mask: wp.array) -> None:
        """Write the task's own state for the masked worlds, after the base has reset the robots
        and ``objects``: fixtures, object joints, goals, counters."""

    @abstractmethod
    def _task_observations(self, obs: wp.array, critic: wp.array) -> None:
        """Write every subtask's policy and critic observation rows (row k * num_envs + w)."""

    @abstractmethod
    def _task_evaluate(self) -> None:
        """Update success/terminated/time_out, then rewards and terms."""

    def _task_weights(self, stage: int) -> np.ndarray:
        """(subtasks, terms) reward weights at a curriculum stage, in the kernel's column order."""
        return self.reward_table.weights(self.config.rewards, stage, self.subtask_names)

    def arm_sides(self) -> list[float]:
        """Per arm, the sign of its base's y: -1 for the right arm (y < 0), +1 for the left. Two-arm
        tasks place each arm's targets on its own side with it; a larger group uses ``arm_elements``."""
        if self.group.order != 2:
            raise ValueError(f"arm_sides is the mirror's; {self.group} places arms by arm_elements()")
        poses = self.sim.body_poses()[0]
        return [-1.0 if poses[r.link_bodies[0], 1] < 0 else 1.0 for r in self.sim.robots]

    def arm_elements(self) -> list[int]:
        """Per arm, the group element that takes arm 0 onto it (arm 0's targets, moved by it, are the
        arm's); every arm must lie in arm 0's orbit."""
        elements, arm = {}, 0
        for g in self.group.elements:
            elements.setdefault(arm, g)
            arm = self.symmetry.agent_perm[arm]
        if len(elements) != self.num_agents:
            raise ValueError(f"the arms {sorted(set(range(self.num_agents)) - set(elements))} are no image of arm 0 "
                             f"under {self.group}")
        return [elements[a] for a in range(self.num_agents)]

    def _symmetric_start(self, right: tuple[float, ...] | None, what: str) -> np.ndarray:
        """The robots' default pose with the right arm's first ``len(right)`` joints set to
        ``right`` and the left arm's the mirror image (``right`` None: the default pose); ``what``
        names the setting in errors."""
        if right is None:
            return TaskEnv._reset_pose(self)
        if self.num_agents != 2:
            raise ValueError(f"{what} gives the right arm of two, the scene has {self.num_agents} arms")
        return self._start_pose({self.arm_sides().index(-1.0): right}, (1,), what)

    def _two_role_start(self, right: tuple[float, ...], left: tuple[float, ...], what: str) -> np.ndarray:
        """The start of a task whose subtasks start differently: the right arm's first joints at
        ``right`` (its first subtask's pose), the left arm's at the mirror image of ``left`` (the
        right arm's pose for the second subtask, which the left arm holds in an unmirrored world);
        ``what`` names the task in errors."""
        if self.num_agents != 2:  # checked here, as this runs first (before _task_setup)
            raise ValueError(f"{what} needs two arms, the scene has {self.num_agents}")
        first = self._symmetric_start(right, f"{what} {self.subtask_names[0]}_q")
        second = self._symmetric_start(left, f"{what} {self.subtask_names[1]}_q")
        d = self.agent_action_dim
        arm = self.arm_sides().index(1.0) * d
        first[arm:arm + d] = second[arm:arm + d]
        return first

    def _start_pose(self, arms: dict[int, tuple[float, ...]], elements: tuple[int, ...], what: str) -> np.ndarray:
        """The robots' default pose with the first joints of each arm ``a`` in ``arms`` set to
        ``arms[a]``, and for each group element g of ``elements`` the arms g takes them onto set to
        their image (g . q); ``what`` names the setting in errors."""
        q = TaskEnv._reset_pose(self)
        d = self.agent_action_dim
        for arm, joints in arms.items():
            if not 0 < len(joints) <= d:
                raise ValueError(f"{what} needs 1 to {d} joint values per arm, got {len(joints)}")
            q[arm * d:arm * d + len(joints)] = joints
        for g in elements:
            image = self.symmetry.joints(g).apply(q)
            for arm in arms:
                target = arm
                for _ in range(g):
                    target = self.symmetry.agent_perm[target]
                q[target * d:(target + 1) * d] = image[target * d:(target + 1) * d]
        lower, upper = self.sim.joint_limits()
        if np.any(q < lower) or np.any(q > upper):
            raise ValueError(f"{what} {', '.join(map(str, arms.values()))} is outside the arm's joint limits")
        return q

    def goal_per_element(self, position, rotation) -> wp.array:
        """(group order,) transforms: a goal pose (position, quaternion x y z w) of the untransformed
        frame as each group element moves it: Q p, and Q R Q^T (the quaternion's vector part turned
        by det(Q) Q)."""
        poses = []
        for q_mat in self.group_view.rotation.numpy().astype(np.float64):
            vector = np.linalg.det(q_mat) * (q_mat @ np.asarray(rotation[:3]))
            poses.append([*(q_mat @ np.asarray(position)), *vector, rotation[3]])
        return wp.array(np.asarray(poses, np.float32), dtype=wp.transform, device=self.wp_device)

    def observation_noise(self) -> ObservationNoise:
        """The observation kernels' noise and clip: the task randomization's position noises at the
        last stage (none in orbit mode, whose worlds must stay exact images), drawn afresh each step."""
        rnd, on = self.config.randomization, 0.0 if self.cfg.orbit else 1.0
        noise = ObservationNoise()
        noise.seed, noise.counter, noise.stage = self.seed, self.step_counter, self.stage
        noise.object_position, noise.joint_position = on * rnd.object_position_noise, on * rnd.joint_position_noise
        noise.clip = self.cfg.obs_clip
        return noise

    def episode_end(self, hold_steps: int, drop_height: float, ends_on_success: bool = True) -> EpisodeEnd:
        """The success kernel's episode settings and the flags it writes (see kernels.terms.end_step)."""
        episode = EpisodeEnd()
        episode.length, episode.max_length = self.episode_length, self.max_episode_length
        episode.diverged = self.diverged
        episode.hold_steps, episode.drop_height, episode.ends_on_success = hold_steps, drop_height, ends_on_success
        episode.success_steps, episode.success = self.success_steps, self.success
        episode.terminated, episode.time_out = self.terminated, self.time_out
        return episode

    def targets(self) -> Targets:
        """The task's target points now, as its kernels use them (goals, grasp points, waiting points),
        each world's as that world's group element places them; none unless the task says."""
        return Targets((), np.zeros((self.num_envs, 0, 3)))

    def _element_goal(self, goal: wp.array) -> np.ndarray:
        """(worlds, 3): each world's position of a ``goal_per_element`` goal, by its episode's group element."""
        return goal.numpy()[self.element.numpy(), :3].astype(np.float64)

    def _reset_pose(self) -> np.ndarray:
        """Joint positions a world of the identity element starts from (one of element g from g . q), by default the
        robots' default pose; called once, before ``_task_setup``."""
        return np.clip(self.sim.default_q, *self.sim.joint_limits())

    def _task_pre_physics(self) -> None:
        """Per-step forces etc. before the physics substeps."""

    def _task_stage_changed(self) -> None:
        """Randomisation drawn once per curriculum stage (outside the step)."""

    # --- the contract -------------------------------------------------------------------------
    def layouts(self, subtask: str) -> tuple[ObsLayout, ObsLayout]:
        """The policy and critic observation layouts of ``subtask``."""
        return self.subtask_layouts.get(subtask, (self.obs_layout, self.critic_layout))

    def _subtask_specs(self) -> tuple[SubtaskSpec, ...]:
        unknown = sorted(set(self.subtask_layouts) - set(self.subtask_names))
        if unknown:
            raise ValueError(f"subtask_layouts names {unknown}, which are not subtasks of {self.subtask_names}")
        joints = self.agent_joint_rep
        d = self.agent_action_dim
        specs = []
        for name in self.subtask_names:
            policy, critic = self.layouts(name)
            specs.append(SubtaskSpec(name, policy.dim(d), critic.dim(d), d, policy.representation(self.symmetry.r3, joints),
                                     critic.representation(self.symmetry.r3, joints), joints))
        return tuple(specs)

    def _torch_views(self) -> None:
        n, k = self.num_envs, self.num_subtasks
        self._subtask_agent_t = wp.to_torch(self.subtask_agent_wp)
        self.episode_length_buf = wp.to_torch(self.episode_length)
        self._obs_t = wp.to_torch(self.obs).view(k, n, self.obs_dim)
        self._critic_t = wp.to_torch(self.critic).view(k, n, self.critic_dim)
        self._final_obs_t = wp.to_torch(self.final_obs).view(k, n, self.obs_dim)
        self._final_critic_t = wp.to_torch(self.final_critic).view(k, n, self.critic_dim)
        self._rewards_t = wp.to_torch(self.rewards)
        self._terms_t = wp.to_torch(self.terms)
        self._step_overflow_t = wp.to_torch(self.sim.step_overflow)
        self._overflow_bits_t = torch.tensor(list(OVERFLOW_GROUPS.values()), dtype=torch.int32,
                                             device=self._step_overflow_t.device)
        self._done_t = wp.to_torch(self.done)
        self._time_out_t = wp.to_torch(self.time_out)
        self._success_t = wp.to_torch(self.success)
        self._ended_element_t = wp.to_torch(self.ended_element)
        self._element_t = wp.to_torch(self.element)
        self._diverged_t = wp.to_torch(self.diverged)
        self._stage_t = wp.to_torch(self.stage)
        self._actions_t = wp.to_torch(self.actions_in)

    def _group(self, obs: torch.Tensor, critic: torch.Tensor) -> TensorDict:
        """Each subtask's (policy, critic) rows, cut to its own widths."""
        return TensorDict(
            {spec.name: TensorDict({"policy": obs[i, :, :spec.obs_dim], "critic": critic[i, :, :spec.critic_obs_dim]},
                                   batch_size=[self.num_envs])
             for i, spec in enumerate(self.subtasks)},
            batch_size=[self.num_envs],
        )

    @property
    def subtask_agent(self) -> torch.Tensor:
        """(N, K) long: the arm holding subtask k in world n for the current observation."""
        return self._subtask_agent_t.long()

    def get_observations(self) -> TensorDict:
        """Copies: the kernels rewrite the buffers in place every step, and a learner keeps each
        observation until after the step its action causes (rsl_rl stores it only then)."""
        return self._group(self._obs_t.clone(), self._critic_t.clone())

    def transformed_observations(self, g: int = 1) -> TensorDict:
        """g . o for every subtask's current observations, computed on device (for augmentation
        baselines and symmetry checks): each subtask's rho_O(g) applied row by row to its policy and
        critic observations."""
        n = self.num_envs
        out = {"obs": wp.zeros_like(self.obs), "critic": wp.zeros_like(self.critic)}
        for k, spec in enumerate(self.subtasks):
            for name, src, rep in (("obs", self.obs, spec.obs_rep), ("critic", self.critic, spec.critic_obs_rep)):
                key = (spec.name, name, g)
                if key not in self._transform_maps:
                    image = rep(g)
                    self._transform_maps[key] = (
                        wp.array(np.asarray(image.perm, dtype=np.int32), dtype=int, device=self.wp_device),
                        wp.array(np.asarray(image.sign, dtype=np.float32), dtype=float, device=self.wp_device))
                perm, sign = self._transform_maps[key]
                rows = slice(k * n, (k + 1) * n)
                wp.launch(signed_permutation_rows, dim=(n, rep.dim), device=self.wp_device,
                          inputs=[src[rows], perm, sign, out[name][rows]])
        return self._group(wp.to_torch(out["obs"]).view(self.num_subtasks, n, -1),
                           wp.to_torch(out["critic"]).view(self.num_subtasks, n, -1))

    @property
    def curriculum_stage(self) -> int:
        return self._stage

    def set_curriculum_stage(self, stage: int) -> None:
        self._apply_stage(stage)
        if self.objects is not None:
            self.objects.stage_changed()
        self._task_stage_changed()

    def _apply_stage(self, stage: int) -> None:
        if not 0 <= stage <= MAX_STAGE:
            raise ValueError(f"curriculum stage must be in 0..{MAX_STAGE}, got {stage}")
        self._stage = int(stage)
        self.stage.assign(np.array([stage], dtype=np.int32))
        weights = self._task_weights(stage).astype(np.float32)
        if not hasattr(self, "weights"):
            self.weights = wp.array(weights, dtype=float, device=self.wp_device)
        else:  # in place: a captured step graph holds this array's address
            self.weights.assign(weights)
        self._graph = None  # what the step records can depend on the stage (e.g. no friction updates at 0)

    def reset(self) -> TensorDict:
        """Reset every world (a fresh start of all episodes)."""
        self.done.fill_(True)
        self._reset_done_worlds()
        self._task_observations(self.obs, self.critic)
        return self.get_observations()

    def reset_orbit(self, seed: int) -> TensorDict:
        """Restart every world on new draws from ``seed``; in orbit mode world |G| i + g is g . world |G| i."""
        if not self.cfg.orbit:
            raise RuntimeError("reset_orbit needs EnvConfig(orbit=True): otherwise worlds draw independently")
        self.seed = int(seed)
        self._graph = None  # the seed is a launch argument: re-record the step
        return self.reset()

    def _reset_done_worlds(self) -> None:
        sim = self.sim
        wp.launch(reset_episodes, dim=self.num_envs, device=self.wp_device, inputs=[
            self.done, self.seed, self.reset_counter, self.cfg.mirror_probability, self.allow_mirror, self.group_view,
            self.start_pose, self.element, self.subtask_agent_wp, sim._reset_q, self.episode_length, self.success_steps,
            self.last_actions])
        if self.objects is not None:
            self.objects.reset(self.done)
        self._task_reset(self.done)
        wp.copy(sim._reset_mask, self.done, count=self.num_envs)
        sim._reset_qd.zero_()
        sim.reset_device()
        self.allow_mirror.fill_(True)
        wp.launch(advance_counter, dim=1, inputs=[self.reset_counter], device=self.wp_device)

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict[str, Any]]:
        if actions.shape != (self.num_envs, self.num_actions):
            raise ValueError(f"actions must have shape {(self.num_envs, self.num_actions)}, got {tuple(actions.shape)}")
        self._actions_t.copy_(actions.detach())
        if self._graph is not None:
            wp.capture_launch(self._graph)
        elif self.cfg.cuda_graph and not self._graph_failed:
            # The whole step (physics substeps, task kernels, resets and randomisation) is recorded once
            # and replayed: no host work and no synchronisation inside it.
            try:
                with wp.ScopedCapture(device=self.wp_device) as capture:
                    self._step_on_device()
            except Exception as error:  # noqa: BLE001 - any capture failure falls back to eager launches
                self._graph_failed = True
                warnings.warn(f"graph capture of the env step failed ({error}); stepping without a graph",
                              stacklevel=2)
                self._step_on_device()
            else:
                self._graph = capture.graph
                wp.capture_launch(self._graph)
        else:
            self._step_on_device()
        extras = {
            "time_outs": self._time_out_t.clone(),
            "success": self._success_t.clone(),
            "element": self._ended_element_t.long(),
            "capacity_overflow": (self._step_overflow_t & CAPACITY_OVERFLOWS) != 0,
            "final_observations": self._group(self._final_obs_t.clone(), self._final_critic_t.clone()),
            "log": self._log(),
        }
        return self.get_observations(), self._rewards_t.clone(), self._done_t.clone(), extras

    def _step_on_device(self) -> None:
        """One policy step, kernels only, from the persistent action buffer."""
        for _, phase in self.step_phases():
            phase()

    def step_phases(self) -> tuple[tuple[str, Any], ...]:
        """The step's phases in order, by name (``symdex.bench`` times each on its own)."""
        return (("actions", self._apply_step_actions), ("physics", self.sim.simulate),
                ("success and rewards", self._evaluate_step), ("final observations", self._final_observations),
                ("resets", self._reset_done_worlds),
                ("observations", lambda: self._task_observations(self.obs, self.critic)))

    def _apply_step_actions(self) -> None:
        # First, so that the observations a step ends with are drawn (noise) with the counter a
        # checkpoint saves: a restored env recomputes the very same ones.
        wp.launch(advance_counter, dim=1, inputs=[self.step_counter], device=self.wp_device)
        wp.launch(_store_actions, dim=(self.num_envs, self.num_actions), device=self.wp_device,
                  inputs=[self.actions_in, self.sim.config.actions.clip, self.last_actions])
        self.sim.apply_actions(self.last_actions)
        if self.objects is not None:
            self.objects.pre_physics()
        self._task_pre_physics()

    def _evaluate_step(self) -> None:
        wp.launch(_flag_diverged, dim=self.num_envs, device=self.wp_device, inputs=[
            self.sim.state_0.joint_q, self.sim.state_0.joint_qd, self.sim.coords_per_world, self.sim.dofs_per_world,
            DIVERGED_SPEED, self.diverged])
        self._task_evaluate()
        wp.launch(_finish_step, dim=self.num_envs, device=self.wp_device, inputs=[
            self.terminated, self.time_out, self.element, self.done, self.ended_element])

    def _final_observations(self) -> None:
        self._task_observations(self.final_obs, self.final_critic)
        wp.launch(_discard_diverged_worlds, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.diverged, self.rewards, self.terms, self.final_obs, self.final_critic])

    @property
    @abstractmethod
    def config(self) -> Any:
        """The task's config dataclass, with this env's EnvConfig as ``env`` (saved in checkpoints)."""

    def _log(self) -> dict[str, torch.Tensor]:
        """Per-subtask means of each weighted reward term, the simulation's health (resets of diverged worlds,
        solver overflows) and the stage, as device scalars: no host sync here."""
        means = self._terms_t.mean(dim=0)
        log = {f"reward/{s}/{t}": means[i, j] for i, s in enumerate(self.subtask_names)
               for j, t in enumerate(self.term_names)}
        log["sim/diverged_resets"] = self._diverged_t.float().sum()
        shares = ((self._step_overflow_t[:, None] & self._overflow_bits_t) != 0).float().mean(dim=0)
        log.update({f"sim/overflow/{group}": shares[i] for i, group in enumerate(OVERFLOW_GROUPS)})
        log["curriculum/stage"] = self._stage_t[0].float()
        log.update(self._task_log())
        return log

    def _task_log(self) -> dict[str, torch.Tensor]:
        """The task's own progress measures, as device scalars (metres, shares of worlds)."""
        return {}

    # --- checkpointable state -----------------------------------------------------------------
    # Observations are not saved: they are recomputed from the restored state, which keeps a
    # 4096-world checkpoint a few MB.
    _STATE_ARRAYS = ("reset_counter", "step_counter", "stage_counter", "element", "allow_mirror", "subtask_agent_wp",
                     "episode_length", "success_steps", "last_actions")

    def state_dict(self) -> dict[str, Any]:
        """Episode buffers, RNG counters, the physics state and the solver's warm start, as CPU
        tensors so that checkpoints load with ``torch.load(weights_only=True)``."""
        state: dict[str, Any] = {name: torch.from_numpy(a.numpy().copy())
                                 for name, a in self._checkpoint_arrays().items()}
        state.update(stage=self._stage, seed=self.seed)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sim = self.sim
        arrays = self._checkpoint_arrays()
        if "element" not in state and "mirrored" in state:  # saved before the group element replaced the flag
            state = {**state, "element": np.asarray(state["mirrored"]).astype(np.int32)}
        missing = sorted(set(arrays) - set(state))
        cold = [name for name in missing if name.startswith("solver_")]
        if cold:
            warnings.warn(f"the environment state was saved without the solver's {cold}: resuming from a cold "
                          "solver, so the first steps differ from the saved run's", stacklevel=2)
        missing = sorted(set(missing) - set(cold))
        if missing:
            raise KeyError(f"environment state lacks {missing}")
        # Clears the solver's buffers, before the saved warm start is written back.
        sim._reset_mask.assign(np.append(np.ones(self.num_envs, bool), False))
        sim.solver.reset(sim.state_0, world_mask=sim._reset_mask, flags=0)
        for name, array in arrays.items():
            if name in cold:
                continue
            saved, expected = np.asarray(state[name]), array.numpy().shape
            if saved.shape != expected:
                raise ValueError(f"environment state {name!r} has shape {saved.shape}, this env {expected}")
            array.assign(saved)
        self.seed = int(state["seed"])
        # Also re-records the step graph, whose launches take the seed as an argument; the stage's
        # draws were restored with the arrays.
        self._apply_stage(int(state["stage"]))
        if self.objects is not None:
            self.objects.state_loaded()
        self._task_state_loaded()
        newton.eval_fk(sim.model, sim.state_0.joint_q, sim.state_0.joint_qd, sim.state_0)
        self._task_observations(self.obs, self.critic)

    def _checkpoint_arrays(self) -> dict[str, wp.array]:
        """Every array a checkpoint holds, by name: episode buffers, physics state, the task's own."""
        sim = self.sim
        arrays = {name: getattr(self, name) for name in self._STATE_ARRAYS}
        arrays.update(joint_q=sim.state_0.joint_q, joint_qd=sim.state_0.joint_qd,
                      joint_target_q=sim.control.joint_target_q, command=sim.command,
                      **{f"solver_{name}": array for name, array in sim.solver_state().items()},
                      **self._task_arrays())
        return arrays

    def _task_arrays(self) -> dict[str, wp.array]:
        """The task's own arrays that belong in a checkpoint (written back in place on load)."""
        return {}

    def _task_state_loaded(self) -> None:
        """Called after the task's arrays were restored (e.g. to notify the solver)."""


@wp.kernel
def _store_actions(actions: wp.array2d(dtype=float), clip: float, last_actions: wp.array2d(dtype=float)):
    w, j = wp.tid()
    last_actions[w, j] = wp.clamp(actions[w, j], -clip, clip)


@wp.kernel
def _flag_diverged(joint_q: wp.array(dtype=float), joint_qd: wp.array(dtype=float), coords: int, dofs: int,
                   max_speed: float, out: wp.array(dtype=bool)):
    w = wp.tid()
    bad = bool(False)
    for i in range(coords):
        if not wp.isfinite(joint_q[w * coords + i]):
            bad = True
    for i in range(dofs):
        speed = joint_qd[w * dofs + i]
        if not (wp.abs(speed) <= max_speed):  # also true of NaN
            bad = True
    out[w] = bad


@wp.kernel
def _finish_step(terminated: wp.array(dtype=bool), time_out: wp.array(dtype=bool), element: wp.array(dtype=int),
                 done: wp.array(dtype=bool), ended_element: wp.array(dtype=int)):
    w = wp.tid()
    done[w] = terminated[w] or time_out[w]
    ended_element[w] = element[w]


@wp.kernel
def _discard_diverged_worlds(diverged: wp.array(dtype=bool), rewards: wp.array2d(dtype=float),
                             terms: wp.array3d(dtype=float), final_obs: wp.array2d(dtype=float),
                             final_critic: wp.array2d(dtype=float)):
    """A diverged world is terminated and reset; its last reward and observation are zeroed so
    neither a NaN nor a blown-up penalty reaches the learner (the count is logged as
    sim/diverged_resets)."""
    w, k = wp.tid()
    if not diverged[w]:
        return
    rewards[w, k] = 0.0
    for t in range(terms.shape[2]):
        terms[w, k, t] = 0.0
    row = k * diverged.shape[0] + w
    for i in range(final_obs.shape[1]):
        final_obs[row, i] = 0.0
    for i in range(final_critic.shape[1]):
        final_critic[row, i] = 0.0
