"""The networks a learner trains: one actor-critic per stream, plain or equivariant.

``ModelFactory`` builds a stream's ``ActorCritic`` from its ``SubtaskSpec``; the registry
``symdex.algorithms`` picks SYMDEX's (a G-equivariant Gaussian actor and a G-invariant critic,
``symdex.learning.equivariant``) or plain MLPs for the baselines. Actors take tensors, not
TensorDicts, so any ``nn.Module`` with ``distribution`` plugs in.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from rsl_rl.modules import MLP
from torch import nn
from torch.distributions import Normal

from symdex.learning.equivariant import EquivariantGaussianActor, InvariantValue
from symdex.learning.vec_env import SubtaskSpec


@dataclass(frozen=True)
class ActorCritic:
    """One subtask's networks.

    ``actor(obs (B, obs_dim)) -> mean (B, action_dim)`` (the deterministic action) and
    ``actor.distribution(obs) -> Normal`` (diagonal, summed over the last dim for log-probs);
    ``critic(critic_obs (B, critic_obs_dim)) -> (B, 1)``, in normalised units when value
    normalisation is on. A network with a ``normalizer`` submodule that has ``update(x)`` (e.g.
    ``SymmetricNormalizer``) gets the rollout's observations after every update, as rsl_rl's
    ``update_normalization`` does. ``EquivariantGaussianActor`` / ``InvariantValue`` fit as they are.
    """

    actor: nn.Module
    critic: nn.Module


ModelFactory = Callable[[SubtaskSpec], ActorCritic]
"""Builds a subtask's actor-critic from its spec (dims and representations)."""


class MLPGaussianActor(nn.Module):
    """Plain MLP mean with a state-independent, learned log-std (initialised to ``log(init_std)``)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden_dims: Sequence[int], activation: str, init_std: float):
        super().__init__()
        self.mlp = MLP(obs_dim, action_dim, list(hidden_dims), activation)
        self.log_std = nn.Parameter(torch.full((action_dim,), math.log(init_std)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mlp(obs)

    def distribution(self, obs: torch.Tensor) -> Normal:
        mean = self(obs)
        return Normal(mean, self.log_std.exp().expand_as(mean), validate_args=False)


def mlp_actor_critic(
    hidden_dims: Sequence[int] = (256, 256, 256), activation: str = "elu", init_std: float = 1.0
) -> ModelFactory:
    """Plain (non-equivariant) MLP actor-critics, e.g. for the IPPO-style baselines."""

    def build(spec: SubtaskSpec) -> ActorCritic:
        return ActorCritic(
            actor=MLPGaussianActor(spec.obs_dim, spec.action_dim, hidden_dims, activation, init_std),
            critic=MLP(spec.critic_obs_dim, 1, list(hidden_dims), activation),
        )

    return build


def equivariant_actor_critic(
    hidden_dims: Sequence[int] = (256, 256, 256),
    activation: str = "elu",
    obs_normalization: bool = False,
    init_std: float = 1.0,
) -> ModelFactory:
    """SYMDEX's networks: a G-equivariant Gaussian actor and a G-invariant critic per subtask."""

    def build(spec: SubtaskSpec) -> ActorCritic:
        return ActorCritic(
            actor=EquivariantGaussianActor(
                spec.obs_rep, spec.action_rep, hidden_dims, activation, obs_normalization=obs_normalization,
                init_log_std=math.log(init_std),
            ),
            critic=InvariantValue(spec.critic_obs_rep, hidden_dims, activation, obs_normalization=obs_normalization),
        )

    return build
