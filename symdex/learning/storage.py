"""Rollout storage for one subtask's (observation, action, reward) stream.

Reuses rsl_rl's ``RolloutStorage`` for the buffers and ``add_transition``. Two pieces are replaced:

- returns: GAE lives here (rsl_rl computes it inside its PPO and normalises advantages over the
  whole batch); values and rewards are in real (unnormalised) units and timeouts arrive already
  bootstrapped in the rewards, so the recursion is plain GAE cut at every done.
- mini-batches: a fresh permutation per epoch (rsl_rl reuses one for all epochs), given as sample
  indices: the PPO gathers them into fixed buffers (a CUDA graph reads them) and derives each
  sample's world from its index, so a non-finite loss can name the world it came from.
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

    @torch.no_grad()
    def compute_returns(self, last_values: torch.Tensor, gamma: float, lam: float) -> None:
        """GAE(gamma, lambda); ``last_values`` (N, 1) is V of the observation after the last step.

        The TD errors and decay factors are computed for all steps at once; only the recursion
        A_t = delta_t + gamma * lambda * (1 - done_t) * A_{t+1} runs per step (one fused launch).
        """
        not_done = 1.0 - self.dones.float()
        next_values = torch.cat([self.values[1:], last_values.unsqueeze(0)])
        delta = self.rewards + gamma * not_done * next_values - self.values
        decay = (gamma * lam) * not_done
        advantages = torch.empty_like(delta)
        advantages[-1] = delta[-1]
        for step in reversed(range(self.num_transitions_per_env - 1)):
            torch.addcmul(delta[step], decay[step], advantages[step + 1], out=advantages[step])
        self.advantages = advantages
        self.returns = advantages + self.values

    def minibatch_indices(self, num_mini_batches: int, num_epochs: int) -> Iterator[torch.Tensor]:
        """Yield sample indices into the time-major flattened rollout (index t * N + n is world n's
        step t) for ``num_epochs`` shuffled passes of ``num_mini_batches`` equal minibatches."""
        batch_size = self.num_envs * self.num_transitions_per_env
        if num_mini_batches > batch_size:
            raise ValueError(f"{num_mini_batches} mini-batches for only {batch_size} samples")
        mini_batch_size = batch_size // num_mini_batches
        for _ in range(num_epochs):
            perm = torch.randperm(batch_size, device=self.device)
            for i in range(num_mini_batches):
                yield perm[i * mini_batch_size : (i + 1) * mini_batch_size]
