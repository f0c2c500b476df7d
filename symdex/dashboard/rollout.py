"""Symmetric rollouts: world g starts from g.s0 and is stepped by one policy; how far apart they drift.

A ``symdex.dashboard.frames.RolloutSource`` is what the dashboard shows: a Newton model whose world
g holds the trajectory started from g.s0 (world 0 from s0 itself), advanced one policy step per
``step()``. Each step yields a ``Frame``: every world's body poses, the mirror error between the
trajectories, the values to plot and which arm holds which subtask. ``SceneRollout`` drives the
bare robot scene (joints only); ``symdex.dashboard.task.TaskRollout`` drives a task environment; a
recording replays through ``symdex.dashboard.recording.ReplaySource``.

Without a trained policy the worlds are driven by random actions: world 0 draws a, world g gets
rho(g) a, so the rollout stays one group orbit and any mirror error is the simulator's. The
"un-mirrored" mode gives every world the same a, the classic bug this view exists to catch.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import warp as wp

from symdex.dashboard.frames import Frame, MirrorError, SourceInfo, world_labels
from symdex.groups import Representation
from symdex.sim.simulation import Simulation
from symdex.sim.symmetry import SceneSymmetry

Policy = Callable[[Any], torch.Tensor]
"""Observations of all shown worlds -> actions (worlds, action dim)."""

PolicyFactory = Callable[[int], Policy]
"""Seed -> policy, so that the seed control also fixes the random actions."""


class MirrorMeter:
    """Measures the mirror error of a simulation's worlds (one per element of ``symmetry.group``)."""

    def __init__(self, sim: Simulation, symmetry: SceneSymmetry) -> None:
        self.symmetry = symmetry
        self.joint_names = [f"{robot.name}/{joint}" for robot in sim.robots for joint in robot.joint_names]
        self.body_names = [label.rsplit("/", 1)[-1] for label in sim.world_body_labels]
        self.labels = world_labels(symmetry.group.order)

    def __call__(self, q: np.ndarray, body_q: np.ndarray) -> MirrorError:
        """Compare world g (row g of ``q`` (worlds, dofs) and ``body_q`` (worlds, bodies, 7)) with g.(world 0)."""
        symmetry, order = self.symmetry, self.symmetry.group.order
        if q.shape[0] != order or body_q.shape[0] != order:
            raise ValueError(f"expected one world per element of {symmetry.group}, got {q.shape[0]} and "
                             f"{body_q.shape[0]}")
        q, p = q.astype(np.float64), body_q[..., :3].astype(np.float64)
        image = np.arange(p.shape[1])
        body_errors = np.zeros(p.shape[:2])
        joints = bodies = 0.0
        worst_joint = worst_body = ""
        for g in range(1, order):
            image = symmetry.body_image[image]
            joint_errors = np.abs(q[g] - symmetry.joints.apply(g, q[0]))
            errors = np.abs(p[g, image] - p[0] @ symmetry.r3(g).matrix().T).max(axis=1)
            body_errors[g, image] = errors
            body_errors[0] = np.maximum(body_errors[0], errors)
            j, b = int(joint_errors.argmax()), int(errors.argmax())
            if joint_errors[j] > joints:
                joints, worst_joint = float(joint_errors[j]), f"{self.joint_names[j]} in {self.labels[g]}"
            if errors[b] > bodies:
                bodies, worst_body = float(errors[b]), f"{self.body_names[image[b]]} in {self.labels[g]}"
        return MirrorError(joints, bodies, worst_joint, worst_body, body_errors.astype(np.float32))


class RandomActions:
    """Uniform actions in [-1, 1] drawn for world 0; world g gets rho(g) of them, or the same ones."""

    def __init__(self, joints: Representation, seed: int, mirrored: bool = True) -> None:
        self.joints = joints
        self.mirrored = mirrored
        self._generator = torch.Generator().manual_seed(seed)

    def __call__(self, obs: Any) -> torch.Tensor:
        a = 2.0 * torch.rand(self.joints.dim, generator=self._generator) - 1.0
        return torch.stack([self.joints.apply(g, a) if self.mirrored else a for g in self.joints.group.elements])


