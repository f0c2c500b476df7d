"""Multi-critic PPO runner (the paper's Algorithm 1): one actor-critic per subtask.

Each rollout step, subtask ``k``'s policy acts on its observation in every world and its action is
written into the slice of the arm that holds ``k`` there (``env.subtask_agent``); subtask ``k``'s
PPO stores that (observation, action, reward ``rewards[:, k]``) stream, so whichever arm did the
subtask, its own critic, GAE, value normaliser and optimisers see it. Dones are shared.

The paper's baselines run on this runner unchanged: an env adapter (``symdex.learning.adapters``)
presents other streams than the task's subtasks (one global stream, one per arm, the arms as rows
of one stream, streams that share one critic), and the registry ``symdex.algorithms.ALGOS`` pairs
each with its networks.

rsl_rl's ``OnPolicyRunner`` and ``Logger`` are not used: they drive one PPO over one reward, and
their logger is tied to rsl_rl's config dict. Reused: ``LogWriter`` (the writer interface, so
rsl_rl's W&B/Neptune writers or a dashboard plug in) and the rollout-under-inference-mode pattern.

Exact resume: a checkpoint holds models, optimisers, value normalisers, curriculum, iteration,
config and the torch/numpy/python (and CUDA) RNG states, plus the environment's own state (incl.
its RNG) when the environment is a ``StatefulEnv``. With that, N iterations equal k iterations,
save, load into a fresh runner and environment, and N - k more. An environment without state is
reset on load (the resumed run is then statistically, not bitwise, the same). Episode statistics
kept only for logging restart after a load. A load refuses a changed runner config, and a changed
env config when the environment is a ``ConfiguredEnv``, unless told to accept them; seeds may differ,
as the checkpoint restores the RNG states they fed.

Under torch.distributed (a process group of R ranks, e.g. from torchrun) each rank runs this runner
on its own environment, which the caller seeds apart (``distributed.rank_seed``; the runner does so
for its own RNG): rollouts stay local, updates and the curriculum are shared as
``symdex.learning.distributed`` describes, log writers write and periodic evaluation runs on rank
0 only, and ``save`` (called by all ranks) writes one checkpoint with every rank's environment and
RNG state, which ``load`` gives back to each rank; a checkpoint loads only into as many ranks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import math
import os
import random
import tempfile
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from rsl_rl.utils.log_writer import LogWriter
from tensordict import TensorDict

from symdex.learning import distributed
from symdex.learning.curriculum import CurriculumConfig, CurriculumManager
from symdex.learning.ppo import (
    NO_WORLD, ActorCritic, FiniteGuard, ModelFactory, NonFiniteError, PPOConfig, SubtaskPPO,
)
from symdex.learning.storage import SubtaskRolloutStorage
from symdex.learning.vec_env import ConfiguredEnv, StatefulEnv, SymmetricVecEnv

MetricsCallback = Callable[[int, Mapping[str, float]], None]
"""Called after every iteration with (iteration, metrics); e.g. a live dashboard."""

_MAGIC = b"SYMDEX-CHECKPOINT v1\n"
_FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint file is unreadable, corrupt, or does not fit this runner."""


class TensorBoardLogWriter(LogWriter):
    """rsl_rl's writer interface over ``torch.utils.tensorboard.SummaryWriter``."""

    def __init__(self, log_dir: str) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self._writer = SummaryWriter(log_dir=log_dir, flush_secs=10)

    def add_scalar(self, tag: str, scalar_value: float, global_step: int) -> None:
        self._writer.add_scalar(tag, scalar_value, global_step)

    def stop(self) -> None:
        self._writer.close()


