"""Rollout storage for one subtask's (observation, action, reward) stream.

Reuses rsl_rl's ``RolloutStorage`` for the buffers and ``add_transition``. Two pieces are replaced:

- returns: GAE lives here (rsl_rl computes it inside its PPO and normalises advantages over the
  whole batch); values and rewards are in real (unnormalised) units and timeouts arrive already
  bootstrapped in the rewards, so the recursion is plain GAE cut at every done.
- mini-batches: a fresh permutation per epoch (rsl_rl reuses one for all epochs), and each batch
  comes with the world index of every sample so a non-finite loss can name the world it came from.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict


class SubtaskRolloutStorage(RolloutStorage):
    """``(T, N)`` buffers of one subtask; ``N`` worlds, ``T`` steps per rollout."""

    def __init__(self, num_envs: int, num_steps: int, obs: TensorDict, action_dim: int, device: str) -> None:
        super().__init__("rl", num_envs, num_steps, obs, [action_dim], device)

    def compute_returns(self, last_values: torch.Tensor, gamma: float, lam: float) -> None:
        """GAE(gamma, lambda); ``last_values`` (N, 1) is V of the observation after the last step."""
        advantage = torch.zeros_like(last_values)
        next_values = last_values
        for step in reversed(range(self.num_transitions_per_env)):
            not_done = 1.0 - self.dones[step].float()
            delta = self.rewards[step] + not_done * gamma * next_values - self.values[step]
            advantage = delta + not_done * gamma * lam * advantage
            self.returns[step] = advantage + self.values[step]
            next_values = self.values[step]
        self.advantages = self.returns - self.values

    def mini_batches(
        self, num_mini_batches: int, num_epochs: int
    ) -> Iterator[tuple[torch.Tensor, RolloutStorage.Batch]]:
        """Yield ``(world_index, batch)`` for ``num_epochs`` shuffled passes over the rollout."""
        batch_size = self.num_envs * self.num_transitions_per_env
        if num_mini_batches > batch_size:
            raise ValueError(f"{num_mini_batches} mini-batches for only {batch_size} samples")
        mini_batch_size = batch_size // num_mini_batches
        observations = self.observations.flatten(0, 1)
        actions = self.actions.flatten(0, 1)
        values = self.values.flatten(0, 1)
        returns = self.returns.flatten(0, 1)
        log_prob = self.actions_log_prob.flatten(0, 1)
        advantages = self.advantages.flatten(0, 1)
        dist_params = tuple(p.flatten(0, 1) for p in self.distribution_params)  # type: ignore[union-attr]
        for _ in range(num_epochs):
            perm = torch.randperm(batch_size, device=self.device)
            for i in range(num_mini_batches):
                idx = perm[i * mini_batch_size : (i + 1) * mini_batch_size]
                # Samples are flattened time-major, so index t * N + n belongs to world n.
                yield idx % self.num_envs, RolloutStorage.Batch(
                    observations=observations[idx],  # type: ignore[arg-type]
                    actions=actions[idx],
                    values=values[idx],
                    advantages=advantages[idx],
                    returns=returns[idx],
                    old_actions_log_prob=log_prob[idx],
                    old_distribution_params=tuple(p[idx] for p in dist_params),
                )