def action_modes(joints: Representation, policy: Policy | None = None) -> dict[str, PolicyFactory]:
    """The action choices of a live rollout whose worlds' actions transform by ``joints``."""
    order, dim = joints.group.order, joints.dim
    modes: dict[str, PolicyFactory] = {}
    if policy is not None:
        modes["policy"] = lambda seed: policy
    modes["random, mirrored"] = lambda seed: RandomActions(joints, seed, mirrored=True)
    modes["random, un-mirrored"] = lambda seed: RandomActions(joints, seed, mirrored=False)
    modes["zero"] = lambda seed: lambda obs: torch.zeros(order, dim)
    return modes


class SceneRollout:
    """The bare robot scene: world g starts at rho(g) q0 (q0: default pose plus seeded noise).

    Observations given to a policy are the joint positions and velocities, (worlds, 2 * dofs).
    There is no task, so the plots show how well each world tracks its PD targets.
    """

    def __init__(self, sim: Simulation, symmetry: SceneSymmetry, policy: Policy | None = None,
                 start_noise: float = 0.2) -> None:
        if sim.num_worlds != symmetry.group.order:
            raise ValueError(f"a symmetric rollout under {symmetry.group} needs {symmetry.group.order} worlds, "
                             f"the simulation has {sim.num_worlds}")
        self.sim = sim
        self.symmetry = symmetry
        self.model = sim.model
        self.start_noise = start_noise
        self._meter = MirrorMeter(sim, symmetry)
        self._modes = action_modes(symmetry.joints, policy)
        self.action_modes = tuple(self._modes)
        self._mode = self.action_modes[0]
        self._policy = self._modes[self._mode](0)
        self._labels = world_labels(symmetry.group.order)
        self._step = 0
        self._torch_device = wp.device_to_torch(sim.device)
        self.info = SourceInfo(
            scene=sim.config.scene, r3=symmetry.r3, dt=sim.config.policy_dt,
            title=f"**{sim.config.scene}**: the bare robot scene under {symmetry.group} "
                  f"({sim.num_worlds} worlds: {', '.join(self._labels)})",
            robot_bodies=tuple(tuple(r.link_bodies) for r in sim.robots))

    @property
    def action_mode(self) -> str:
        return self._mode

    def set_action_mode(self, mode: str) -> None:
        if mode not in self._modes:
            raise ValueError(f"unknown action mode {mode!r}; choose from {self.action_modes}")
        self._mode = mode

    def reset(self, seed: int) -> Frame:
        sim, rep = self.sim, self.symmetry.joints
        lower, upper = sim.joint_limits()
        noise = np.random.default_rng(seed).normal(0.0, self.start_noise, sim.robot_dofs)
        q0 = np.clip(sim.default_q + noise, lower, upper)
        sim.reset(np.ones(sim.num_worlds, dtype=bool), np.stack([rep.apply(g, q0) for g in rep.group.elements]))
        self._policy = self._modes[self._mode](seed)
        self._step = 0
        return self._frame()

    def step(self) -> Frame:
        views = self.sim.torch_views()
        obs = torch.cat([views["joint_q"], views["joint_qd"]], dim=1)
        self.sim.step(self._policy(obs).to(self._torch_device))
        self._step += 1
        return self._frame()

    def _frame(self) -> Frame:
        views = self.sim.torch_views()
        tracking = (views["joint_q"] - views["joint_target_q"]).abs().amax(dim=1).cpu().numpy()
        body_q = self.sim.body_poses().copy()  # on CPU a view of the state, which later steps overwrite
        return Frame(
            step=self._step, episode=0, body_q=body_q,
            mirror=self._meter(self.sim.robot_q(), body_q),
            curves={"joint tracking error [rad]": dict(zip(self._labels, map(float, tracking)))},
            assignment=(f"No task is wired into `{self.sim.config.scene}` (the bare robot scene): no subtasks or "
                        "rewards. The plot shows each world's joint-tracking error max_j |q_j − q_target,j|."),
        )