@dataclass(frozen=True)
class RunnerConfig:
    """Runner hyper-parameters; defaults are the paper's (horizon 64, curriculum) and the release's
    evaluation schedule (every 20 iterations, 100 deterministic steps)."""

    num_steps_per_env: int = 64
    ppo: PPOConfig = PPOConfig()
    subtask_ppo: Mapping[str, PPOConfig] = field(default_factory=dict)  # per-subtask overrides
    curriculum: CurriculumConfig = CurriculumConfig()
    eval_interval: int = 20  # 0: never during learn()
    eval_steps: int = 100
    save_interval: int = 100  # 0: only at the end of learn()
    seed: int = 0
    # Start training (and resume after each evaluation, which resets every world) with episode
    # lengths drawn uniformly from [0, max_episode_length), as rsl_rl's init_at_random_ep_len does
    # in Isaac Lab: otherwise all worlds time out on the same step and every rollout is a
    # different, correlated slice of the episode.
    random_episode_lengths: bool = True
    # torch's float32 matrix products on CUDA: "high" lets them use TF32 tensor cores (10 mantissa
    # bits, so outputs agree to about 1e-3 and equivariance holds to that, not to float rounding).
    matmul_precision: Literal["highest", "high"] = "highest"

    def ppo_for(self, subtask: str) -> PPOConfig:
        return self.subtask_ppo.get(subtask, self.ppo)


# The task's reward per world and step, summed over its subtasks: comparable across algorithms,
# whose per-stream rewards (reward/<stream>) are not.
TASK_REWARD = "reward/all_subtasks"


@dataclass(frozen=True)
class EvalResult:
    """Success of each world's first episode; split by whether that episode started mirrored (for a
    group larger than C2: from any non-identity element).

    Worlds whose first episode did not finish within the evaluated steps are left out of the rates
    (their start's mirror flag is only reported when an episode ends) and counted in ``num_unfinished``.
    ``success_by_element[g]`` is the success of the first episodes that started from element g (NaN
    where none did), ``num_by_element[g]`` their count: four numbers for C4.
    """

    success_rate: float
    success_original: float
    success_mirrored: float
    num_original: int
    num_mirrored: int
    num_unfinished: int
    success_by_element: tuple[float, ...] = ()
    num_by_element: tuple[int, ...] = ()

    def metrics(self) -> dict[str, float]:
        """The ``eval/*`` scalars an evaluation logs (symdex.compare reads them)."""
        return {"eval/success": self.success_rate, "eval/success_original": self.success_original,
                "eval/success_mirrored": self.success_mirrored,
                **{f"eval/success_element_{g}": rate for g, rate in enumerate(self.success_by_element)}}


def scatter_subtask_actions(
    actions: Sequence[torch.Tensor], subtask_agent: torch.Tensor, num_agents: int
) -> torch.Tensor:
    """Joint action (N, num_agents * D): subtask k's action (N, D) goes to arm ``subtask_agent[n, k]``.

    Arms holding no subtask get zeros. A world that assigns two subtasks to one arm gets only one of
    them: ``lowest_overloaded_world`` finds such worlds (the runner raises on them).
    """
    stacked = torch.stack(list(actions), dim=1)  # (N, K, D)
    n, k, d = stacked.shape
    joint = stacked.new_zeros(n, num_agents, d)
    joint.scatter_(1, subtask_agent.unsqueeze(-1).expand(n, k, d), stacked)
    return joint.reshape(n, num_agents * d)


def lowest_overloaded_world(subtask_agent: torch.Tensor, num_agents: int) -> torch.Tensor:
    """Device scalar: the lowest world whose ``subtask_agent`` row names an arm twice, else ``NO_WORLD``."""
    load = torch.zeros(subtask_agent.shape[0], num_agents, dtype=torch.long, device=subtask_agent.device)
    load.scatter_add_(1, subtask_agent, torch.ones_like(subtask_agent))
    worlds = torch.arange(subtask_agent.shape[0], device=subtask_agent.device)
    return torch.where((load > 1).any(dim=1), worlds, NO_WORLD).min()


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)  # also seeds every CUDA device


