"""PPO for one subtask: its own actor, critic, optimisers, value normaliser and rollout storage.

SYMDEX trains one actor-critic (``symdex.learning.models``) per subtask: ``ppo_learners`` gives
the runner (``runner.py``) one ``SubtaskPPO`` per stream, each a ``symdex.learning.learner.Learner``.
rsl_rl's ``PPO`` cannot be used as is: it builds one optimiser over actor and critic with one
learning rate, has no value normalisation, normalises advantages over the whole batch by default,
bootstraps timeouts only with V(s_t), and its models take TensorDicts (ours take tensors, so plain
``nn.Module``s such as ``symdex.learning.equivariant``'s networks plug in). Reused from rsl_rl:
``RolloutStorage`` (via ``SubtaskRolloutStorage``), ``EmpiricalNormalization`` (running mean/std
of returns) and ``resolve_optimizer``.

Value normalisation is the simple (rl_games-style) kind, not PopArt: the critic predicts returns in
normalised units; before each update the running mean/std is updated with the new returns, and the
value loss (clipped like the ratio) compares critic outputs to returns and old values normalised
with those new statistics. PopArt would also rescale the critic's last layer, which a generic
(possibly equivariant) critic does not expose.

Non-finite values are never skipped: a NaN/Inf observation, reward or per-sample loss term raises
``NonFiniteError`` naming the subtask, the term and the first offending world, because a silent
skip would corrupt the optimiser's moments and the value statistics for the rest of the run. The
checks are recorded on the device (``FiniteGuard``) and raised once per rollout, evaluation and
update; an update that met one is undone (networks, optimisers and value statistics restored).

Under torch.distributed an update averages every minibatch step's gradients over the ranks and
normalises advantages and statistics over all their samples (``symdex.learning.distributed``);
its step then runs without a CUDA graph.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import torch
from rsl_rl.modules import EmpiricalNormalization
from rsl_rl.utils import resolve_optimizer
from tensordict import TensorDict
from torch import nn
from torch.distributed import ReduceOp
from torch.distributions import Normal, kl_divergence

from symdex.config import Checked, NonNegativeFloat, PositiveFloat, PositiveInt, Probability
from symdex.groups import SignedPerm
from symdex.learning import distributed
from symdex.learning.checkpoint import network_mismatch
from symdex.learning.distributed import NO_WORLD
from symdex.learning.equivariant import EquivariantLinear
from symdex.learning.learner import Episodes, Iteration
from symdex.learning.models import ActorCritic, ModelFactory
from symdex.learning.storage import SubtaskRolloutStorage
from symdex.learning.vec_env import SubtaskSpec, SymmetricVecEnv


class RolloutCaptureError(RuntimeError):
    """A rollout step's work (``PPOConfig.cuda_graph_act``) could not be recorded as a CUDA graph."""


class NonFiniteError(FloatingPointError):
    """A NaN or Inf reached training; names the subtask, the term and the first world holding it."""

    def __init__(self, subtask: str, term: str, world: int) -> None:
        super().__init__(f"non-finite {term} for subtask {subtask!r}, first in world {world}")
        self.subtask = subtask
        self.term = term
        self.world = world


_SOFT_ACTION_BOUND = 1.1  # bounds loss: means beyond this are pulled back (actions are clipped at 1)
_REPLAY_STEPS = 4  # stored rollout steps on which each update re-checks the action means
# Far above the float noise of recomputing the means, far below what a one-step observation shift
# gives, by torch's float32 matrix-product precision: with TF32 ("high") box-lift's recomputed means
# differed by 1.01e-3 at 4096 worlds (H200, a batch of 512 samples against the rollout's 4096).
_REPLAY_TOLERANCE = {"highest": 1e-3, "high": 1e-2, "medium": 5e-2}


@dataclass
class _GuardSite:
    """What one kind of ``record`` call (subtask, term names, shapes) keeps between calls."""

    segments: torch.Tensor  # (sum of widths, terms): column c belongs to term t
    rows: torch.Tensor  # (rows,): default world of each row
    lowest_bad_world: torch.Tensor  # (terms,)


class FiniteGuard:
    """Device-side NaN/Inf bookkeeping. ``record`` costs no host sync and a dozen launches however
    many terms it gets (and is CUDA-graph safe once its kind of call has been seen);
    ``raise_if_any`` syncs once and raises ``NonFiniteError`` for the first ``record`` call that saw
    a non-finite value: its first bad term and the lowest world holding it. Later calls are ignored,
    since a NaN that reached the networks spreads everywhere."""

    def __init__(self) -> None:
        self._sites: dict[tuple[str, tuple[str, ...], tuple[int, ...]], _GuardSite] = {}
        self._seen: torch.Tensor | None = None

    def record(self, subtask: str, terms: Mapping[str, torch.Tensor], worlds: torch.Tensor | None = None) -> None:
        """Row i of every term belongs to world ``worlds[i]`` (default: world i)."""
        columns = [values.reshape(values.shape[0], -1) for values in terms.values()]
        site = self._site(subtask, tuple(terms), columns)
        # Non-finite entries per (row, term) in one matmul, instead of a reduction per term.
        bad = (~torch.isfinite(torch.cat(columns, dim=1))).float() @ site.segments
        world = site.rows if worlds is None else worlds
        lowest = torch.where(bad > 0, world.unsqueeze(1), NO_WORLD).amin(dim=0)
        found = (lowest != NO_WORLD).any()
        first = found & ~self._seen
        site.lowest_bad_world.copy_(torch.where(first, lowest, site.lowest_bad_world))
        self._seen.logical_or_(found)

    def _site(self, subtask: str, names: tuple[str, ...], columns: list[torch.Tensor]) -> _GuardSite:
        shape = (columns[0].shape[0], *(c.shape[1] for c in columns))
        site = self._sites.get((subtask, names, shape))
        if site is None:
            device = columns[0].device
            owner = torch.repeat_interleave(torch.arange(len(names)), torch.tensor(shape[1:]))
            site = _GuardSite(torch.nn.functional.one_hot(owner, len(names)).float().to(device),
                              torch.arange(shape[0], device=device),
                              torch.full((len(names),), NO_WORLD, dtype=torch.long, device=device))
            self._sites[(subtask, names, shape)] = site
        if self._seen is None:
            self._seen = torch.zeros((), dtype=torch.bool, device=columns[0].device)
        return site

    def raise_if_any(self, rows_per_rank: int | None = None) -> None:
        """Raise for what was recorded, and forget it. With ``rows_per_rank`` (the rows of a record
        call on each rank), for what any rank recorded, naming the world across the ranks."""
        if not self._sites:
            return
        keys = [(subtask, term) for (subtask, names, _) in self._sites for term in names]
        worlds = torch.cat([site.lowest_bad_world for site in self._sites.values()])
        if rows_per_rank is not None:
            worlds = distributed.lowest_world(worlds, rows_per_rank)
        worlds = worlds.tolist()
        self.reset()
        for (subtask, term), world in zip(keys, worlds):
            if world != NO_WORLD:
                raise NonFiniteError(subtask, term, world)

    def reset(self) -> None:
        for site in self._sites.values():
            site.lowest_bad_world.fill_(NO_WORLD)
        if self._seen is not None:
            self._seen.fill_(False)


