"""A tiny C2-symmetric two-arm environment following ``symdex.learning.vec_env``'s contract.

Two 2-D points ("arms") on a plane mirrored by y -> -y; arm 0 is based at (0, -0.5) (right),
arm 1 at (0, 0.5) (left). Subtask "fetch" reaches an object placed on one side, subtask "home"
keeps the other arm at its base. The object is on arm 0's side unless the world is mirrored
(probability 1/2 at every reset), in which case it is on arm 1's side and the roles swap, exactly
the paper's group action on agent-task pairs. Observations are in world coordinates, so a mirrored
world's observation of a subtask is the mirror of an original world's.

Fully vectorised; randomness comes from the environment's own seeded generator, and
``state_dict`` covers it, so runs resume bitwise.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import torch
from tensordict import TensorDict

from symdex.groups import C2, Representation, SignedPerm
from symdex.learning.vec_env import SubtaskSpec

STEP = 0.1  # distance a unit action moves a point per step
SUCCESS_RADIUS = 0.1


def _mirror_rep(num_vectors: int, num_scalars: int = 0) -> Representation:
    """``num_vectors`` 2-D vectors (y flips) followed by ``num_scalars`` invariant scalars."""
    signs = (1.0, -1.0) * num_vectors + (1.0,) * num_scalars
    return Representation(C2, SignedPerm(tuple(range(len(signs))), signs), f"mirror{num_vectors}v{num_scalars}s")


class ToyReachEnv:
    """``num_envs`` worlds; success when both arms are within ``SUCCESS_RADIUS`` of their targets."""

    def __init__(self, num_envs: int = 64, max_episode_length: int = 30, seed: int = 0, device: str = "cpu") -> None:
        self.num_envs = num_envs
        self.num_agents = 2
        self.agent_action_dim = 2
        self.num_actions = 4
        self.max_episode_length = max_episode_length
        self.device = device
        self.group = C2
        self.subtasks = (
            SubtaskSpec("fetch", 4, 5, 2, _mirror_rep(2), _mirror_rep(2, 1), _mirror_rep(1)),
            SubtaskSpec("home", 6, 7, 2, _mirror_rep(3), _mirror_rep(3, 1), _mirror_rep(1)),
        )
        # The joint action (both arms' steps) under the mirror: the arms swap, y flips (E-PPO's action space).
        self.symmetry = SimpleNamespace(joints=Representation(C2, SignedPerm((2, 3, 0, 1), (1.0, -1.0, 1.0, -1.0)),
                                                              "toy joints"))
        self.base = torch.tensor([[0.0, -0.5], [0.0, 0.5]], device=device)
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.points = torch.zeros(num_envs, 2, 2, device=device)
        self.object = torch.zeros(num_envs, 2, device=device)
        self.mirrored = torch.zeros(num_envs, dtype=torch.bool, device=device)
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long, device=device)
        self._stage = 0
        self.reset()

    @property
    def subtask_agent(self) -> torch.Tensor:
        fetcher = self.mirrored.long()
        return torch.stack([fetcher, 1 - fetcher], dim=1)

    @property
    def curriculum_stage(self) -> int:
        return self._stage

    def set_curriculum_stage(self, stage: int) -> None:
        """Later stages spread the object further along x (applies from the next resets)."""
        self._stage = stage

    def _rand(self, *shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=self.generator, device=self.device)

    def _reset_worlds(self, mask: torch.Tensor) -> None:
        # Draw for every world and select, so the generator advances the same way whichever worlds reset.
        mirrored = self._rand(self.num_envs) < 0.5
        half_width = 0.2 + 0.03 * self._stage
        obj_x = (2 * self._rand(self.num_envs) - 1) * half_width
        obj_y = -(0.2 + 0.5 * self._rand(self.num_envs))  # arm 0's side
        obj = torch.stack([obj_x, obj_y], 1)
        obj = torch.where(mirrored.unsqueeze(1), obj * torch.tensor([1.0, -1.0], device=self.device), obj)
        points = self.base + 0.6 * (self._rand(self.num_envs, 2, 2) - 0.5)
        self.mirrored = torch.where(mask, mirrored, self.mirrored)
        self.object = torch.where(mask.unsqueeze(1), obj, self.object)
        self.points = torch.where(mask.view(-1, 1, 1), points, self.points)
        self.episode_length_buf = torch.where(mask, 0, self.episode_length_buf)

    def _targets_and_arms(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Fetch arm's point, home arm's point, home arm's base."""
        rows = torch.arange(self.num_envs, device=self.device)
        fetcher, homer = self.subtask_agent.unbind(1)
        return self.points[rows, fetcher], self.points[rows, homer], self.base[homer]

    def get_observations(self) -> TensorDict:
        p_fetch, p_home, home = self._targets_and_arms()
        time_left = (1.0 - self.episode_length_buf.float() / self.max_episode_length).unsqueeze(1)
        fetch = torch.cat([p_fetch, self.object - p_fetch], 1)
        homing = torch.cat([p_home, home - p_home, self.object - p_home], 1)
        return TensorDict(
            {
                "fetch": TensorDict({"policy": fetch, "critic": torch.cat([fetch, time_left], 1)}, [self.num_envs]),
                "home": TensorDict({"policy": homing, "critic": torch.cat([homing, time_left], 1)}, [self.num_envs]),
            },
            [self.num_envs],
        )

    def reset(self) -> TensorDict:
        self._reset_worlds(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        return self.get_observations()

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict[str, Any]]:
        self.points = self.points + STEP * actions.clamp(-1.0, 1.0).view(self.num_envs, 2, 2)
        self.episode_length_buf = self.episode_length_buf + 1
        p_fetch, p_home, home = self._targets_and_arms()
        distances = torch.stack([(p_fetch - self.object).norm(dim=1), (p_home - home).norm(dim=1)], 1)
        success = (distances < SUCCESS_RADIUS).all(dim=1)
        time_outs = (self.episode_length_buf >= self.max_episode_length) & ~success
        dones = success | time_outs
        extras: dict[str, Any] = {
            "time_outs": time_outs,
            "success": success,
            "element": self.mirrored.long(),
            "final_observations": self.get_observations(),
            "log": {"fetch_distance": float(distances[:, 0].mean()), "home_distance": float(distances[:, 1].mean())},
        }
        self._reset_worlds(dones)
        return self.get_observations(), -distances, dones, extras

    def state_dict(self) -> dict[str, Any]:
        return {
            "points": self.points.clone(),
            "object": self.object.clone(),
            "mirrored": self.mirrored.clone(),
            "episode_length_buf": self.episode_length_buf.clone(),
            "stage": self._stage,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.points = state["points"].to(self.device)
        self.object = state["object"].to(self.device)
        self.mirrored = state["mirrored"].to(self.device)
        self.episode_length_buf = state["episode_length_buf"].to(self.device)
        self._stage = int(state["stage"])
        self.generator.set_state(state["generator"])


class NonFiniteReachEnv(ToyReachEnv):
    """ToyReachEnv whose third step hands the learner a non-finite input in ``worlds``: a NaN reward
    of subtask "home" (``target`` "reward") or an infinite first critic observation of "fetch"
    ("obs"), which every stream reads."""

    def __init__(self, target: str, worlds: list[int], **kwargs) -> None:
        self.target, self.worlds = target, worlds
        self.steps = 0
        super().__init__(**kwargs)

    def step(self, actions: torch.Tensor):
        obs, rewards, dones, extras = super().step(actions)
        self.steps += 1
        if self.steps == 3:
            if self.target == "reward":
                rewards[self.worlds, 1] = math.nan
            else:
                obs["fetch"]["critic"][self.worlds, 0] = math.inf
        return obs, rewards, dones, extras
