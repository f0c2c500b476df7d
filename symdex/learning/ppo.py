"""PPO for one subtask: its own actor, critic, optimisers, value normaliser and rollout storage.

SYMDEX trains one actor-critic per subtask; the runner (``runner.py``) owns K of these. rsl_rl's
``PPO`` cannot be used as is: it builds one optimiser over actor and critic with one learning rate,
has no value normalisation, normalises advantages over the whole batch by default, bootstraps
timeouts only with V(s_t), and its models take TensorDicts (ours take tensors, so plain
``nn.Module``s such as ``symdex.learning.equivariant``'s networks plug in). Reused from rsl_rl:
``RolloutStorage`` (via ``SubtaskRolloutStorage``), ``EmpiricalNormalization`` (running mean/std
of returns), ``MLP`` and ``resolve_optimizer``.

Value normalisation is the simple (rl_games-style) kind, not PopArt: the critic predicts returns in
normalised units; before each update the running mean/std is updated with the new returns, and the
value loss (clipped like the ratio) compares critic outputs to returns and old values normalised
with those new statistics. PopArt would also rescale the critic's last layer, which a generic
(possibly equivariant) critic does not expose.

Non-finite values are never skipped: a NaN/Inf observation, reward or per-sample loss term raises
``NonFiniteError`` naming the subtask, the term and the first offending world, because a silent
skip would corrupt the optimiser's moments and the value statistics for the rest of the run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from rsl_rl.modules import MLP, EmpiricalNormalization
from rsl_rl.utils import resolve_optimizer
from tensordict import TensorDict
from torch import nn
from torch.distributions import Normal, kl_divergence

from symdex.learning.equivariant import EquivariantGaussianActor, InvariantValue
from symdex.learning.storage import SubtaskRolloutStorage
from symdex.learning.vec_env import SubtaskSpec


class NonFiniteError(FloatingPointError):
    """A NaN or Inf reached training; names the subtask, the term and the first world holding it."""

    def __init__(self, subtask: str, term: str, world: int) -> None:
        super().__init__(f"non-finite {term} for subtask {subtask!r}, first in world {world}")
        self.subtask = subtask
        self.term = term
        self.world = world


def check_finite(subtask: str, terms: Mapping[str, torch.Tensor], worlds: torch.Tensor | None = None) -> None:
    """Raise ``NonFiniteError`` for the first term (in order) holding a NaN/Inf, naming its lowest bad world.

    Row i of every term belongs to world ``worlds[i]`` (default: world i).
    """
    bad_rows = [~torch.isfinite(t).reshape(t.shape[0], -1).all(dim=1) for t in terms.values()]
    if not bool(torch.stack([rows.any() for rows in bad_rows]).any()):  # one device sync for all terms
        return
    for term, rows in zip(terms, bad_rows):
        if bool(rows.any()):
            world = rows.nonzero()[0, 0] if worlds is None else worlds[rows].min()
            raise NonFiniteError(subtask, term, int(world))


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


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters of one subtask; defaults are the paper's (Appendix, Tab. hyperparameters)."""

    actor_lr: float = 3e-4
    critic_lr: float = 5e-4
    optimizer: Literal["adam", "adamw"] = "adam"
    num_learning_epochs: int = 8
    num_mini_batches: int = 8
    clip_param: float = 0.15
    value_clip_param: float = 0.15
    gamma: float = 0.99
    lam: float = 0.95
    entropy_coef: float = 0.01
    # Applied to actor and critic separately. There is no value-loss coefficient: with separate
    # optimisers it would only rescale the critic's gradient ahead of this clip.
    max_grad_norm: float = 0.5
    normalize_value: bool = True
    # "adaptive" follows rsl_rl's KL rule (lr /1.5 above 2*desired_kl, *1.5 below desired_kl/2),
    # applied to the actor's learning rate only: the KL measures the policy's step, not the critic's.
    schedule: Literal["fixed", "adaptive"] = "fixed"
    desired_kl: float = 0.01
    # SYMDEX-aug: every minibatch also trains on its group images (g.o, g.a) with the original
    # advantages, returns and old log-probabilities (exact for the equivariant optimum, where
    # pi(g.a | g.o) = pi(a | o)). For non-equivariant networks; equivariant ones need no augmentation.
    symmetry_augmentation: bool = False