@dataclass(frozen=True)
class PPOConfig(Checked):
    """PPO hyper-parameters of one subtask; defaults are the paper's (Appendix, Tab. hyperparameters)."""

    actor_lr: PositiveFloat = 3e-4
    critic_lr: PositiveFloat = 5e-4
    optimizer: Literal["adam", "adamw"] = "adam"
    num_learning_epochs: PositiveInt = 8
    num_mini_batches: PositiveInt = 8
    clip_param: PositiveFloat = 0.15
    value_clip_param: PositiveFloat = 0.15
    gamma: Probability = 0.99
    lam: Probability = 0.95
    entropy_coef: NonNegativeFloat = 0.01
    # rl_games' bounds loss: coef * sum((|mean| - 1.1)_+^2) keeps Gaussian means near the [-1, 1]
    # action clip, where a mean far outside gets no gradient from the environment. 0 (off) is the
    # paper's PPO; rl_games' dexterous-hand configs use 1e-4.
    bounds_loss_coef: NonNegativeFloat = 0.0
    # Applied to actor and critic separately. There is no value-loss coefficient: with separate
    # optimisers it would only rescale the critic's gradient ahead of this clip.
    max_grad_norm: PositiveFloat = 0.5
    normalize_value: bool = True
    # "adaptive" follows rsl_rl's KL rule (lr /1.5 above 2*desired_kl, *1.5 below desired_kl/2),
    # applied to the actor's learning rate only: the KL measures the policy's step, not the critic's.
    # Under a CUDA graph the rule runs on the device, on a tensor learning rate.
    schedule: Literal["fixed", "adaptive"] = "fixed"
    desired_kl: PositiveFloat = 0.01
    # SYMDEX-aug: every minibatch also trains on its group images (g.o, g.a) with the original
    # advantages, returns and old log-probabilities (exact for the equivariant optimum, where
    # pi(g.a | g.o) = pi(a | o)). For non-equivariant networks; equivariant ones need no augmentation.
    symmetry_augmentation: bool = False
    # Replay each minibatch step from a CUDA graph (CUDA devices only).
    cuda_graph: bool = True
    # Replay each rollout step's sampling and storing from CUDA graphs recorded at the rollout's first
    # step (CUDA devices only; elsewhere the same fixed buffers, filled eagerly): between env steps
    # the learners issue a couple of hundred small kernels, each paying its launch (BENCHMARKS.md,
    # calls 27-28: 2-3 ms a step beyond the env step). Off until measured on a GPU.
    cuda_graph_act: bool = False


