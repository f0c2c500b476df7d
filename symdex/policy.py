"""Trained policies as files: the subtask actors (observation normalisers included) of a run, with
the training config that rebuilds their networks and their env, the curriculum stage they were
trained to, and a card of how they were made. No critics, optimisers or env state: a policy file
is a few MB where a 4096-world checkpoint is 12.

Both a policy file (``save_policy``) and a training checkpoint (``Runner.save``) load with
``load_policy``; the container is the checkpoint's (checksummed, written atomically). A training
checkpoint from before the train CLI saved its config needs that config given. ``build_for_policy``
rebuilds the env and networks a policy was trained with (through ``symdex.experiment``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from .config import ConfigError, from_dict
from .experiment import TrainConfig, build
from .learning.adapters import STUDENT_STREAM
from .learning.checkpoint import CheckpointError, network_mismatch, read_checkpoint, write_checksummed

POLICY_FORMAT = "symdex-policy-v1"


@dataclass
class Policy:
    saved_config: dict[str, Any] | None  # the TrainConfig it was trained with, as saved (None: not saved)
    stage: int
    subtasks: list[list[Any]]  # [name, obs dim, critic obs dim, action dim] per subtask
    actors: dict[str, dict[str, torch.Tensor]]  # subtask name -> actor state dict
    card: dict[str, Any] = field(default_factory=dict)
    path: str = ""

    def train_config(self, override: TrainConfig | None = None) -> TrainConfig:
        """The TrainConfig that rebuilds the policy's env and networks: ``override`` if given, else
        the saved one. Raises ``CheckpointError`` if there is neither."""
        if override is not None:
            return override
        if self.saved_config is None:
            raise CheckpointError(f"{self.path}: this checkpoint holds no training config; name the one it was "
                                  "trained with (--config)")
        try:
            return from_dict(TrainConfig, self.saved_config, f"{self.path} (saved config)")
        except ConfigError as error:
            raise CheckpointError(str(error)) from error


def save_policy(path: str, runner, train_config, card: dict[str, Any]) -> None:
    """Write ``runner``'s actors as a policy file, with ``train_config`` and the runner's stage."""
    write_checksummed(path, {
        "format": POLICY_FORMAT,
        "train_config": dataclasses.asdict(train_config),
        "stage": runner.curriculum.stage,
        "subtasks": [[s.name, s.obs_dim, s.critic_obs_dim, s.action_dim] for s in runner.env.subtasks],
        "actors": {name: {k: v.detach().cpu() for k, v in alg.actor.state_dict().items()}
                   for name, alg in runner.algorithms.items()},
        "card": card,
    })


def load_policy(path: str) -> Policy:
    """A policy file, or the actors of a training checkpoint. Raises ``CheckpointError``."""
    return policy_from_state(read_policy_file(path), path)


def read_policy_file(path: str) -> dict:
    """The checksummed contents of what a ``--checkpoint`` names. Raises ``CheckpointError``."""
    if Path(path).suffix == ".onnx":  # the export a run writes next to its policy file
        raise CheckpointError(f"{path} is an ONNX export (a network alone, for other runtimes); give the run's "
                              "export/policy.pt or a checkpoints/model_N.pt")
    return read_checkpoint(path)


def policy_from_state(state: dict, path: str) -> Policy:
    """The policy in a policy file's or a training checkpoint's contents (read from ``path``)."""
    try:
        if state.get("format") == POLICY_FORMAT:
            return Policy(state["train_config"], int(state["stage"]), [list(s) for s in state["subtasks"]],
                          state["actors"], dict(state["card"]), path)
        if "algorithms" in state and "signature" in state:
            if STUDENT_STREAM in state["algorithms"]:
                raise CheckpointError(f"{path} is a distillation run's checkpoint: its student is the run's "
                                      "export/student.pt")
            return Policy((state.get("metadata") or {}).get("train_config"), int(state["curriculum"]["stage"]),
                          [list(s) for s in state["signature"]["subtasks"]],
                          {name: alg["actor"] for name, alg in state["algorithms"].items()},
                          {"iteration": state["iteration"]}, path)
    except (KeyError, TypeError) as error:
        raise CheckpointError(f"{path}: incomplete policy or checkpoint: {error!r}") from error
    raise CheckpointError(f"{path}: neither a policy file nor a training checkpoint")


def load_actors(policy: Policy, subtasks, actors) -> None:
    """Load the policy's actor weights into ``actors`` (subtask name -> network built for
    ``subtasks``, the env's SubtaskSpecs) and put them in eval mode."""
    wanted = [[s.name, s.obs_dim, s.critic_obs_dim, s.action_dim] for s in subtasks]
    if policy.subtasks != wanted:
        raise CheckpointError(f"{policy.path}: trained for subtasks {policy.subtasks}, the env has {wanted}")
    for spec in subtasks:
        difference = network_mismatch(policy.actors.get(spec.name, {}), actors[spec.name])
        if difference:
            raise CheckpointError(f"{policy.path}: the actor of subtask {spec.name!r} differs from this config's "
                                  f"({difference}); trained with another --algo or model settings?")
        try:
            actors[spec.name].load_state_dict(policy.actors[spec.name])
        except (KeyError, RuntimeError) as error:
            raise CheckpointError(f"{policy.path}: the actor of subtask {spec.name!r} does not load: {error}") from error
        actors[spec.name].eval()


def build_for_policy(policy: Policy, num_envs: int, device: str, seed: int = 0, orbit: bool = False,
                     stage: int | None = None, train_config=None):
    """The env and runner the policy's config (or ``train_config``) describes, at ``num_envs``
    worlds on ``device``, with the policy's actors (one per stream of the algorithm's adapter,
    ``runner.env``) loaded and the env at ``stage`` (default: the policy's own)."""
    env, runner = build(policy.train_config(train_config), num_envs=num_envs, device=device, seed=seed, orbit=orbit)
    load_actors(policy, runner.env.subtasks, {name: alg.actor for name, alg in runner.algorithms.items()})
    stage = policy.stage if stage is None else stage
    runner.curriculum.stage = stage
    env.set_curriculum_stage(stage)
    return env, runner