class MultiTaskPPORunner:
    """Trains ``env.subtasks`` with one ``SubtaskPPO`` each; see the module docstring."""

    def __init__(
        self,
        env: SymmetricVecEnv,
        model_factory: ModelFactory,
        cfg: RunnerConfig = RunnerConfig(),
        log_writers: Sequence[LogWriter] = (),
        callbacks: Sequence[MetricsCallback] = (),
    ) -> None:
        self.env = env
        self.cfg = cfg
        self.device = str(env.device)
        self.log_writers = list(log_writers)
        self.callbacks = list(callbacks)
        # An adapter may present several rows per world (E-IPPO: one per arm); episodes, success and
        # throughput are counted on the first num_worlds rows, one per world (see vec_env).
        self.num_worlds = getattr(env, "num_worlds", env.num_envs)
        # Under torch.distributed each rank holds num_worlds of the run's worlds (distributed.py).
        self.rank, self.world_size = distributed.rank(), distributed.world_size()
        self._validate_env()
        if cfg.eval_interval and cfg.eval_steps < env.max_episode_length:
            # Rates count finished first episodes: a shorter evaluation would miss every time-out
            # and report the early endings (successes, drops) as if they were all the episodes.
            raise ValueError(f"eval_steps ({cfg.eval_steps}) must cover an episode ({env.max_episode_length} "
                             "steps) for the evaluation's success rate to count the episodes that time out")
        unknown = set(cfg.subtask_ppo) - {s.name for s in env.subtasks}
        if unknown:
            raise ValueError(f"subtask_ppo names unknown subtasks {sorted(unknown)}")
        batch = env.num_envs * cfg.num_steps_per_env
        for spec in env.subtasks:
            minibatches = cfg.ppo_for(spec.name).num_mini_batches
            if minibatches < 1 or batch // minibatches < 2:  # advantage normalisation needs two samples per minibatch
                raise ValueError(f"{env.num_envs} worlds x {cfg.num_steps_per_env} steps cannot be split into "
                                 f"{minibatches} minibatches of at least 2 samples (subtask {spec.name!r})")
        seed_everything(distributed.rank_seed(cfg.seed, self.rank))
        torch.set_float32_matmul_precision(cfg.matmul_precision)
        obs = env.get_observations()
        self._check_obs_shapes(obs)
        self.algorithms: dict[str, SubtaskPPO] = {}
        for spec in env.subtasks:
            storage = SubtaskRolloutStorage(
                env.num_envs, cfg.num_steps_per_env, obs[spec.name], spec.action_dim, self.device
            )
            models = model_factory(spec)
            if self.algorithms and getattr(env, "shared_critic", False):
                # One value function for all streams (their critic input and reward are the same): the
                # first stream's critic, which that stream trains.
                source = next(iter(self.algorithms.values()))
                models = ActorCritic(models.actor, source.critic)
            else:
                source = None
            self.algorithms[spec.name] = SubtaskPPO(
                spec, models, cfg.ppo_for(spec.name), storage, self.device, value_source=source
            )
        distributed.broadcast_modules(module for alg in self.algorithms.values() for module in alg.trained_modules())
        self.curriculum = CurriculumManager(cfg.curriculum)
        self.iteration = 0
        # What the caller wants kept with the checkpoints (the train CLI: its whole config, so a
        # policy can be rebuilt from a checkpoint alone); saved and restored, never compared.
        self.metadata: dict[str, Any] = {}
        self._obs = obs
        self._guard = FiniteGuard()
        self._overloaded_world = torch.tensor(NO_WORLD, device=self.device)
        self._desynchronize_episodes()

    def _desynchronize_episodes(self) -> None:
        if self.cfg.random_episode_lengths:
            lengths = self.env.episode_length_buf
            # In place (the buffer may be a view of the simulator's own array), under inference
            # mode as it may have been made there by a reset. An observation of elapsed time
            # catches up at the next step.
            with torch.inference_mode():
                lengths.copy_(torch.randint_like(lengths, high=int(self.env.max_episode_length)))

    def _validate_env(self) -> None:
        env = self.env
        names = [s.name for s in env.subtasks]
        if len(set(names)) != len(names):
            raise ValueError(f"subtask names must be unique, got {names}")
        if len(names) > env.num_agents:
            raise ValueError(f"{len(names)} subtasks for {env.num_agents} agents")
        if env.num_actions != env.num_agents * env.agent_action_dim:
            raise ValueError(f"num_actions {env.num_actions} != num_agents * agent_action_dim")
        for spec in env.subtasks:
            if spec.action_dim != env.agent_action_dim:
                raise ValueError(
                    f"subtask {spec.name!r} has action_dim {spec.action_dim}, arms take {env.agent_action_dim}"
                )

    def _check_obs_shapes(self, obs: TensorDict) -> None:
        for spec in self.env.subtasks:
            for key, dim in (("policy", spec.obs_dim), ("critic", spec.critic_obs_dim)):
                shape = tuple(obs[spec.name][key].shape)
                if shape != (self.env.num_envs, dim):
                    expected = (self.env.num_envs, dim)
                    raise ValueError(f"subtask {spec.name!r} {key} obs has shape {shape}, expected {expected}")

    # ------------------------------------------------------------------ rollout and training

    def _env_step(
        self, actions: Sequence[torch.Tensor]
    ) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """One env step; its checks are recorded on the device and raised by ``_raise_recorded_errors``."""
        subtask_agent = self.env.subtask_agent
        torch.minimum(self._overloaded_world, lowest_overloaded_world(subtask_agent, self.env.num_agents),
                      out=self._overloaded_world)
        joint = scatter_subtask_actions(actions, subtask_agent, self.env.num_agents)
        obs, rewards, dones, extras = self.env.step(joint)
        final = extras.get("final_observations")
        for k, name in enumerate(self.algorithms):
            terms = {"policy obs": obs[name]["policy"], "critic obs": obs[name]["critic"], "reward": rewards[:, k]}
            if final is not None:
                terms["final critic obs"] = final[name]["critic"]
            self._guard.record(name, terms)
        return obs, rewards, dones, extras

    def _raise_recorded_errors(self, across_ranks: bool = True) -> None:
        """Raise for what the steps since the last call recorded (before any of it reaches an update);
        ``across_ranks``: for what any rank recorded, on every rank (all of them must call)."""
        rows = self.env.num_envs if across_ranks and self.world_size > 1 else None
        world = int(self._overloaded_world if rows is None else distributed.lowest_world(self._overloaded_world, rows))
        if world != NO_WORLD:
            self._overloaded_world.fill_(NO_WORLD)
            self._guard.reset()
            raise ValueError(f"subtask_agent assigns two subtasks to one arm in world {world}")
        self._guard.raise_if_any(rows)

    def _discard_rollout(self) -> None:
        for alg in self.algorithms.values():
            alg.storage.clear()
        self._obs = self.env.get_observations()

    def _rollout(self) -> dict[str, Any]:
        env, steps, w = self.env, self.cfg.num_steps_per_env, self.num_worlds
        # done, success, transformed (the episode started from a non-identity group element), per world
        flags = torch.zeros(3, steps, w, dtype=torch.bool, device=self.device)
        reward_sum = torch.zeros(len(self.algorithms), device=self.device)
        # The task's reward summed over its subtasks, per world: what every algorithm's streams split
        # or share differently (SM-c's two streams both get it, E-IPPO's rows each get one arm's).
        task_reward_sum = torch.zeros((), device=self.device)
        env_log: dict[tuple[str, ...], torch.Tensor] = {}  # per name set, stacked on the device: one sync at the end
        obs = self._obs
        with torch.inference_mode():
            for step in range(steps):
                actions = [alg.act(obs[name]) for name, alg in self.algorithms.items()]
                obs, rewards, dones, extras = self._env_step(actions)
                time_outs = extras["time_outs"] & dones  # a timeout is a kind of done; never bootstrap a live world
                final = extras.get("final_observations")
                for k, (name, alg) in enumerate(self.algorithms.items()):
                    alg.process_env_step(rewards[:, k], dones, time_outs, None if final is None else final[name])
                reward_sum += rewards.sum(dim=0)
                task_reward_sum += extras.get("task_reward", rewards).sum()
                flags[:, step] = torch.stack([dones[:w], (extras["success"] & dones)[:w],
                                              ((extras["element"] != 0) & dones)[:w]])
                log = extras["log"]
                if log:
                    names = tuple(log)  # normally the same every step; summed per name set otherwise
                    values = torch.stack([torch.as_tensor(v, dtype=torch.float32, device=self.device)
                                          for v in log.values()])
                    env_log[names] = values if names not in env_log else env_log[names] + values
            self._raise_recorded_errors()
            for name, alg in self.algorithms.items():
                alg.compute_returns(obs[name])
            # Over the ranks (their worlds end to end): the curriculum and the logs count the whole run's episodes.
            done, success, mirrored = distributed.gather_worlds(flags, dim=2)
            totals = distributed.all_reduce_(torch.cat([reward_sum, task_reward_sum.reshape(1)]))
        self._obs = obs
        # Time-major boolean indexing keeps the order in which the episodes finished.
        self.curriculum.record(success[done])
        ranks = self.world_size
        return {
            "reward_mean": (totals[:-1] / (steps * env.num_envs * ranks)).tolist(),
            "task_reward_mean": float(totals[-1] / (steps * w * ranks)),
            "counts": torch.stack(
                [(done & ~mirrored).sum(), (success & ~mirrored).sum(), mirrored.sum(), (success & mirrored).sum()]
            ).tolist(),
            "env_log": _mean_per_name(distributed.all_gather_objects(_per_name(env_log, steps))),
        }

    def learn(self, num_iterations: int, checkpoint_dir: str | None = None) -> None:
        """Run ``num_iterations`` more iterations; checkpoint every ``save_interval`` and at the end."""
        for _ in range(num_iterations):
            start = time.perf_counter()
            try:
                rollout = self._rollout()
                collected = time.perf_counter()
                losses = {name: alg.update() for name, alg in self.algorithms.items()}
            except (NonFiniteError, ValueError):
                # The failed subtask's update was undone and earlier subtasks' stand; drop the
                # rollout everywhere so that a caller who handles the error can train on.
                self._discard_rollout()
                raise
            learned = time.perf_counter()
            self.iteration += 1
            self.curriculum.on_iteration_end(self.iteration, self.env)
            metrics = self._metrics(rollout, losses, collected - start, learned - start)
            # Rank 0's worlds alone: the others wait for it at the next rollout's first collective.
            if self.cfg.eval_interval and self.iteration % self.cfg.eval_interval == 0 and self.rank == 0:
                result = self.evaluate(self.cfg.eval_steps)
                self._desynchronize_episodes()
                metrics.update(result.metrics())
            self._publish(metrics)
            if checkpoint_dir is not None and self._save_due():
                self.save(os.path.join(checkpoint_dir, f"model_{self.iteration}.pt"))
        if checkpoint_dir is not None and not self._save_due():
            self.save(os.path.join(checkpoint_dir, f"model_{self.iteration}.pt"))

    def _save_due(self) -> bool:
        return bool(self.cfg.save_interval) and self.iteration % self.cfg.save_interval == 0

    def _metrics(
        self, rollout: dict[str, Any], losses: dict[str, dict[str, float]], collect_s: float, total_s: float
    ) -> dict[str, float]:
        steps = self.cfg.num_steps_per_env * self.num_worlds * self.world_size
        metrics: dict[str, float] = {
            "curriculum/stage": float(self.curriculum.stage),
            "episode/success_window": self.curriculum.success_rate,
            "perf/steps_per_s": steps / total_s,
            "perf/collect_steps_per_s": steps / collect_s,
            "perf/env_steps": float(self.iteration * steps),  # the x-axis of success curves (symdex.compare)
        }
        for name, mean in zip(self.algorithms, rollout["reward_mean"]):
            metrics[f"reward/{name}"] = mean
        metrics[TASK_REWARD] = rollout["task_reward_mean"]
        for name, loss in losses.items():
            for key, value in loss.items():
                tag = f"lr/{name}/{key.removesuffix('_lr')}" if key.endswith("_lr") else f"loss/{name}/{key}"
                metrics[tag] = value
        done_orig, success_orig, done_mirr, success_mirr = rollout["counts"]
        metrics["episode/count"] = float(done_orig + done_mirr)
        metrics["episode/success"] = _ratio(success_orig + success_mirr, done_orig + done_mirr)
        metrics["episode/success_original"] = _ratio(success_orig, done_orig)
        metrics["episode/success_mirrored"] = _ratio(success_mirr, done_mirr)
        # The env logs its curriculum stage too, which the runner has just logged as its own.
        metrics.update({f"env/{key}": value for key, value in rollout["env_log"].items() if key not in metrics})
        return metrics

    def _publish(self, metrics: dict[str, float]) -> None:
        """Log writers write on rank 0 only; callbacks run on every rank (all must agree on a stop)."""
        for writer in self.log_writers if self.rank == 0 else ():
            for tag, value in metrics.items():
                if not math.isnan(value):  # NaN marks "no episodes to measure this time": nothing to plot
                    writer.add_scalar(tag, value, self.iteration)
        for callback in self.callbacks:
            callback(self.iteration, metrics)

    # ------------------------------------------------------------------ evaluation

    def evaluate(self, num_steps: int) -> EvalResult:
        """Deterministic actions on all worlds from fresh resets; success of each world's first episode.

        Training continues from the state evaluation leaves the worlds in (each world's episodes
        remain valid; no rollout is in flight between iterations). Of this rank's worlds only: no
        collective, so rank 0 may evaluate alone.
        """
        for alg in self.algorithms.values():
            alg.train_mode(False)
        n = self.num_worlds
        finished, success, mirrored = (torch.zeros(n, dtype=torch.bool, device=self.device) for _ in range(3))
        element = torch.zeros(n, dtype=torch.long, device=self.device)
        with torch.inference_mode():
            obs = self.env.reset()
            for _ in range(num_steps):
                actions = [alg.act_inference(obs[name]) for name, alg in self.algorithms.items()]
                obs, _, dones, extras = self._env_step(actions)
                dones = dones[:n]
                first = dones & ~finished
                success |= first & extras["success"][:n]
                mirrored |= first & (extras["element"][:n] != 0)
                element = torch.where(first, extras["element"][:n].long(), element)
                finished |= dones
            self._raise_recorded_errors(across_ranks=False)
        for alg in self.algorithms.values():
            alg.train_mode(True)
        self._obs = obs
        counts = torch.stack(
            [(finished & ~mirrored).sum(), (success & ~mirrored).sum(), mirrored.sum(), (success & mirrored).sum()]
        ).tolist()
        done_orig, success_orig, done_mirr, success_mirr = counts
        order = self.env.group.order
        by_element = torch.stack([torch.stack([(finished & (element == g)).sum(), (success & (element == g)).sum()])
                                  for g in range(order)]).tolist()
        return EvalResult(
            success_rate=_ratio(success_orig + success_mirr, done_orig + done_mirr),
            success_original=_ratio(success_orig, done_orig),
            success_mirrored=_ratio(success_mirr, done_mirr),
            num_original=done_orig,
            num_mirrored=done_mirr,
            num_unfinished=n - done_orig - done_mirr,
            success_by_element=tuple(_ratio(won, done) for done, won in by_element),
            num_by_element=tuple(done for done, _ in by_element),
        )

    # ------------------------------------------------------------------ checkpoints

    def _signature(self) -> dict[str, Any]:
        return {
            "num_envs": self.env.num_envs,
            "subtasks": [[s.name, s.obs_dim, s.critic_obs_dim, s.action_dim] for s in self.env.subtasks],
        }

    def save(self, path: str) -> None:
        """Write a checkpoint (see ``write_checksummed``). Under torch.distributed every rank calls
        this: rank 0 writes it, with every rank's env and RNG states, and all return once it is written."""
        own = {"env": self.env.state_dict() if isinstance(self.env, StatefulEnv) else None, "rng": _rng_state()}
        ranks = distributed.gather_objects(own)
        if ranks is not None:
            self._write(path, own, ranks[1:])
        distributed.barrier()

    def _write(self, path: str, own: dict[str, Any], others: list[dict[str, Any]]) -> None:
        payload = {
            "format_version": _FORMAT_VERSION,
            "signature": self._signature(),
            "config": dataclasses.asdict(self.cfg),
            "iteration": self.iteration,
            "algorithms": {name: alg.state_dict() for name, alg in self.algorithms.items()},
            "curriculum": self.curriculum.state_dict(),
            "env": own["env"],
            "env_config": dataclasses.asdict(self.env.config) if isinstance(self.env, ConfiguredEnv) else None,
            "rng": own["rng"],
            "world_size": self.world_size,
            "other_ranks": others,  # ranks 1, 2, ...: {"env", "rng"} as above for rank 0
            "metadata": self.metadata,
        }
        write_checksummed(path, payload)

    def load(self, path: str, allow_config_change: bool = False) -> None:
        """Restore a checkpoint written by ``save``; raise ``CheckpointError`` if it is corrupt or does not fit.

        The runner config, and a ``ConfiguredEnv``'s config, must equal the saved ones unless
        ``allow_config_change`` (then this run's configs apply, but optimiser learning rates still come
        from the checkpoint). Exempt: the runner's seed and the env's ``resumable_settings``. A
        checkpoint of R ranks loads into R ranks only, each taking its own env and RNG state. After a
        failed load the runner is in an undefined state: build a fresh one.
        """
        state = read_checkpoint(path)
        if state.get("format_version") != _FORMAT_VERSION:
            version = state.get("format_version")
            raise CheckpointError(f"{path}: format version {version!r}, expected {_FORMAT_VERSION}")
        try:
            saved_ranks = int(state.get("world_size", 1))
            if saved_ranks != self.world_size:
                how = "one process" if saved_ranks == 1 else f"torchrun --nproc-per-node {saved_ranks} (--distributed)"
                raise CheckpointError(f"{path} was saved by {saved_ranks} process{'es' if saved_ranks > 1 else ''}, "
                                      f"this run has {self.world_size}: each process resumes its own worlds and RNG "
                                      f"streams, so resume it with {how}")
            own = state if self.rank == 0 else state["other_ranks"][self.rank - 1]
            if state["signature"] != self._signature():
                raise CheckpointError(f"{path}: saved for {state['signature']}, this runner has {self._signature()}")
            # The seed only starts a run: a checkpoint restores every RNG state it fed.
            _check_config(path, "config", state["config"], self.cfg, frozenset({"seed"}), allow_config_change)
            if isinstance(self.env, ConfiguredEnv):
                if state.get("env_config") is None:
                    warnings.warn(f"{path} was saved without its env config: the env's settings are not compared",
                                  stacklevel=2)
                else:
                    _check_config(path, "env config", state["env_config"], self.env.config,
                                  self.env.resumable_settings, allow_config_change)
            for name, alg in self.algorithms.items():
                saved = state["algorithms"][name]
                parts = ("actor", "critic") if alg.trains_critic else ("actor",)
                differences = [f"{part}: {d}" for part in parts
                               if (d := network_mismatch(saved[part], getattr(alg, part)))]
                if differences:
                    raise CheckpointError(f"{path}: subtask {name!r} does not load: the saved networks differ from "
                                          f"this run's ({'; '.join(differences)}); trained with another --algo or "
                                          "model settings?")
                try:
                    alg.load_state_dict(saved)
                except (KeyError, RuntimeError, ValueError) as err:
                    raise CheckpointError(f"{path}: subtask {name!r} does not load: {err}") from err
            self.curriculum.load_state_dict(state["curriculum"])
            if own["env"] is not None and isinstance(self.env, StatefulEnv):
                self.env.load_state_dict(own["env"])
                env_stage, stage = self.env.curriculum_stage, self.curriculum.stage
                if env_stage != stage:
                    raise CheckpointError(f"{path}: environment stage {env_stage} != curriculum stage {stage}")
            else:
                self.env.set_curriculum_stage(self.curriculum.stage)
                self.env.reset()
                self._desynchronize_episodes()
            self.iteration = int(state["iteration"])
            self.metadata = dict(state.get("metadata") or {})
            _set_rng_state(own["rng"])
        except (KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"{path}: incomplete or inconsistent checkpoint: {err!r}") from err
        self._obs = self.env.get_observations()