class _RolloutGraph:
    """One kind of rollout-step work (``PPOConfig.cuda_graph_act``), recorded as a CUDA graph at a
    rollout's first step and replayed for its other steps, then dropped with the rollout: between two
    rollouts an update, a restore or a load makes new tensors of the layers' cached projections and
    of the value normaliser's statistics, while within one nothing the networks read changes. The
    first rollout runs eagerly (lazily made cuBLAS and RNG state exists before any recording).
    Elsewhere than on CUDA: eager.

    Before its first recording the work runs once on the recording's stream with torch's sync
    debugging set to raise: work that waits for the host (a custom network's ``.item()``) would
    invalidate the capture, and a capture that fails after drawing random numbers leaves torch's
    CUDA generator in capture mode for good, so such work is found there and left eager, with a
    warning. A capture that fails for another reason raises."""

    def __init__(self, subtask: str, what: str, capturable: bool, device: str,
                 undo_warm_up: Callable[[], None] | None = None) -> None:
        """``undo_warm_up``: what puts back the state the warm-up run advanced (the replay right
        after it then redoes that step)."""
        self.subtask, self.what, self.capturable, self.device = subtask, what, capturable, device
        self.undo_warm_up = undo_warm_up
        self.rollouts = 0  # first steps seen
        self.recorded = 0  # rollouts replayed from a graph
        self.graph: torch.cuda.CUDAGraph | None = None
        self._stream: torch.cuda.Stream | None = None

    def run(self, work: Callable[[], None], first_step: bool, modules: tuple[nn.Module, ...] = ()) -> None:
        if first_step:
            self.rollouts += 1
            self.drop()
            if self.capturable and self.rollouts > 1:
                self.graph = self._record(work, modules)
                self.recorded += self.graph is not None
        if self.graph is not None:
            self.graph.replay()
        else:
            work()

    def drop(self) -> None:
        """Forget the rollout's graph, whose tensors an update may free."""
        if self.graph is not None:
            self.graph.reset()
            self.graph = None

    def _record(self, work: Callable[[], None], modules: tuple[nn.Module, ...]) -> torch.cuda.CUDAGraph | None:
        for layer in _equivariant_layers(*modules):
            layer.refresh_projection()  # read by the graph, not recomputed in it every step
        if self._stream is None:
            self._stream = torch.cuda.Stream(device=self.device)
        current = torch.cuda.current_stream(self.device)
        self._stream.wait_stream(current)
        graph = torch.cuda.CUDAGraph()
        # Outside inference mode (the rollout's), where older torch could not start a capture that
        # draws random numbers; and not through torch.cuda.graph, whose context synchronises, collects
        # garbage and empties the allocator's cache, at every rollout here.
        try:
            with torch.cuda.stream(self._stream), torch.inference_mode(False), torch.no_grad():
                if self.rollouts == 2 and not self._warm_up(work):
                    return None
                try:
                    graph.capture_begin(capture_error_mode="thread_local")
                    try:
                        work()
                    finally:
                        graph.capture_end()
                except RuntimeError as error:
                    cause = error.__context__ or error
                    raise RolloutCaptureError(
                        f"subtask {self.subtask!r}: CUDA graph capture of the rollout's {self.what} failed ({cause}); "
                        "continue with --set runner.ppo.cuda_graph_act=false --allow-config-change") from error
        finally:
            current.wait_stream(self._stream)  # whichever way it ends, later work follows the recording's stream
        return graph

    def _warm_up(self, work: Callable[[], None]) -> bool:
        """Run ``work`` once, eagerly, raising on any wait for the host; False (and eager from now on) if it waits."""
        previous = torch.cuda.get_sync_debug_mode()
        torch.cuda.set_sync_debug_mode("error")
        try:
            work()
        except RuntimeError as error:
            warnings.warn(f"subtask {self.subtask!r}: the rollout's {self.what} waits for the host, which a CUDA "
                          f"graph cannot record ({error}); running it eagerly", RuntimeWarning, stacklevel=6)
            self.capturable = False
            return False
        finally:
            torch.cuda.set_sync_debug_mode(previous)
        if self.undo_warm_up is not None:
            self.undo_warm_up()
        return True


