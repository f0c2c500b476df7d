"""The learner protocol: what the runner asks of the algorithm that trains one stream.

The runner (``symdex.learning.runner``) owns everything around learning: the env step and its
checks, the curriculum, evaluation, logging and checkpoints. A learner owns one stream's policy
and how it learns from what the stream sees. One iteration of the runner, for every stream:

1. ``next_iteration``: how many env steps to collect, and whether the update changes the policy
   (evaluation counts those updates);
2. each step, ``act`` (the actions to execute, sampled for exploration), then
   ``process_env_step`` with what the step gave the stream;
3. ``finish_rollout`` with the observation after the last step and the episodes that ended
   (``discard_rollout`` instead when a check of the rollout failed);
4. ``update``, which learns and returns its measures.

Evaluation plays ``act_inference`` (deterministic) from fresh resets and tells ``reset`` which
worlds start an episode; ``train_mode`` brackets it. ``state_dict`` is the learner's part of a
checkpoint. ``SubtaskPPO`` (``symdex.learning.ppo``) and ``StudentLearner``
(``symdex.learning.distillation``) implement it; docs/adding_an_algorithm.md says how to add one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import torch
from tensordict import TensorDict
from torch import nn


@dataclass(frozen=True)
class Iteration:
    """What a learner's next iteration takes: ``env_steps`` steps of every world (0: none), and
    whether its update trains the policy that acts (collecting data does not)."""

    env_steps: int
    trains_policy: bool


@dataclass(frozen=True)
class Episodes:
    """The episodes that ended during a rollout, of every rank's worlds, by the group element they
    started from: ``ended[g]`` of them, ``succeeded[g]`` successfully."""

    ended: tuple[int, ...]
    succeeded: tuple[int, ...]


class Acting(Protocol):
    """What evaluation needs of a stream's policy."""

    def act_inference(self, obs: TensorDict) -> torch.Tensor:
        """The deterministic action (N, action dim) for the stream's observations ``obs``."""

    def reset(self, dones: torch.Tensor) -> None:
        """The worlds where ``dones`` (N,) holds start a new episode: a policy whose actions span
        steps (a student's action chunks) plans them afresh."""


class Learner(Acting, Protocol):
    """One stream's learning algorithm (see the module docstring)."""

    actor: nn.Module  # the policy network, as exported and saved in policy files

    def next_iteration(self) -> Iteration: ...

    def act(self, obs: TensorDict) -> torch.Tensor:
        """The actions to execute on ``obs``; records what the update will need of them."""

    def process_env_step(self, rewards: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor,
                         final_obs: TensorDict | None) -> None:
        """The stream's rewards (N,), the dones and time-outs (N,), and for done worlds the
        observation reached before their reset (None if the env gives none)."""

    def finish_rollout(self, last_obs: TensorDict, episodes: Episodes) -> None: ...

    def discard_rollout(self) -> None:
        """Forget what the rollout so far collected: the runner drops it after an error, so that a
        caller who handles the error can train on."""

    def update(self) -> dict[str, float]:
        """Learn from the rollout. The measures are logged as ``loss/<stream>/<name>`` (a name
        ``<optimizer>_lr`` as ``lr/<stream>/<optimizer>``), a name with a ``/`` as it is."""

    def train_mode(self, training: bool) -> None: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict``'s contents; raise ``KeyError``, ``RuntimeError`` or ``ValueError``
        (the runner names the checkpoint and the stream) for a state that does not fit."""
