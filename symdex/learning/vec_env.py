"""The contract between SYMDEX environments and the multi-critic PPO runner.

An environment holds ``num_envs`` worlds, each with ``num_agents`` arms and one subtask per arm.
Observations and rewards are given per *subtask*, not per arm: subtask ``k`` of world ``n`` is done
by arm ``subtask_agent[n, k]`` for the current observation. That assignment is the paper's group
action on agent-task pairs; it changes only at resets (a mirrored scene swaps the roles).

``step`` auto-resets finished worlds (as Isaac Lab does), so the observation it returns for a done
world is the first one of its next episode. What ``step``, ``reset`` and ``get_observations`` return
belongs to the caller: a later step must not change it (the runner stores an observation only after
the step its action caused, as rsl_rl does). Extras the runner reads:

- ``"time_outs"`` (N,) bool: the episode was truncated by the time limit, not by a terminal state;
  the runner bootstraps those rewards with the critic's value of the final observation.
- ``"success"`` (N,) bool: the episode that ended this step succeeded.
- ``"element"`` (N,) long: the group element the episode that ended this step started from (0: the
  identity; for C2, 1 is the mirror image).
- ``"capacity_overflow"`` (optional) (N,) bool: the simulation dropped contacts or constraint rows
  of this world in this step, so its physics is wrong there; evaluation counts the worlds it
  spoils (``EvalResult.num_overflowed``).
- ``"log"`` dict name -> float: scalars to log (reward terms, ...).
- ``"final_observations"`` (optional) TensorDict shaped like ``get_observations()``: for done worlds
  the observation of the state reached *before* the reset, under the old subtask assignment (other
  rows may hold anything finite). Without it the runner falls back to rsl_rl's approximation of
  bootstrapping a timeout with the value of the observation the last action was taken from.

Agent ``a``'s slice of the joint action is ``actions[:, a * agent_action_dim:(a + 1) * agent_action_dim]``.

Optional attributes, which env adapters (``symdex.learning.adapters``) set:

- ``num_worlds`` (default ``num_envs``): rows ``0..num_worlds-1`` are one per world, later rows
  repeat worlds (E-IPPO's second arm); episodes, success and env-steps are counted on the first.
- ``shared_critic`` (default False): every stream sees the same critic observation and reward,
  so the runner gives them one critic (SM-c's centralised value function).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDict

from symdex.groups import CyclicGroup, Representation


@dataclass(frozen=True)
class SubtaskSpec:
    """Shapes and symmetry representations of one subtask's observation and action spaces."""

    name: str
    obs_dim: int
    critic_obs_dim: int
    action_dim: int
    obs_rep: Representation
    critic_obs_rep: Representation
    action_rep: Representation

    def __post_init__(self) -> None:
        for label, dim, rep in (
            ("obs", self.obs_dim, self.obs_rep),
            ("critic_obs", self.critic_obs_dim, self.critic_obs_rep),
            ("action", self.action_dim, self.action_rep),
        ):
            if rep.dim != dim:
                raise ValueError(f"subtask {self.name!r}: {label}_rep has dim {rep.dim}, expected {dim}")


class SymmetricVecEnv(Protocol):
    """A vectorised multi-agent, multi-subtask environment (see the module docstring)."""

    num_envs: int
    num_agents: int
    agent_action_dim: int
    num_actions: int
    max_episode_length: int
    episode_length_buf: torch.Tensor
    device: torch.device | str
    subtasks: tuple[SubtaskSpec, ...]
    subtask_agent: torch.Tensor
    group: CyclicGroup

    def get_observations(self) -> TensorDict: ...

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict[str, Any]]: ...

    def reset(self) -> TensorDict: ...

    def set_curriculum_stage(self, stage: int) -> None: ...

    @property
    def curriculum_stage(self) -> int: ...


@runtime_checkable
class StatefulEnv(Protocol):
    """An environment whose full state (including its RNG) can be saved and restored.

    Runner checkpoints include this state when the environment offers it, which is what makes a
    resumed run identical to an uninterrupted one. A physics environment that cannot offer it is
    reset on load instead.
    """

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


@runtime_checkable
class ConfiguredEnv(Protocol):
    """An environment built from a config dataclass. Runner checkpoints save it, and resuming with
    other settings (a reward weight, say) is refused like a changed runner config, except for the
    dotted paths in ``resumable_settings``: where the step runs, or what the saved env state restores."""

    @property
    def config(self) -> Any: ...

    resumable_settings: frozenset[str]