class SubtaskPPO:
    """Collects one subtask's transitions during a rollout and runs its PPO update.

    On CUDA (``PPOConfig.cuda_graph``) one minibatch step (forward, backward, clipping, both Adam
    steps, the adaptive learning rate, loss sums and NaN bookkeeping) is captured in a CUDA graph after a few
    eager warm-up steps and replayed for every later minibatch: the update is otherwise bound by
    kernel launches, not by the GPU. Minibatches are gathered into fixed buffers the graph reads.
    """

    _WARMUP_STEPS = 3  # eager steps on a side stream before capture (lazy optimiser state, cuBLAS handles)

    def __init__(
        self, spec: SubtaskSpec, models: ActorCritic, cfg: PPOConfig, storage: SubtaskRolloutStorage, device: str,
        value_source: SubtaskPPO | None = None,
    ) -> None:
        """``value_source``: an earlier stream's PPO whose critic ``models.critic`` is. That stream trains the
        critic and its value normaliser, this one only reads them: one value function for several policies
        (SM-c's centralised critic), valid when the streams see the same critic observations and rewards."""
        self.name = spec.name
        self.cfg = cfg
        self.device = device
        self.actor = models.actor.to(device)
        self.critic = models.critic.to(device)
        if value_source is not None and value_source.critic is not self.critic:
            raise ValueError(f"subtask {spec.name!r}: value_source must hold the same critic module")
        self.trains_critic = value_source is None
        # What this PPO's update changes (with their observation keys), and its optimisers.
        self._trained = {"actor": (self.actor, "policy")}
        if self.trains_critic:
            self._trained["critic"] = (self.critic, "critic")
        self._world_size = distributed.world_size()
        # Not with several ranks: the step's all-reduce would be captured too, which this project
        # has not run on a multi-GPU machine; eager steps are slower, not wrong.
        self._graphed = cfg.cuda_graph and torch.device(device).type == "cuda" and self._world_size == 1
        # Fixed for the optimisers' lifetime, also if capture later fails and the step runs eagerly.
        self._capturable = self._graphed
        # A graph bakes in a float learning rate; the adaptive one then lives in a device tensor.
        self._lr_on_device = self._graphed and cfg.schedule == "adaptive"
        optimizer_class = resolve_optimizer(cfg.optimizer)
        # Not fused=True: the fused step updates parameters without bumping their version counter,
        # which EquivariantLinear's cached projected weights rely on (graph replays are followed by
        # an explicit cache reset instead).
        actor_lr = torch.tensor(cfg.actor_lr, device=device) if self._lr_on_device else cfg.actor_lr
        self.actor_optimizer = optimizer_class(self.actor.parameters(), lr=actor_lr, capturable=self._graphed)
        self.critic_optimizer = (optimizer_class(self.critic.parameters(), lr=cfg.critic_lr, capturable=self._graphed)
                                 if self.trains_critic else None)
        self._optimizers = {f"{label}_optimizer": opt for label, opt in (
            ("actor", self.actor_optimizer), ("critic", self.critic_optimizer)) if opt is not None}
        if value_source is not None:
            self.value_normalizer = value_source.value_normalizer
        else:
            self.value_normalizer = EmpiricalNormalization(1).to(device) if cfg.normalize_value else None
        self.storage = storage
        self._transition = SubtaskRolloutStorage.Transition()
        group = spec.obs_rep.group
        reps = (spec.obs_rep, spec.critic_obs_rep, spec.action_rep)
        self._images = [tuple(_index_and_sign(rep(g), device) for rep in reps)
                        for g in group.elements if g != 0] if cfg.symmetry_augmentation else []
        self._minibatch: dict[str, torch.Tensor] = {}  # fixed buffers a captured graph reads
        self._sums = torch.zeros(5, device=device)  # surrogate, value, entropy, kl, clip fraction
        self._kl = torch.zeros((), device=device)
        # A mean over an update's minibatches (64 in box-lift) hides one that jumps; the largest shows it.
        self._kl_max = torch.zeros((), device=device)
        self._guard = FiniteGuard()
        self._graph: torch.cuda.CUDAGraph | None = None
        self._warmup_left = self._WARMUP_STEPS
        # PPOConfig.cuda_graph_act: the buffers the rollout step's graphs read and write, the step
        # index they store at, and the graphs of the rollout under way.
        self._act_inputs: dict[str, torch.Tensor] = {}
        self._act_outputs: tuple[torch.Tensor, ...] = ()
        self._process_inputs: dict[str, torch.Tensor] = {}
        self._step_index = torch.zeros(1, dtype=torch.long, device=device)
        capturable = cfg.cuda_graph_act and torch.device(device).type == "cuda"
        # Sampling's warm-up writes what its first replay then overwrites; storing's also advances the index.
        self._act_graph = _RolloutGraph(self.name, "sampling", capturable, device)
        self._process_graph = _RolloutGraph(self.name, "storing", capturable, device,
                                            undo_warm_up=lambda: self._step_index.sub_(1))

    def _normalize(self, values: torch.Tensor) -> torch.Tensor:
        return values if self.value_normalizer is None else self.value_normalizer(values)

    def value(self, critic_obs: torch.Tensor) -> torch.Tensor:
        """V(critic_obs) in real (reward) units, (B, 1)."""
        out = self.critic(critic_obs)
        return out if self.value_normalizer is None else self.value_normalizer.inverse(out)

    def act(self, obs: TensorDict) -> torch.Tensor:
        """Sample actions for ``obs`` ({"policy", "critic"}) and record the pre-step half of a transition."""
        if self.cfg.cuda_graph_act:
            return self._act_from_fixed_buffers(obs)
        actions, values, log_prob, mean, std = self._sample(obs["policy"], obs["critic"])
        t = self._transition
        t.observations = obs
        t.actions = actions
        t.values = values
        t.actions_log_prob = log_prob
        t.distribution_params = (mean, std)
        return actions

    def _sample(self, policy_obs: torch.Tensor, critic_obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Actions, values, log-probabilities and the Gaussian's mean and std; device work only."""
        dist = self.actor.distribution(policy_obs)
        # Not dist.sample(): torch.normal checks on the host that every std is >= 0, a wait a CUDA
        # graph cannot record. This is its own arithmetic on the same draws, bit for bit.
        actions = torch.randn_like(dist.mean) * dist.stddev + dist.mean
        return actions, self.value(critic_obs), dist.log_prob(actions).sum(-1), dist.mean, dist.stddev

    def _act_from_fixed_buffers(self, obs: TensorDict) -> torch.Tensor:
        """``act`` through fixed buffers (``PPOConfig.cuda_graph_act``): the observation is copied in,
        and the sample, its value, log-probability and Gaussian are written to fixed outputs and
        into the storage at a step index held on the device. Returns the fixed actions, valid until
        the next call."""
        st = self.storage
        if not self._act_inputs:
            with torch.inference_mode(False):  # written in place in and out of inference mode
                self._act_inputs = {key: torch.empty_like(value) for key, value in obs.items()}
        for key, fixed in self._act_inputs.items():
            fixed.copy_(obs[key])
        first = st.step == 0
        if first:
            self._step_index.zero_()
        self._act_graph.run(lambda: self._store_sample(self._sample(self._act_inputs["policy"],
                                                                    self._act_inputs["critic"])),
                            first, (self.actor, self.critic))
        return self._act_outputs[0]

    def _store_sample(self, outputs: tuple[torch.Tensor, ...]) -> None:
        st, at = self.storage, self._step_index
        if not self._act_outputs:  # at the first rollout's first step, which runs eagerly
            with torch.inference_mode(False):
                self._act_outputs = tuple(torch.empty_like(x) for x in outputs)
                if st.distribution_params is None:
                    st.distribution_params = tuple(torch.zeros(st.num_transitions_per_env, *x.shape, device=x.device)
                                                   for x in outputs[3:])
        for fixed, x in zip(self._act_outputs, outputs):
            fixed.copy_(x)
        actions, values, log_prob, mean, std = self._act_outputs
        for key, fixed in self._act_inputs.items():
            st.observations[key].index_copy_(0, at, fixed.unsqueeze(0))
        st.actions.index_copy_(0, at, actions.unsqueeze(0))
        st.values.index_copy_(0, at, values.unsqueeze(0))
        st.actions_log_prob.index_copy_(0, at, log_prob.view(1, -1, 1))
        for stored, x in zip(st.distribution_params, (mean, std)):
            stored.index_copy_(0, at, x.unsqueeze(0))

    def _process_through_fixed_buffers(self, rewards: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor,
                                       final_obs: TensorDict | None) -> None:
        """``process_env_step`` through fixed buffers, the step index advanced on the device."""
        st = self.storage
        if st.step >= st.num_transitions_per_env:
            raise OverflowError("rollout storage full: the learner's update clears it")
        inputs = {"rewards": rewards, "dones": dones, "time_outs": time_outs}
        if final_obs is not None:
            inputs["final_critic"] = final_obs["critic"]
        if self._process_inputs.keys() != inputs.keys():  # made once (a task gives final observations or never)
            with torch.inference_mode(False):
                self._process_inputs = {key: torch.empty_like(value) for key, value in inputs.items()}
            self._process_graph.drop()  # it read the buffers before these
        for key, fixed in self._process_inputs.items():
            fixed.copy_(inputs[key])
        self._process_graph.run(self._store_step, st.step == 0, (self.critic,))
        st.step += 1

    def _store_step(self) -> None:
        st, at, x = self.storage, self._step_index, self._process_inputs
        rewards = self._bootstrapped(x["rewards"], x["time_outs"], self._act_outputs[1], x.get("final_critic"))
        st.rewards.index_copy_(0, at, rewards.view(1, -1, 1))
        st.dones.index_copy_(0, at, x["dones"].view(1, -1, 1).to(st.dones.dtype))
        at += 1

    def _bootstrapped(self, rewards: torch.Tensor, time_outs: torch.Tensor, values: torch.Tensor,
                      final_critic_obs: torch.Tensor | None) -> torch.Tensor:
        """Rewards with gamma * V(final observation) added where the episode timed out (V of the
        observation acted on where there is no final one)."""
        bootstrap = values if final_critic_obs is None else self.value(final_critic_obs)
        # where, not multiply: a timeout-free world's final observation may hold anything finite,
        # and a bogus large value times zero must not leak in.
        return torch.where(time_outs, rewards + self.cfg.gamma * bootstrap.squeeze(-1), rewards)

    def act_inference(self, obs: TensorDict) -> torch.Tensor:
        """Deterministic actions (the Gaussian means)."""
        return self.actor(obs["policy"])

    def reset(self, dones: torch.Tensor) -> None:
        """Nothing to forget: an action depends on the current observation alone."""

    def next_iteration(self) -> Iteration:
        return Iteration(self.storage.num_transitions_per_env, trains_policy=True)

    def process_env_step(
        self, rewards: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor, final_obs: TensorDict | None
    ) -> None:
        """Store the transition; a timeout adds gamma * V(final observation) to its reward.

        Without ``final_obs`` the value of the observation the action was taken from stands in for
        it (rsl_rl's approximation); done worlds are otherwise cut in GAE.
        """
        if self.cfg.cuda_graph_act:
            self._process_through_fixed_buffers(rewards, dones, time_outs, final_obs)
            return
        t = self._transition
        t.rewards = self._bootstrapped(rewards, time_outs, t.values, None if final_obs is None else final_obs["critic"])
        t.dones = dones
        self.storage.add_transition(t)
        t.clear()

    def finish_rollout(self, last_obs: TensorDict, episodes: Episodes) -> None:
        """GAE over the stored rollout, bootstrapped with V(``last_obs``)."""
        self._act_graph.drop()
        self._process_graph.drop()
        self.storage.compute_returns(self.value(last_obs["critic"]), self.cfg.gamma, self.cfg.lam)

    def discard_rollout(self) -> None:
        self._act_graph.drop()
        self._process_graph.drop()
        self.storage.clear()

    def update(self) -> dict[str, float]:
        """PPO epochs over the stored rollout; returns mean losses, the mean and largest minibatch KL,
        the share of samples whose ratio was clipped, the critic's explained variance and the policy's
        mean standard deviation on the rollout, and the learning rates.

        A non-finite loss raises ``NonFiniteError`` after the epochs (checking every minibatch would
        sync the host each time), with networks, optimisers and value statistics restored to what
        they were before this update, and the rollout dropped.
        """
        cfg, st = self.cfg, self.storage
        self._check_rollout_replays()
        snapshot = self._snapshot()
        if self.value_normalizer is not None and self.trains_critic:
            self.value_normalizer.update(st.returns.flatten(0, 1))
        rollout = self._flat_rollout()
        # Of the rollout as collected: how much of the return's variance the critic explained
        # (1: all, 0: no better than the mean, < 0: worse) and the policy's mean standard deviation.
        returns, values = st.returns.flatten(), st.values.flatten()
        rollout_stats = torch.stack([1.0 - (returns - values).var() / returns.var().clamp_min(1e-8),
                                     rollout["old_sigma"].mean()])
        self._sums.zero_()
        self._kl_max.zero_()
        batches = list(st.minibatch_indices(cfg.num_mini_batches, cfg.num_learning_epochs))
        moments = self._advantage_moments(rollout["advantages"], batches) if self._world_size > 1 else None
        for i, index in enumerate(batches):
            self._load_minibatch(rollout, index, None if moments is None else moments[i])
            self._run_minibatch_step()
            if cfg.schedule == "adaptive" and not self._lr_on_device:
                group = self.actor_optimizer.param_groups[0]
                lr = torch.tensor(group["lr"], dtype=torch.float64)
                group["lr"] = float(adapted_lr(lr, self._kl.double().cpu(), cfg.desired_kl))
        try:
            self._guard.raise_if_any(st.num_envs if self._world_size > 1 else None)
        except NonFiniteError:
            self._restore(snapshot)
            st.clear()  # the rollout that produced it is dropped with the update
            raise
        if self._graph is not None:
            _parameters_changed(self.actor, self.critic)
        self._update_normalizers()
        st.clear()
        logged = torch.cat([self._sums, rollout_stats])
        distributed.average_([logged])  # the ranks' means: what is logged describes all their samples
        means = (logged[:5] / (cfg.num_learning_epochs * cfg.num_mini_batches)).tolist()
        explained_variance, policy_std = logged[5:].tolist()
        losses = {
            "surrogate": means[0],
            "value": means[1],
            "entropy": means[2],
            "kl": means[3],
            "kl_max": float(self._kl_max),
            "clip_fraction": means[4],
            "explained_variance": explained_variance,
            "policy_std": policy_std,
            **{f"{name.removesuffix('_optimizer')}_lr": float(opt.param_groups[0]["lr"])
               for name, opt in self._optimizers.items()},
        }
        if not self.trains_critic:  # its source reports the critic's loss
            del losses["value"]
        return losses

    def _check_rollout_replays(self) -> None:
        """Raise ValueError (and drop the rollout) unless the unchanged policy gives, on the stored
        observations, the action means recorded when the actions were drawn.

        Any difference means PPO would compute its ratios on states the actions were not taken in;
        the usual cause is an environment that hands out observation buffers and rewrites them in
        the next step (the storage copies an observation after that step, as rsl_rl's does).
        """
        st = self.storage
        # Whole rollout steps: the batches the actions were drawn in, so the products run as they did.
        steps = torch.linspace(0, st.num_transitions_per_env - 1, _REPLAY_STEPS, device=self.device).long().unique()
        with torch.no_grad():
            now = torch.stack([self.actor(st.observations["policy"][t]) for t in steps.tolist()])
            recorded = st.distribution_params[0][steps]
            gap = float(distributed.all_reduce_((now - recorded).abs().max(), ReduceOp.MAX))
        tolerance = _REPLAY_TOLERANCE[torch.get_float32_matmul_precision()]
        if not gap <= tolerance:
            st.clear()
            raise ValueError(
                f"subtask {self.name!r}: the policy's action means on the stored observations differ from "
                f"those recorded in the rollout by up to {gap:.3g} (tolerance {tolerance:g}): the "
                "observations changed after the actions were drawn from them. An environment must hand out "
                "observations that its later steps do not overwrite (see symdex.learning.vec_env).")

    def _flat_rollout(self) -> dict[str, torch.Tensor]:
        """The rollout as (T * N, ...) tensors, time-major; values and returns in normalised units
        (the statistics stay fixed for the whole update)."""
        st = self.storage
        mu, sigma = st.distribution_params  # type: ignore[misc]
        flat = {
            "obs": st.observations["policy"], "critic_obs": st.observations["critic"], "actions": st.actions,
            "advantages": st.advantages.squeeze(-1), "old_log_prob": st.actions_log_prob.squeeze(-1),
            "old_values": self._normalize(st.values), "returns": self._normalize(st.returns),
            "old_mu": mu, "old_sigma": sigma,
        }
        return {key: value.flatten(0, 1) for key, value in flat.items()}

    def _advantage_moments(self, advantages: torch.Tensor, batches: list[torch.Tensor]) -> torch.Tensor:
        """(minibatches, 2): the mean and std of each minibatch's advantages over every rank's share
        of it, in two all-reduces for the whole update (advantages do not change during it)."""
        samples = advantages[torch.stack(batches)]  # (minibatches, this rank's share)
        count = samples.shape[1] * self._world_size
        mean = distributed.all_reduce_(samples.sum(dim=1)) / count
        squares = distributed.all_reduce_((samples - mean.unsqueeze(1)).square().sum(dim=1))
        return torch.stack([mean, (squares / (count - 1)).sqrt()], dim=1)

    def _load_minibatch(self, rollout: dict[str, torch.Tensor], index: torch.Tensor,
                        moments: torch.Tensor | None) -> None:
        """Copy the samples at ``index`` (and, over several ranks, the minibatch's advantage mean and
        std) into the fixed buffers that a captured step reads."""
        if not self._minibatch:
            self._minibatch = {key: torch.empty(index.shape[0], *source.shape[1:], dtype=source.dtype,
                                                device=source.device) for key, source in rollout.items()}
            self._minibatch["worlds"] = torch.empty(index.shape[0], dtype=torch.long, device=self.device)
            if self._world_size > 1:
                self._minibatch["advantage_moments"] = torch.empty(2, device=self.device)
        for key, source in rollout.items():
            torch.index_select(source, 0, index, out=self._minibatch[key])
        torch.remainder(index, self.storage.num_envs, out=self._minibatch["worlds"])
        if moments is not None:
            self._minibatch["advantage_moments"].copy_(moments)

    def _run_minibatch_step(self) -> None:
        if not self._graphed:
            self._minibatch_step()
        elif self._graph is not None:
            self._graph.replay()
        elif self._warmup_left > 0:
            self._warmup_left -= 1
            side = torch.cuda.Stream(device=self.device)
            side.wait_stream(torch.cuda.current_stream(self.device))
            with torch.cuda.stream(side):
                self._minibatch_step()
            torch.cuda.current_stream(self.device).wait_stream(side)
        else:
            graph = torch.cuda.CUDAGraph()
            try:
                with torch.cuda.graph(graph):
                    self._minibatch_step()
            except RuntimeError as error:  # e.g. a custom network that syncs the host in its forward
                warnings.warn(f"subtask {self.name!r}: CUDA graph capture of the PPO step failed ({error}); "
                              "running it eagerly", RuntimeWarning, stacklevel=2)
                self._graphed = False
                self._minibatch_step()
                return
            self._graph = graph
            graph.replay()  # capture records without running

    def _minibatch_step(self) -> None:
        """One PPO step on ``self._minibatch``; everything stays on the device (graph-capturable)."""
        cfg, mb = self.cfg, self._minibatch
        adv = mb["advantages"]
        mean, std = mb["advantage_moments"] if self._world_size > 1 else (adv.mean(), adv.std())
        adv = (adv - mean) / (std + 1e-8)
        obs, critic_obs, actions = self._augmented(mb["obs"], mb["critic_obs"], mb["actions"])
        copies = 1 + len(self._images)
        batch_size = adv.shape[0]
        adv, worlds = adv.repeat(copies), mb["worlds"].repeat(copies)
        dist = self.actor.distribution(obs)
        log_prob = dist.log_prob(actions).sum(-1)
        entropy = dist.entropy().sum(-1)
        ratio = torch.exp(log_prob - mb["old_log_prob"].repeat(copies))
        clipped_ratio = ratio.clamp(1.0 - cfg.clip_param, 1.0 + cfg.clip_param)
        surrogate = torch.max(-adv * ratio, -adv * clipped_ratio)

        if self.trains_critic:
            values = self.critic(critic_obs)
            old_values, returns = mb["old_values"].repeat(copies, 1), mb["returns"].repeat(copies, 1)
            clipped_values = old_values + (values - old_values).clamp(-cfg.value_clip_param, cfg.value_clip_param)
            value_loss = torch.max((values - returns).square(), (clipped_values - returns).square()).squeeze(-1)
        else:
            value_loss = torch.zeros_like(surrogate)
        self._guard.record(self.name, {"surrogate loss": surrogate, "value loss": value_loss, "entropy": entropy},
                           worlds)

        actor_loss = surrogate.mean() - cfg.entropy_coef * entropy.mean()
        if cfg.bounds_loss_coef:
            excess = (dist.mean.abs() - _SOFT_ACTION_BOUND).clamp(min=0.0)
            actor_loss = actor_loss + cfg.bounds_loss_coef * excess.square().sum(-1).mean()
        with torch.no_grad():
            old_dist = Normal(mb["old_mu"], mb["old_sigma"], validate_args=False)
            new_dist = Normal(dist.mean[:batch_size], dist.stddev[:batch_size], validate_args=False)
            torch.mean(kl_divergence(old_dist, new_dist).sum(-1), dim=0, out=self._kl)
        for optimizer in self._optimizers.values():
            optimizer.zero_grad(set_to_none=True)
        # The two networks share no parameters, so one backward fills both gradients.
        (actor_loss + value_loss.mean()).backward()
        # Equal shares on every rank: the mean of the ranks' mean gradients is the minibatch's.
        distributed.average_([p.grad for module in self.trained_modules() for p in module.parameters()
                              if p.grad is not None] + [self._kl])
        for module, _ in self._trained.values():
            nn.utils.clip_grad_norm_(module.parameters(), cfg.max_grad_norm)
        for optimizer in self._optimizers.values():
            optimizer.step()

        with torch.no_grad():
            torch.maximum(self._kl_max, self._kl, out=self._kl_max)
            clipped = ((ratio - 1.0).abs() > cfg.clip_param).float().mean()
            self._sums += torch.stack([surrogate.mean(), value_loss.mean(), entropy.mean(), self._kl, clipped])
            if self._lr_on_device:
                lr = self.actor_optimizer.param_groups[0]["lr"]
                lr.copy_(adapted_lr(lr, self._kl, cfg.desired_kl))

    def _augmented(
        self, obs: torch.Tensor, critic_obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The minibatch's policy/critic observations and actions, followed by their group images."""
        if not self._images:
            return obs, critic_obs, actions
        images = [tuple(x[:, index] * sign for x, (index, sign) in zip((obs, critic_obs, actions), element))
                  for element in self._images]
        return (torch.cat([obs] + [o for o, _, _ in images]),
                torch.cat([critic_obs] + [c for _, c, _ in images]),
                torch.cat([actions] + [a for _, _, a in images]))

    def _named_state_tensors(self) -> list[tuple[str, torch.Tensor]]:
        """What a captured graph updates in place: networks, optimiser state, device learning rates."""
        named = [(f"{label}.{key}", t) for label, (module, _) in self._trained.items()
                 for key, t in module.state_dict(keep_vars=True).items()]
        for label, optimizer in self._optimizers.items():
            named += [(f"{label} state {i}.{key}", v) for i, state in enumerate(optimizer.state.values())
                      for key, v in state.items() if torch.is_tensor(v)]
            named += [(f"{label} lr", group["lr"]) for group in optimizer.param_groups if torch.is_tensor(group["lr"])]
        return named

    def _state_tensors(self) -> list[torch.Tensor]:
        return [t for _, t in self._named_state_tensors()]

    def _snapshot(self) -> _Snapshot:
        with torch.no_grad():
            tensors = self._state_tensors()
            value_stats = None if self.value_normalizer is None or not self.trains_critic else {
                k: v.clone() for k, v in self.value_normalizer.state_dict().items()}
            host_lrs = [group["lr"] for opt in self._optimizers.values() for group in opt.param_groups]
            return _Snapshot(tensors, [t.clone() for t in tensors], value_stats, host_lrs)

    def _restore(self, snapshot: _Snapshot) -> None:
        """Put the state of ``snapshot`` back: in place where a captured graph points at the tensors."""
        with torch.no_grad():
            for tensor, value in zip(snapshot.tensors, snapshot.values):
                tensor.copy_(value)
        if snapshot.value_stats is not None:  # outside any graph; rsl_rl replaces its _std on update
            self.value_normalizer.load_state_dict(snapshot.value_stats)
        groups = [group for opt in self._optimizers.values() for group in opt.param_groups]
        for group, lr in zip(groups, snapshot.host_lrs):
            if not torch.is_tensor(lr):  # a float learning rate adapted on the host
                group["lr"] = lr
        if len(self._state_tensors()) != len(snapshot.tensors):  # the optimisers' state was created in this update
            for optimizer in self._optimizers.values():
                optimizer.state.clear()
            self._graph, self._warmup_left = None, self._WARMUP_STEPS
        _parameters_changed(self.actor, self.critic)

    def _update_normalizers(self) -> None:
        # After the epochs, as rsl_rl does: the statistics used during an update stay fixed.
        obs = self.storage.observations.flatten(0, 1)
        for net, key in self._trained.values():
            normalizer = getattr(net, "normalizer", None)
            if callable(getattr(normalizer, "update", None)):
                normalizer.update(obs[key])

    def trained_modules(self) -> list[nn.Module]:
        """The networks this PPO's update changes: a stream reading another's critic leaves it out."""
        return [module for module, _ in self._trained.values()]

    def train_mode(self, training: bool = True) -> None:
        self.actor.train(training)
        self.critic.train(training)

    def state_dict(self) -> dict[str, Any]:
        """What this PPO trains: a stream reading another's critic leaves it (and its statistics) to that one."""
        state = {label: module.state_dict() for label, (module, _) in self._trained.items()}
        state.update({label: opt.state_dict() for label, opt in self._optimizers.items()})
        if self.trains_critic:
            state["value_normalizer"] = None if self.value_normalizer is None else self.value_normalizer.state_dict()
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Strict load; a missing or mismatching entry raises (the runner names the subtask)."""
        differences = [f"{label}: {difference}" for label, (module, _) in self._trained.items()
                       if (difference := network_mismatch(state[label], module))]
        if differences:
            raise ValueError(f"the saved networks differ from this run's ({'; '.join(differences)}); trained with "
                             "another --algo or model settings?")
        for label, (module, _) in self._trained.items():
            module.load_state_dict(state[label])
        for label, optimizer in self._optimizers.items():
            optimizer.load_state_dict(state[label])
            _match_run(optimizer, self._capturable, self._lr_on_device and optimizer is self.actor_optimizer)
        self._graph, self._warmup_left = None, self._WARMUP_STEPS  # the loaded optimiser state is new tensors
        if not self.trains_critic:
            return
        if (self.value_normalizer is None) != (state["value_normalizer"] is None):
            raise ValueError("value normalisation is on in one of checkpoint and config but not the other")
        if self.value_normalizer is not None:
            self.value_normalizer.load_state_dict(state["value_normalizer"])


@dataclass
class _Snapshot:
    """SubtaskPPO's trainable state before an update, to undo it."""

    tensors: list[torch.Tensor]  # restored in place
    values: list[torch.Tensor]
    value_stats: dict[str, torch.Tensor] | None
    host_lrs: list[float | torch.Tensor]  # every param group's lr, actor's first


def _index_and_sign(perm: SignedPerm, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    return (torch.tensor(perm.perm, dtype=torch.long, device=device),
            torch.tensor(perm.sign, dtype=torch.float32, device=device))


def _equivariant_layers(*modules: nn.Module) -> Iterator[EquivariantLinear]:
    """The layers in ``modules`` that cache their projected weights."""
    for module in modules:
        for sub in module.modules():
            if isinstance(sub, EquivariantLinear):
                yield sub


def _parameters_changed(*modules: nn.Module) -> None:
    """Tell modules that cache functions of their parameters that the parameters changed behind
    autograd's back (a graph replay or an in-place restore bumps no version counter)."""
    for layer in _equivariant_layers(*modules):
        layer.parameters_changed()


def adapted_lr(lr: torch.Tensor, kl: torch.Tensor, desired_kl: float) -> torch.Tensor:
    """rsl_rl's KL rule: divide by 1.5 (down to 1e-5) above twice the desired KL, multiply by 1.5
    (up to 1e-2) below half of it; device ops only, so it can run inside a CUDA graph."""
    lowered = torch.where(kl > 2.0 * desired_kl, (lr / 1.5).clamp(min=1e-5), lr)
    return torch.where((kl > 0.0) & (kl < 0.5 * desired_kl), (lr * 1.5).clamp(max=1e-2), lowered)


def _match_run(optimizer: torch.optim.Optimizer, capturable: bool, lr_on_device: bool) -> None:
    """Match a loaded optimiser to this run (a checkpoint may come from a CPU or a CUDA-graph run):
    capturable Adam keeps its step count on the parameter's device, the plain one on the CPU; the
    learning rate is a device tensor exactly when a graph adapts it."""
    for group in optimizer.param_groups:
        group["capturable"] = capturable
        lr = float(group["lr"])
        group["lr"] = torch.tensor(lr, device=group["params"][0].device) if lr_on_device else lr
        for param in group["params"]:
            state = optimizer.state.get(param, {})
            if "step" in state:
                device = param.device if capturable else torch.device("cpu")
                state["step"] = state["step"].to(dtype=torch.float32, device=device)


class PPOSettings(Protocol):
    """What the PPO learners read of the runner's config (``symdex.learning.runner.RunnerConfig``)."""

    num_steps_per_env: int
    subtask_ppo: Mapping[str, PPOConfig]

    def ppo_for(self, subtask: str) -> PPOConfig: ...


def ppo_learners(model_factory: ModelFactory) -> Callable[[SymmetricVecEnv, TensorDict, PPOSettings],
                                                          dict[str, SubtaskPPO]]:
    """The runner's learner factory of PPO: one ``SubtaskPPO`` per stream, on ``model_factory``'s
    networks, with the runner config's PPO settings (``ppo``, per-stream ``subtask_ppo`` overrides,
    ``num_steps_per_env`` steps a rollout). Where the env's streams share one critic
    (``shared_critic``), the first stream trains it and the others read it."""

    def build(env: SymmetricVecEnv, obs: TensorDict, cfg: PPOSettings) -> dict[str, SubtaskPPO]:
        unknown = set(cfg.subtask_ppo) - {s.name for s in env.subtasks}
        if unknown:
            raise ValueError(f"subtask_ppo names unknown subtasks {sorted(unknown)}")
        batch = env.num_envs * cfg.num_steps_per_env
        for spec in env.subtasks:
            minibatches = cfg.ppo_for(spec.name).num_mini_batches
            if batch // minibatches < 2:  # advantage normalisation needs two samples per minibatch
                raise ValueError(f"{env.num_envs} worlds x {cfg.num_steps_per_env} steps cannot be split into "
                                 f"{minibatches} minibatches of at least 2 samples (subtask {spec.name!r})")
        device = str(env.device)
        algorithms: dict[str, SubtaskPPO] = {}
        for spec in env.subtasks:
            storage = SubtaskRolloutStorage(env.num_envs, cfg.num_steps_per_env, obs[spec.name], spec.action_dim,
                                            device)
            models = model_factory(spec)
            if algorithms and getattr(env, "shared_critic", False):
                # One value function for all streams (their critic input and reward are the same): the
                # first stream's critic, which that stream trains.
                source = next(iter(algorithms.values()))
                models = ActorCritic(models.actor, source.critic)
            else:
                source = None
            algorithms[spec.name] = SubtaskPPO(spec, models, cfg.ppo_for(spec.name), storage, device,
                                               value_source=source)
        distributed.broadcast_modules(module for alg in algorithms.values() for module in alg.trained_modules())
        return algorithms

    return build
