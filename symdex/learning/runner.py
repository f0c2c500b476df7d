"""The runner: one loop over the env for every algorithm, each stream trained by its learner.

An env (``symdex.learning.vec_env``), directly or through an adapter (``symdex.learning.adapters``),
presents streams: SYMDEX's are the task's subtasks (the paper's Algorithm 1, one actor-critic per
subtask), the baselines' other cuts of the same worlds, a distilled student's the global view.
Each rollout step, stream ``k``'s learner (``symdex.learning.learner``) acts on its observation
in every world and its action is written into the slice of the arm that holds ``k`` there
(``env.subtask_agent``); the learner is then given that stream's reward ``rewards[:, k]``, so
whichever arm did the subtask, its own critic, GAE, value normaliser and optimisers see it. Dones
are shared. The runner owns what every algorithm shares: the env step and its checks (non-finite
values, two subtasks on one arm), the curriculum, evaluation from fresh resets (success per group
element), logging, and checkpoints; a learner owns its networks and its update. The registry
``symdex.algorithms.ALGOS`` pairs adapters with networks and learners.

rsl_rl's ``OnPolicyRunner`` and ``Logger`` are not used: they drive one PPO over one reward, and
their logger is tied to rsl_rl's config dict. Reused: ``LogWriter`` (the writer interface, so
rsl_rl's W&B/Neptune writers or a dashboard plug in) and the rollout-under-inference-mode pattern.

Exact resume: a checkpoint holds the learners' states (models, optimisers, value normalisers,
...), curriculum, iteration, config and the torch/numpy/python (and CUDA) RNG states, plus the
environment's own state (incl. its RNG) when the environment is a ``StatefulEnv``. With that, N
iterations equal k iterations, save, load into a fresh runner and environment, and N - k more. An
environment without state is reset on load (the resumed run is then statistically, not bitwise,
the same). Episode statistics kept only for logging restart after a load. A load refuses a
changed runner config, and a changed env config when the environment is a ``ConfiguredEnv``,
unless told to accept them; seeds may differ, as the checkpoint restores the RNG states they fed.

Under torch.distributed (a process group of R ranks, e.g. from torchrun) each rank runs this runner
on its own environment, which the caller seeds apart (``distributed.rank_seed``; the runner does so
for its own RNG): rollouts stay local, updates and the curriculum are shared as
``symdex.learning.distributed`` describes, log writers write and periodic evaluation runs on rank
0 only, and ``save`` (called by all ranks) writes one checkpoint with every rank's environment and
RNG state, which ``load`` gives back to each rank; a checkpoint loads only into as many ranks.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from rsl_rl.utils.log_writer import LogWriter
from tensordict import TensorDict

from symdex.config import Checked, NonNegativeInt, PositiveInt
from symdex.kernels.randomization import MAX_STAGE
from symdex.learning import distributed
from symdex.learning.checkpoint import (
    CheckpointError, ResumeNote, check_config, read_checkpoint, rng_state, set_rng_state, write_checksummed,
)
from symdex.learning.curriculum import CurriculumConfig, CurriculumManager
from symdex.learning.distributed import NO_WORLD
from symdex.learning.learner import Acting, Episodes, Iteration, Learner
from symdex.learning.ppo import FiniteGuard, NonFiniteError, PPOConfig, RolloutCaptureError
from symdex.learning.vec_env import ConfiguredEnv, StatefulEnv, SymmetricVecEnv

MetricsCallback = Callable[[int, Mapping[str, float]], None]
"""Called after every iteration with (iteration, metrics); e.g. a live dashboard."""

_FORMAT_VERSION = 1
# Settings the runner config no longer has, with the value the code now fixes them at: the last
# curriculum stage is the env's randomisation's, no longer a setting of its own.
_RETIRED_SETTINGS = {"curriculum.max_stage": MAX_STAGE}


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
class RunnerConfig(Checked):
    """Runner hyper-parameters; defaults are the paper's (horizon 64, curriculum) and the release's
    evaluation schedule (every 20 policy updates, 100 deterministic steps). The PPO learners'
    settings live here too (``num_steps_per_env``, ``ppo``, ``subtask_ppo``: a config's
    ``[runner]`` table, as the paper's algorithm is the runner's default)."""

    num_steps_per_env: PositiveInt = 64
    ppo: PPOConfig = PPOConfig()
    subtask_ppo: Mapping[str, PPOConfig] = field(default_factory=dict)  # per-subtask overrides
    curriculum: CurriculumConfig = CurriculumConfig()
    eval_interval: NonNegativeInt = 20  # policy updates; 0: never during learn()
    eval_steps: PositiveInt = 100
    save_interval: NonNegativeInt = 100  # 0: only at the end of learn()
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


LearnerFactory = Callable[[SymmetricVecEnv, TensorDict, RunnerConfig], dict[str, Learner]]
"""Every stream's learner, by stream name in ``env.subtasks`` order, from the env, its first
observations and the runner's config; the runner calls it once it has seeded the RNGs, so
initial weights follow the seed."""

# The task's reward per world and step, summed over its subtasks: comparable across algorithms,
# whose per-stream rewards (reward/<stream>) are not.
TASK_REWARD = "reward/all_subtasks"


@dataclass(frozen=True)
class EvalResult:
    """Success of each world's first episode, by the group element that episode started from.

    ``episodes`` and ``successes`` count the finished first episodes and their successes under the
    group's element names (``CyclicGroup.element_names``: C2's "original" and "mirrored", C4's
    "element_0" to "element_3"). Worlds whose first episode did not finish within the evaluated
    steps are left out (their start element is only reported when an episode ends) and counted in
    ``num_unfinished``. ``num_overflowed`` counts the worlds whose first episode had contacts or
    constraint rows dropped by the simulation (its capacities too small for the state): their
    outcomes are counted, but the physics behind them was wrong.
    """

    episodes: dict[str, int]
    successes: dict[str, int]
    num_unfinished: int
    num_overflowed: int = 0

    @property
    def success(self) -> dict[str, float]:
        """The success rate per element (NaN where no first episode started from it)."""
        return {name: _ratio(self.successes[name], count) for name, count in self.episodes.items()}

    @property
    def num_worlds(self) -> int:
        """The worlds evaluated: every finished first episode and every unfinished one."""
        return sum(self.episodes.values()) + self.num_unfinished

    @property
    def success_rate(self) -> float:
        """Over all finished first episodes."""
        return _ratio(sum(self.successes.values()), sum(self.episodes.values()))

    def describe(self) -> str:
        """One line: the rate, then each element's rate and count ("original 0.950 on 31 starts, ...")."""
        parts = [f"{name} {self.success[name]:.3f} on {count}" for name, count in self.episodes.items()]
        line = f"success {self.success_rate:.3f}: {parts[0]} starts" + "".join(f", {part}" for part in parts[1:])
        if self.num_overflowed:
            line += (f"; NOT TO BE TRUSTED: the simulation dropped contacts or constraint rows in {self.num_overflowed} "
                     f"of the {self.num_worlds} worlds' episodes (raise task_config.env.sim.solver.nconmax / njmax)")
        return line

    def metrics(self) -> dict[str, float]:
        """The ``eval/*`` scalars an evaluation logs, one per element (``eval/success_original``,
        ``eval/success_element_2``) beside the rate over all, which symdex.compare and symdex.grid
        read, and ``eval/overflowed_worlds``, the share of evaluated worlds whose episode lost contacts."""
        return {"eval/success": self.success_rate,
                **{f"eval/success_{name}": rate for name, rate in self.success.items()},
                "eval/overflowed_worlds": _ratio(self.num_overflowed, self.num_worlds)}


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