def network_mismatch(saved: Mapping[str, Any], module: torch.nn.Module) -> str | None:
    """How a saved state dict differs from ``module``'s, in one line (None: the keys and shapes fit);
    torch's own error lists every tensor, dozens of lines for a network of another size."""
    own = module.state_dict()
    missing = [key for key in own if key not in saved]
    unexpected = [key for key in saved if key not in own]
    reshaped = [key for key in own if key in saved and isinstance(saved[key], torch.Tensor)
                and saved[key].shape != own[key].shape]
    parts = []
    if reshaped:
        key = reshaped[0]
        parts.append(f"{len(reshaped)} tensors of other shapes (e.g. {key} saved {list(saved[key].shape)}, "
                     f"here {list(own[key].shape)})")
    if missing:
        parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
    return " and ".join(parts) or None


def _per_name(sums: Mapping[tuple[str, ...], torch.Tensor], steps: int) -> dict[str, float]:
    means: dict[str, float] = {}
    for names, total in sums.items():
        for name, value in zip(names, total.tolist()):
            means[name] = means.get(name, 0.0) + value / steps
    return means


def _mean_per_name(logs: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Each name's mean over the logs that hold it (one a rank, in rank order)."""
    if len(logs) == 1:
        return dict(logs[0])
    names = {name: None for log in logs for name in log}
    return {name: sum(log[name] for log in logs if name in log) / sum(name in log for log in logs) for name in names}


def _ratio(numerator: int, denominator: int) -> float:
    return numerator / denominator if denominator else float("nan")


def _check_config(path: str, what: str, saved: dict[str, Any], config: Any, skip: frozenset[str],
                  allow_change: bool) -> None:
    """Warn of settings added since ``saved``; refuse (or, allowed, warn of) other differences."""
    added = _added_settings(saved, config)
    if added:
        warnings.warn(f"{path} was saved before the {what} settings {added} existed; they take this run's "
                      "values", stacklevel=3)
    differences = _differences(saved, dataclasses.asdict(config), skip=skip | frozenset(added))
    if differences and not allow_change:
        raise CheckpointError(f"{path}: {what} differs in {differences} (allow_config_change=True accepts)")
    if differences:
        warnings.warn(f"{path}: resuming with this run's {what} {differences}", stacklevel=3)


def _added_settings(saved: dict[str, Any], config: Any, prefix: str = "") -> list[str]:
    """Fields of the ``config`` dataclass (nested ones included) that a saved config lacks: settings
    added to the code since it was saved. Mapping-valued fields hold data, not settings: their keys
    are compared as values."""
    added = []
    for field_ in dataclasses.fields(config):
        name, value = f"{prefix}{field_.name}", getattr(config, field_.name)
        if field_.name not in saved:
            added.append(name)
        elif dataclasses.is_dataclass(value) and isinstance(saved[field_.name], dict):
            added += _added_settings(saved[field_.name], value, f"{name}.")
    return added


def _differences(saved: Any, current: Any, prefix: str = "", skip: frozenset[str] = frozenset()) -> list[str]:
    """Settings that differ, as "path: saved ..., now ..."; paths in ``skip`` are not compared."""
    if prefix[:-1] in skip:
        return []
    if isinstance(saved, dict) and isinstance(current, dict):
        keys = sorted(set(saved) | set(current))
        return [d for key in keys for d in _differences(saved.get(key), current.get(key), f"{prefix}{key}.", skip)]
    return [] if saved == current else [f"{prefix[:-1]}: saved {saved!r}, now {current!r}"]


def write_checksummed(path: str, payload: dict[str, Any]) -> None:
    """Write ``payload`` (torch-saved) behind a header with its sha256, atomically: a temporary
    file in the same folder, then ``os.replace``, so a crash never leaves a half-written file."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(_MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n" + data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def read_checkpoint(path: str) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as err:
        raise CheckpointError(f"cannot read checkpoint {path}: {err}") from err
    header_end = len(_MAGIC) + 65  # sha256 hex digest and newline
    if not raw.startswith(_MAGIC) or len(raw) < header_end:
        raise CheckpointError(f"{path} is not a SYMDEX checkpoint (bad header)")
    digest, data = raw[len(_MAGIC) : header_end - 1], raw[header_end:]
    if hashlib.sha256(data).hexdigest().encode() != digest:
        raise CheckpointError(f"{path} is corrupt: checksum mismatch (truncated or modified file)")
    try:
        # CPU first: RNG states must stay CPU tensors; model/optimiser loads move tensors to their devices.
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as err:  # the checksum matched, so this is a foreign or version-incompatible payload
        raise CheckpointError(f"{path}: payload does not unpickle: {err}") from err
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: payload is a {type(state).__name__}, not a checkpoint dict")
    return state


def _rng_state() -> dict[str, Any]:
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached],
        "python": random.getstate(),
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    # A checkpoint moved between CPU-only and CUDA machines cannot resume bitwise anyway; keep going.
    if state["cuda"] is not None and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    random.setstate(state["python"])