class SubtaskPPO:
    """Collects one subtask's transitions during a rollout and runs its PPO update."""

    def __init__(
        self, spec: SubtaskSpec, models: ActorCritic, cfg: PPOConfig, storage: SubtaskRolloutStorage, device: str
    ) -> None:
        self.name = spec.name
        self.cfg = cfg
        self.device = device
        self.actor = models.actor.to(device)
        self.critic = models.critic.to(device)
        optimizer_class = resolve_optimizer(cfg.optimizer)
        # Not fused=True: the fused step updates parameters without bumping their version counter,
        # which EquivariantLinear's cached projected weights rely on (they would go stale).
        self.actor_optimizer = optimizer_class(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_optimizer = optimizer_class(self.critic.parameters(), lr=cfg.critic_lr)
        self.value_normalizer = EmpiricalNormalization(1).to(device) if cfg.normalize_value else None
        self.storage = storage
        self._transition = SubtaskRolloutStorage.Transition()
        group = spec.obs_rep.group
        self._images = [(spec.obs_rep(g), spec.critic_obs_rep(g), spec.action_rep(g))
                        for g in group.elements if g != 0] if cfg.symmetry_augmentation else []

    def _normalize(self, values: torch.Tensor) -> torch.Tensor:
        return values if self.value_normalizer is None else self.value_normalizer(values)

    def value(self, critic_obs: torch.Tensor) -> torch.Tensor:
        """V(critic_obs) in real (reward) units, (B, 1)."""
        out = self.critic(critic_obs)
        return out if self.value_normalizer is None else self.value_normalizer.inverse(out)

    def act(self, obs: TensorDict) -> torch.Tensor:
        """Sample actions for ``obs`` ({"policy", "critic"}) and record the pre-step half of a transition."""
        dist = self.actor.distribution(obs["policy"])
        actions = dist.sample()
        t = self._transition
        t.observations = obs
        t.actions = actions
        t.values = self.value(obs["critic"])
        t.actions_log_prob = dist.log_prob(actions).sum(-1)
        t.distribution_params = (dist.mean, dist.stddev)
        return actions

    def act_inference(self, obs: TensorDict) -> torch.Tensor:
        """Deterministic actions (the Gaussian means)."""
        return self.actor(obs["policy"])

    def process_env_step(
        self, rewards: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor, final_obs: TensorDict | None
    ) -> None:
        """Store the transition; a timeout adds gamma * V(final observation) to its reward.

        Without ``final_obs`` the value of the observation the action was taken from stands in for
        it (rsl_rl's approximation); done worlds are otherwise cut in GAE.
        """
        t = self._transition
        bootstrap = t.values if final_obs is None else self.value(final_obs["critic"])
        # where, not multiply: a timeout-free world's final observation may hold anything finite,
        # and a bogus large value times zero must not leak in.
        t.rewards = torch.where(time_outs, rewards + self.cfg.gamma * bootstrap.squeeze(-1), rewards)
        t.dones = dones
        self.storage.add_transition(t)
        t.clear()

    def compute_returns(self, last_obs: TensorDict) -> None:
        self.storage.compute_returns(self.value(last_obs["critic"]), self.cfg.gamma, self.cfg.lam)

    def update(self) -> dict[str, float]:
        """PPO epochs over the stored rollout; returns mean losses, the mean KL and learning rates."""
        cfg = self.cfg
        st = self.storage
        if self.value_normalizer is not None:
            self.value_normalizer.update(st.returns.flatten(0, 1))
        sums = torch.zeros(4, device=self.device)  # surrogate, value, entropy, kl
        for worlds, batch in st.mini_batches(cfg.num_mini_batches, cfg.num_learning_epochs):
            adv = batch.advantages.squeeze(-1)  # type: ignore[union-attr]
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            obs, critic_obs, actions = self._augmented(batch)
            copies = 1 + len(self._images)
            batch_size = adv.shape[0]
            adv, worlds = adv.repeat(copies), worlds.repeat(copies)
            dist = self.actor.distribution(obs)
            log_prob = dist.log_prob(actions).sum(-1)
            entropy = dist.entropy().sum(-1)
            old_log_prob = batch.old_actions_log_prob.squeeze(-1).repeat(copies)  # type: ignore[union-attr]
            ratio = torch.exp(log_prob - old_log_prob)
            clipped_ratio = ratio.clamp(1.0 - cfg.clip_param, 1.0 + cfg.clip_param)
            surrogate = torch.max(-adv * ratio, -adv * clipped_ratio)

            values = self.critic(critic_obs)
            old_values = self._normalize(batch.values).repeat(copies, 1)  # type: ignore[arg-type]
            returns = self._normalize(batch.returns).repeat(copies, 1)  # type: ignore[arg-type]
            clipped_values = old_values + (values - old_values).clamp(-cfg.value_clip_param, cfg.value_clip_param)
            value_loss = torch.max((values - returns).square(), (clipped_values - returns).square()).squeeze(-1)
            check_finite(self.name, {"surrogate loss": surrogate, "value loss": value_loss, "entropy": entropy}, worlds)

            actor_loss = surrogate.mean() - cfg.entropy_coef * entropy.mean()
            self.actor_optimizer.zero_grad()
            self.critic_optimizer.zero_grad()
            # The two networks share no parameters, so one backward fills both gradients.
            (actor_loss + value_loss.mean()).backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
            nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
            self.actor_optimizer.step()
            self.critic_optimizer.step()

            with torch.no_grad():
                old_dist = Normal(*batch.old_distribution_params)  # type: ignore[misc]
                new_dist = Normal(dist.mean[:batch_size], dist.stddev[:batch_size])  # the samples actually taken
                kl = kl_divergence(old_dist, new_dist).sum(-1).mean()
                sums += torch.stack([surrogate.mean(), value_loss.mean(), entropy.mean(), kl])
            if cfg.schedule == "adaptive":
                self._adapt_actor_lr(float(kl))
        self._update_normalizers()
        st.clear()
        means = (sums / (cfg.num_learning_epochs * cfg.num_mini_batches)).tolist()
        return {
            "surrogate": means[0],
            "value": means[1],
            "entropy": means[2],
            "kl": means[3],
            "actor_lr": self.actor_optimizer.param_groups[0]["lr"],
            "critic_lr": self.critic_optimizer.param_groups[0]["lr"],
        }

    def _augmented(self, batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The minibatch's policy/critic observations and actions, followed by their group images."""
        obs, critic_obs, actions = batch.observations["policy"], batch.observations["critic"], batch.actions
        if not self._images:
            return obs, critic_obs, actions
        return (torch.cat([obs] + [o.apply(obs) for o, _, _ in self._images]),
                torch.cat([critic_obs] + [c.apply(critic_obs) for _, c, _ in self._images]),
                torch.cat([actions] + [a.apply(actions) for _, _, a in self._images]))

    def _update_normalizers(self) -> None:
        # After the epochs, as rsl_rl does: the statistics used during an update stay fixed.
        obs = self.storage.observations.flatten(0, 1)
        for net, key in ((self.actor, "policy"), (self.critic, "critic")):
            normalizer = getattr(net, "normalizer", None)
            if callable(getattr(normalizer, "update", None)):
                normalizer.update(obs[key])

    def _adapt_actor_lr(self, kl: float) -> None:
        group = self.actor_optimizer.param_groups[0]
        if kl > 2.0 * self.cfg.desired_kl:
            group["lr"] = max(1e-5, group["lr"] / 1.5)
        elif 0.0 < kl < 0.5 * self.cfg.desired_kl:
            group["lr"] = min(1e-2, group["lr"] * 1.5)

    def train_mode(self, training: bool = True) -> None:
        self.actor.train(training)
        self.critic.train(training)

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "value_normalizer": None if self.value_normalizer is None else self.value_normalizer.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Strict load; a missing or mismatching entry raises (the runner names the subtask)."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        if (self.value_normalizer is None) != (state["value_normalizer"] is None):
            raise ValueError("value normalisation is on in one of checkpoint and config but not the other")
        if self.value_normalizer is not None:
            self.value_normalizer.load_state_dict(state["value_normalizer"])