class Runner:
    """Trains ``env.subtasks`` with the learners ``learners`` builds; see the module docstring."""

    def __init__(
        self,
        env: SymmetricVecEnv,
        learners: LearnerFactory,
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
        seed_everything(distributed.rank_seed(cfg.seed, self.rank))
        torch.set_float32_matmul_precision(cfg.matmul_precision)
        obs = env.get_observations()
        self._check_obs_shapes(obs)
        self.algorithms: dict[str, Learner] = learners(env, obs, cfg)
        if list(self.algorithms) != [s.name for s in env.subtasks]:
            raise ValueError(f"learners for {list(self.algorithms)}, the env's streams are "
                             f"{[s.name for s in env.subtasks]}")
        self.curriculum = CurriculumManager(cfg.curriculum, env.curriculum_stage)
        self.iteration = 0
        self.policy_updates = 0  # iterations whose update trained the acting policy (evaluations count these)
        self.env_steps = 0  # of every world on every rank
        # The iteration learn() last logged a periodic evaluation at, in this process: a run's
        # closing evaluation (symdex.train) is not logged a second time there.
        self.evaluated_at: int | None = None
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
            alg.discard_rollout()
        self._obs = self.env.get_observations()

    def _next_iteration(self) -> Iteration:
        plans = {name: alg.next_iteration() for name, alg in self.algorithms.items()}
        if len(set(plans.values())) > 1:
            raise ValueError(f"the streams' learners plan different iterations: {plans}")
        return next(iter(plans.values()))

    def _rollout(self, steps: int | None = None) -> dict[str, Any]:
        """``steps`` env steps (default: those of the learners' next iteration) acted, processed and
        finished by every learner; their rewards, episodes and the env's logs."""
        steps = self._next_iteration().env_steps if steps is None else steps
        env, w = self.env, self.num_worlds
        # Per step and world: done, success, and the group element the episode that ended started from.
        record = torch.zeros(3, steps, w, dtype=torch.long, device=self.device)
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
                record[:, step] = torch.stack([dones[:w].long(), (extras["success"] & dones)[:w].long(),
                                               extras["element"][:w].long()])
                log = extras["log"]
                if log:
                    names = tuple(log)  # normally the same every step; summed per name set otherwise
                    values = torch.stack([torch.as_tensor(v, dtype=torch.float32, device=self.device)
                                          for v in log.values()])
                    env_log[names] = values if names not in env_log else env_log[names] + values
            self._raise_recorded_errors()
            # Over the ranks (their worlds end to end): the curriculum and the logs count the whole run's episodes.
            done, success, element = distributed.gather_worlds(record, dim=2)
            done, success = done.bool(), success.bool()
            ended = torch.stack([torch.stack([(done & (element == g)).sum(), (success & (element == g)).sum()])
                                 for g in env.group.elements]).tolist()
            episodes = Episodes(tuple(count for count, _ in ended), tuple(won for _, won in ended))
            for name, alg in self.algorithms.items():
                alg.finish_rollout(obs[name], episodes)
            totals = distributed.all_reduce_(torch.cat([reward_sum, task_reward_sum.reshape(1)]))
        self._obs = obs
        # Time-major boolean indexing keeps the order in which the episodes finished.
        self.curriculum.record(success[done])
        ranks = self.world_size
        return {
            "reward_mean": (totals[:-1] / (steps * env.num_envs * ranks)).tolist(),
            "task_reward_mean": float(totals[-1] / (steps * w * ranks)),
            "episodes": episodes,
            "env_log": _mean_per_name(distributed.all_gather_objects(_per_name(env_log, steps))),
        }

    def learn(self, num_iterations: int, checkpoint_dir: str | None = None) -> None:
        """Run ``num_iterations`` more iterations; checkpoint every ``save_interval`` and at the end."""
        for _ in range(num_iterations):
            start = time.perf_counter()
            iteration = self._next_iteration()
            try:
                rollout = self._rollout(iteration.env_steps) if iteration.env_steps else None
                collected = time.perf_counter()
                losses = {name: alg.update() for name, alg in self.algorithms.items()}
            except (NonFiniteError, ValueError, RolloutCaptureError):
                # The failed stream's update was undone and earlier streams' stand (a capture fails
                # before its rollout's first env step); drop the rollout everywhere so that a caller
                # who handles the error can train on.
                self._discard_rollout()
                raise
            learned = time.perf_counter()
            self.iteration += 1
            self.env_steps += iteration.env_steps * self.num_worlds * self.world_size
            self.policy_updates += int(iteration.trains_policy)
            self.curriculum.on_iteration_end(self.iteration, self.env)
            metrics = self._metrics(rollout, losses, iteration.env_steps, collected - start, learned - start)
            # Rank 0's worlds alone: the others wait for it at the next rollout's first collective.
            if iteration.trains_policy and self._evaluation_due() and self.rank == 0:
                result = self.evaluate(self.cfg.eval_steps)
                self._desynchronize_episodes()
                metrics.update(result.metrics())
                self.evaluated_at = self.iteration
            self._publish(metrics)
            if checkpoint_dir is not None and self._save_due():
                self.save(os.path.join(checkpoint_dir, f"model_{self.iteration}.pt"))
        if checkpoint_dir is not None and not self._save_due():
            self.save(os.path.join(checkpoint_dir, f"model_{self.iteration}.pt"))

    def _evaluation_due(self) -> bool:
        return bool(self.cfg.eval_interval) and self.policy_updates % self.cfg.eval_interval == 0

    def _save_due(self) -> bool:
        return bool(self.cfg.save_interval) and self.iteration % self.cfg.save_interval == 0

    def _metrics(self, rollout: dict[str, Any] | None, losses: dict[str, dict[str, float]], steps: int,
                 collect_s: float, total_s: float) -> dict[str, float]:
        metrics: dict[str, float] = {
            "curriculum/stage": float(self.curriculum.stage),
            "episode/success_window": self.curriculum.success_rate,
        }
        if steps:
            env_steps = steps * self.num_worlds * self.world_size
            metrics["perf/steps_per_s"] = env_steps / total_s
            metrics["perf/collect_steps_per_s"] = env_steps / collect_s
        metrics["perf/env_steps"] = float(self.env_steps)  # the x-axis of success curves (symdex.compare)
        if rollout is not None:
            for name, mean in zip(self.algorithms, rollout["reward_mean"]):
                metrics[f"reward/{name}"] = mean
            metrics[TASK_REWARD] = rollout["task_reward_mean"]
        for name, loss in losses.items():
            for key, value in loss.items():
                if "/" in key:
                    tag = key
                elif key.endswith("_lr"):
                    tag = f"lr/{name}/{key.removesuffix('_lr')}"
                else:
                    tag = f"loss/{name}/{key}"
                metrics[tag] = value
        if rollout is not None:
            episodes: Episodes = rollout["episodes"]
            metrics["episode/count"] = float(sum(episodes.ended))
            metrics["episode/success"] = _ratio(sum(episodes.succeeded), sum(episodes.ended))
            for name, ended, won in zip(self.env.group.element_names, episodes.ended, episodes.succeeded):
                metrics[f"episode/success_{name}"] = _ratio(won, ended)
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

    def evaluate(self, num_steps: int, acting: Mapping[str, Acting] | None = None) -> EvalResult:
        """Deterministic actions on all worlds from fresh resets; success of each world's first episode.

        ``acting``: another policy per stream than the learners' own (a distillation's teacher).
        Training continues from the state evaluation leaves the worlds in (each world's episodes
        remain valid; no rollout is in flight between iterations). Of this rank's worlds only: no
        collective, so rank 0 may evaluate alone.
        """
        acting = self.algorithms if acting is None else acting
        for alg in self.algorithms.values():
            alg.train_mode(False)
        n = self.num_worlds
        finished, success, overflowed = (torch.zeros(n, dtype=torch.bool, device=self.device) for _ in range(3))
        element = torch.zeros(n, dtype=torch.long, device=self.device)
        with torch.inference_mode():
            obs = self.env.reset()
            started = torch.ones(self.env.num_envs, dtype=torch.bool, device=self.device)
            for policy in acting.values():
                policy.reset(started)
            for _ in range(num_steps):
                actions = [acting[name].act_inference(obs[name]) for name in self.algorithms]
                obs, _, dones, extras = self._env_step(actions)
                for policy in acting.values():
                    policy.reset(dones)
                ended = dones[:n]
                if "capacity_overflow" in extras:
                    overflowed |= extras["capacity_overflow"][:n] & ~finished
                first = ended & ~finished
                success |= first & extras["success"][:n]
                element = torch.where(first, extras["element"][:n].long(), element)
                finished |= ended
            self._raise_recorded_errors(across_ranks=False)
        for alg in self.algorithms.values():
            alg.train_mode(True)
        self._obs = obs
        counts = torch.stack([torch.stack([(finished & (element == g)).sum(), (success & (element == g)).sum()])
                              for g in self.env.group.elements]).tolist()
        names = self.env.group.element_names
        return EvalResult(episodes={name: count for name, (count, _) in zip(names, counts)},
                          successes={name: won for name, (_, won) in zip(names, counts)},
                          num_unfinished=n - sum(count for count, _ in counts),
                          num_overflowed=int(overflowed.sum()))

    # ------------------------------------------------------------------ checkpoints

    def _signature(self) -> dict[str, Any]:
        return {
            "num_envs": self.env.num_envs,
            "subtasks": [[s.name, s.obs_dim, s.critic_obs_dim, s.action_dim] for s in self.env.subtasks],
        }

    def save(self, path: str) -> None:
        """Write a checkpoint (see ``write_checksummed``). Under torch.distributed every rank calls
        this: rank 0 writes it, with every rank's env and RNG states, and all return once it is written."""
        own = {"env": self.env.state_dict() if isinstance(self.env, StatefulEnv) else None, "rng": rng_state()}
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
            "policy_updates": self.policy_updates,
            "env_steps": self.env_steps,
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
            check_config(path, "config", state["config"], self.cfg, frozenset({"seed"}), allow_config_change,
                         _RETIRED_SETTINGS)
            if isinstance(self.env, ConfiguredEnv):
                if state.get("env_config") is None:
                    warnings.warn(f"{path} was saved without its env config: the env's settings are not compared",
                                  ResumeNote, stacklevel=2)
                else:
                    check_config(path, "env config", state["env_config"], self.env.config,
                                 self.env.resumable_settings, allow_config_change)
            for name, alg in self.algorithms.items():
                try:
                    alg.load_state_dict(state["algorithms"][name])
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
            # A checkpoint from before other learners than PPO's: every iteration updated the policy,
            # and collected num_steps_per_env steps of every world.
            self.policy_updates = int(state.get("policy_updates", self.iteration))
            self.env_steps = int(state.get("env_steps", self.iteration * self.cfg.num_steps_per_env
                                           * self.num_worlds * self.world_size))
            self.metadata = dict(state.get("metadata") or {})
            set_rng_state(own["rng"])
        except (KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"{path}: incomplete or inconsistent checkpoint: {err!r}") from err
        self._obs = self.env.get_observations()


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
