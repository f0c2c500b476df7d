"""Equivariant actor-critic networks for finite cyclic groups with signed-permutation representations.

Layers are dense linear maps made equivariant by the Reynolds projection
``W_eq = 1/|G| sum_g rho_out(g) W rho_in(g)^-1``, computed with gathers and sign multiplies because
every representation here is a signed permutation. Hidden features are copies of the regular
representation, whose group action only permutes, so any pointwise nonlinearity commutes with it.

Building blocks: :class:`EquivariantLinear`, :class:`EquivariantMLP`, :class:`SymmetricNormalizer`,
:class:`EquivariantGaussianActor` (equivariant mean, log-std tied per orbit) and
:class:`InvariantValue`. Each ``to_plain()`` returns an ``nn.Sequential`` of stock modules for export.

rsl_rl adapters
---------------
:class:`EquivariantActorModel` and :class:`InvariantCriticModel` stand in for rsl-rl-lib 5.5.1's
``rsl_rl.models.MLPModel`` as ``cfg["actor"]`` / ``cfg["critic"]`` (``class_name`` e.g.
``"symdex.learning.equivariant:EquivariantActorModel"``; the representations go in the same dict,
which rsl_rl deep-copies and passes as keyword arguments). What they match, read from
``PPO.construct_algorithm``/``act``/``process_env_step``/``compute_returns``/``update``/``save``/
``load``, ``OnPolicyRunner`` and ``extensions.Symmetry``:

- constructor ``(obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str, output_dim: int, **cfg)``;
- class attribute ``is_recurrent`` (False), plus ``nn.Module`` basics (``to``, ``parameters``,
  ``state_dict``/``load_state_dict``, ``train``/``eval``);
- ``forward(obs, masks=None, hidden_state=None, stochastic_output=False) -> Tensor``: the actor
  returns a sample when ``stochastic_output`` else the mean (``Symmetry.compute_loss`` calls
  ``actor(obs)``); the critic returns values of shape ``(batch, 1)``;
- ``get_hidden_state() -> None``, ``reset(dones=None, hidden_state=None)``,
  ``detach_hidden_state(dones=None)``, ``update_normalization(obs: TensorDict)``;
- actor only, about the distribution of the last stochastic forward: ``get_output_log_prob(actions)
  -> (batch,)``, properties ``output_mean``, ``output_std``, ``output_entropy -> (batch,)``,
  ``output_distribution_params -> (mean, std)`` (stored per step by ``RolloutStorage``),
  ``get_kl_divergence(old_params, new_params) -> (batch,)``; for the runner's exports
  ``as_jit()`` (``torch.jit.script``-able, with an exported ``reset()``) and ``as_onnx(verbose)``
  (``get_dummy_inputs()``, ``input_names``, ``output_names``).

PPO constructs its distribution-free critic and any actor the same way, so nothing else is needed.
Only 1-D observation groups and non-recurrent models are covered, like ``MLPModel``.
"""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING, Callable, Sequence

import torch
from torch import nn
from torch.distributions import Normal, kl_divergence
from torch.nn import functional as F

from symdex.groups import CyclicGroup, Representation, direct_sum, regular, trivial
from symdex.learning import distributed

if TYPE_CHECKING:
    from tensordict import TensorDict

_ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "elu": nn.ELU,
    "selu": nn.SELU,
    "relu": nn.ReLU,
    "lrelu": nn.LeakyReLU,
    "tanh": nn.Tanh,
    "sigmoid": nn.Sigmoid,
    "softplus": nn.Softplus,
    "gelu": nn.GELU,
    "swish": nn.SiLU,
    "mish": nn.Mish,
}

# Orthogonal-init gain for hidden layers; ELU behaves like ReLU for positive inputs.
_HIDDEN_GAIN = math.sqrt(2.0)


def make_activation(name: str) -> nn.Module:
    """A pointwise activation by rsl_rl's names (all pointwise, so they commute with permutations)."""
    try:
        return _ACTIVATIONS[name.lower()]()
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose from {sorted(_ACTIVATIONS)}") from None


def hidden_rep(group: CyclicGroup, width: int) -> Representation:
    """``width / |G|`` copies of the regular representation."""
    if width % group.order:
        raise ValueError(f"hidden width {width} is not divisible by the order of {group} ({group.order})")
    return direct_sum([regular(group)] * (width // group.order), name=f"{width // group.order}x regular")


def orbit_index(rep: Representation) -> list[int]:
    """Orbit id of every coordinate under the index permutations of ``rep``, in order of first appearance."""
    perm = rep(1).perm
    ids = [-1] * rep.dim
    count = 0
    for start in range(rep.dim):
        if ids[start] >= 0:
            continue
        j = start
        while ids[j] < 0:
            ids[j] = count
            j = perm[j]
        count += 1
    return ids


def _images(rep: Representation) -> tuple[torch.Tensor, torch.Tensor]:
    """``(|G|, dim)`` index and sign tensors of every element's image."""
    perm = torch.tensor([p.perm for p in rep.images], dtype=torch.long)
    sign = torch.tensor([p.sign for p in rep.images], dtype=torch.float32)
    return perm, sign


@torch.no_grad()
def equivariance_error(
    fn: Callable[[torch.Tensor], torch.Tensor], in_rep: Representation, out_rep: Representation, x: torch.Tensor
) -> float:
    """``max_g |fn(rho_in(g) x) - rho_out(g) fn(x)|``; an invariant map has a trivial ``out_rep``."""
    y = fn(x)
    return max(float((fn(in_rep.apply(g, x)) - out_rep.apply(g, y)).abs().max()) for g in in_rep.group.elements)


class EquivariantLinear(nn.Module):
    """A linear map whose effective weight and bias are the Reynolds projections of free parameters."""

    def __init__(self, in_rep: Representation, out_rep: Representation, bias: bool = True, gain: float = 1.0) -> None:
        super().__init__()
        if in_rep.group != out_rep.group:
            raise ValueError(f"representations of different groups: {in_rep.group} and {out_rep.group}")
        self.in_rep, self.out_rep = in_rep, out_rep
        self.in_features, self.out_features = in_rep.dim, out_rep.dim
        self.weight = nn.Parameter(torch.empty(out_rep.dim, in_rep.dim))
        self.bias = nn.Parameter(torch.zeros(out_rep.dim)) if bias else None
        p_in, s_in = _images(in_rep)
        p_out, s_out = _images(out_rep)
        # Entry (i, j) of rho_out(g) W rho_in(g)^-1 is s_out[i] s_in[j] W[p_out[i], p_in[j]]: rows, then
        # columns, selected by permutation. Selecting along a dimension differentiates into an index_add,
        # where one gather of W's flat entries differentiated into a sort-based index_put (BENCHMARKS.md:
        # 3.2x slower forward and backward on a 256-wide C2 layer, CPU, with the two skips below; the
        # same result to the bit).
        # Element 0, the identity, images W as W, and a sign of +1 everywhere (every hidden layer's
        # regular representation) multiplies by nothing: both are left out, to the same result.
        self._images_used = tuple((g, bool((s_out[g] != 1).any() or (s_in[g] != 1).any()))
                                  for g in range(1, in_rep.group.order))
        self.register_buffer("_p_out", p_out, persistent=False)
        self.register_buffer("_p_in", p_in, persistent=False)
        self.register_buffer("_w_sign", s_out[:, :, None] * s_in[:, None, :], persistent=False)
        self.register_buffer("_b_sign", s_out, persistent=False)
        self._cache: tuple[tuple, torch.Tensor, torch.Tensor | None] | None = None
        self.reset_parameters(gain)

    @torch.no_grad()
    def reset_parameters(self, gain: float = 1.0) -> None:
        nn.init.orthogonal_(self.weight, gain)
        target = self.weight.norm()
        w, _ = self.projected()
        norm = w.norm()
        # The projection drops the non-equivariant part of the weight; rescale so the effective weight
        # keeps the orthogonal init's norm. Storing it already projected also makes W == W_eq at start.
        self.weight.copy_(w * (target / norm) if norm > 0 else w)
        if self.bias is not None:
            self.bias.zero_()

    def projected(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The equivariant weight and the bias projected onto the invariant subspace of ``out_rep``."""
        order = self.in_rep.group.order
        w, b = self.weight, self.bias
        for g, signed in self._images_used:
            image = self.weight.index_select(0, self._p_out[g]).index_select(1, self._p_in[g])
            w = w + (image * self._w_sign[g] if signed else image)
            if self.bias is not None:
                image = self.bias.index_select(0, self._p_out[g])
                b = b + (image * self._b_sign[g] if signed else image)
        return w / order, None if b is None else b / order

    def _cached(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        params = [self.weight] if self.bias is None else [self.weight, self.bias]
        # In-place updates (optimiser steps, load_state_dict) bump _version; .to() changes data_ptr.
        key = tuple((p._version, p.data_ptr(), p.device, p.dtype) for p in params)
        if self._cache is None or self._cache[0] != key:
            with torch.no_grad():
                self._cache = (key, *self.projected())
        return self._cache[1], self._cache[2]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Reuse the dense projected weight whenever no gradient can reach the parameters (eval,
        # rollouts under inference_mode); a cached tensor would silently cut the graph otherwise.
        needs_grad = torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())
        w, b = self.projected() if needs_grad else self._cached()
        return F.linear(x, w, b)

    def train(self, mode: bool = True) -> EquivariantLinear:
        self._cache = None
        return super().train(mode)

    def parameters_changed(self) -> None:
        """Drop the cached projection after an update its version counters miss (CUDA graph replays)."""
        self._cache = None

    def refresh_projection(self) -> None:
        """Bring the cached projection up to date now, so that a CUDA graph recording a forward reads
        it instead of recording the projection itself."""
        self._cached()

    def to_plain(self) -> nn.Linear:
        w, b = self.projected()
        linear = nn.Linear(self.in_features, self.out_features, bias=b is not None, device=w.device, dtype=w.dtype)
        with torch.no_grad():
            linear.weight.copy_(w)
            if b is not None:
                linear.bias.copy_(b)
        return linear

    def extra_repr(self) -> str:
        return (
            f"{self.in_rep.name}({self.in_features}) -> {self.out_rep.name}({self.out_features}), {self.in_rep.group}"
        )


class EquivariantMLP(nn.Module):
    """Equivariant linear layers over regular-representation hidden features with a pointwise activation."""

    def __init__(
        self,
        in_rep: Representation,
        out_rep: Representation,
        hidden_dims: Sequence[int] = (256, 256, 256),
        activation: str = "elu",
        output_gain: float = 1.0,
    ) -> None:
        super().__init__()
        self.in_rep, self.out_rep = in_rep, out_rep
        reps = [in_rep, *(hidden_rep(in_rep.group, d) for d in hidden_dims), out_rep]
        layers: list[nn.Module] = []
        for k in range(len(reps) - 1):
            last = k == len(reps) - 2
            layers.append(EquivariantLinear(reps[k], reps[k + 1], gain=output_gain if last else _HIDDEN_GAIN))
            if not last:
                layers.append(make_activation(activation))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)

    def to_plain(self) -> nn.Sequential:
        return nn.Sequential(
            *(m.to_plain() if isinstance(m, EquivariantLinear) else copy.deepcopy(m) for m in self.layers)
        )


class _Standardize(nn.Module):
    """``(x - shift) / scale`` with frozen statistics: the exported form of a normaliser."""

    def __init__(self, shift: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("shift", shift.detach().clone())
        self.register_buffer("scale", scale.detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.shift) / self.scale


class SymmetricNormalizer(nn.Module):
    """Running mean/variance normaliser whose statistics are those of the batch stacked with its group images.

    Such statistics are invariant: the mean satisfies ``rho(g) mean = mean`` (zero on coordinates some
    element maps to their own negative) and the variance is constant on orbits. Only one mean and
    variance per orbit are kept, and the full vectors are rebuilt by exact sign flips, so
    ``normalize(g.x) == g.normalize(x)`` holds bit for bit, clipping included. ``y = (x - mean) /
    (std + eps)`` as in rsl_rl's ``EmpiricalNormalization``.
    """

    def __init__(self, rep: Representation, eps: float = 1e-2, clip: float | None = None) -> None:
        super().__init__()
        self.rep, self.eps, self.clip = rep, eps, clip
        orbit = orbit_index(rep)
        n_orbits = max(orbit) + 1
        leader = [orbit.index(o) for o in range(n_orbits)]
        # mean[i] = s_g[i] mean[p_g[i]] for every g: relate i to its orbit leader, or pin it to 0
        # when two elements relate them with opposite signs.
        signs = []
        for i in range(rep.dim):
            seen = {img.sign[i] for img in rep.images if img.perm[i] == leader[orbit[i]]}
            signs.append(seen.pop() if len(seen) == 1 else 0.0)
        perm, sign = _images(rep)
        self.register_buffer("_leader_index", perm[:, leader], persistent=False)
        self.register_buffer("_leader_sign", sign[:, leader], persistent=False)
        self.register_buffer("_orbit", torch.tensor(orbit), persistent=False)
        self.register_buffer("_orbit_sign", torch.tensor(signs), persistent=False)
        self.register_buffer("count", torch.zeros((), dtype=torch.long))
        self.register_buffer("orbit_mean", torch.zeros(n_orbits))
        self.register_buffer("orbit_var", torch.ones(n_orbits))
        # The full shift and scale, rebuilt in place whenever the statistics change: forward then
        # costs two launches, and a captured CUDA graph keeps reading the current values.
        self.register_buffer("_shift", torch.zeros(rep.dim), persistent=False)
        self.register_buffer("_scale", torch.ones(rep.dim), persistent=False)
        self._rebuild()
        self.register_load_state_dict_post_hook(lambda module, _: module._rebuild())

    @property
    def mean(self) -> torch.Tensor:
        return self.orbit_mean[self._orbit] * self._orbit_sign

    @property
    def std(self) -> torch.Tensor:
        return self.orbit_var[self._orbit].sqrt()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = (x - self._shift) / self._scale
        return y if self.clip is None else y.clamp(-self.clip, self.clip)

    @torch.no_grad()
    def _rebuild(self) -> None:
        self._shift.copy_(self.mean)
        self._scale.copy_(self.std + self.eps)

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, self.rep.dim)
        # Coordinate r of the stacked batch [g.x for g in G] is s_g[r] x[:, p_g[r]]; the leaders suffice.
        stacked = (x[:, self._leader_index] * self._leader_sign).reshape(-1, self.orbit_mean.numel())
        if distributed.world_size() > 1:
            n, batch_mean, batch_var = _moments_over_ranks(stacked)
        else:
            n = stacked.shape[0]
            batch_mean = stacked.mean(0)
            batch_var = stacked.var(0, unbiased=False)
        self.count += n
        rate = n / float(self.count)
        delta = batch_mean - self.orbit_mean
        self.orbit_mean += rate * delta
        self.orbit_var += rate * (batch_var - self.orbit_var + delta * (batch_mean - self.orbit_mean))
        self._rebuild()

    def to_plain(self) -> list[nn.Module]:
        modules: list[nn.Module] = [_Standardize(self.mean, self.std + self.eps)]
        if self.clip is not None:
            modules.append(nn.Hardtanh(-self.clip, self.clip))
        return modules


def _moments_over_ranks(x: torch.Tensor) -> tuple[int, torch.Tensor, torch.Tensor]:
    """Count, mean and (biased) variance of every rank's rows of ``x`` together: the global mean
    first, then every rank's squared distances from it."""
    # In double: the count, millions of rows over the ranks, stays exact.
    sums = distributed.all_reduce_(torch.cat([x.sum(0).double(), x.new_tensor([x.shape[0]], dtype=torch.float64)]))
    n = int(sums[-1])
    mean = (sums[:-1] / n).to(x.dtype)
    spread = distributed.all_reduce_((x - mean).square().sum(0))
    return n, mean, spread / n


def _make_normalizer(rep: Representation, obs_normalization: bool, obs_clip: float | None) -> nn.Module:
    if obs_clip is not None and not obs_normalization:
        raise ValueError("obs_clip needs obs_normalization=True")
    return SymmetricNormalizer(rep, clip=obs_clip) if obs_normalization else nn.Identity()


def _plain(normalizer: nn.Module, mlp: EquivariantMLP) -> nn.Sequential:
    head = normalizer.to_plain() if isinstance(normalizer, SymmetricNormalizer) else []
    return nn.Sequential(*head, *mlp.to_plain())


class EquivariantGaussianActor(nn.Module):
    """Gaussian policy with equivariant mean and a state-independent std shared within each action orbit.

    A std that differs between coordinates the group permutes would break ``pi(g.a | g.o) = pi(a | o)``;
    tying it per orbit of the action representation's index permutation keeps it.
    """

    def __init__(
        self,
        obs_rep: Representation,
        action_rep: Representation,
        hidden_dims: Sequence[int] = (256, 256, 256),
        activation: str = "elu",
        obs_normalization: bool = False,
        obs_clip: float | None = None,
        init_log_std: float = 0.0,
        output_gain: float = 0.01,
    ) -> None:
        super().__init__()
        self.obs_rep, self.action_rep = obs_rep, action_rep
        self.normalizer = _make_normalizer(obs_rep, obs_normalization, obs_clip)
        self.mean_net = EquivariantMLP(obs_rep, action_rep, hidden_dims, activation, output_gain)
        orbit = orbit_index(action_rep)
        self.register_buffer("_std_orbit", torch.tensor(orbit), persistent=False)
        self.log_std = nn.Parameter(torch.full((max(orbit) + 1,), float(init_log_std)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The action mean."""
        return self.mean_net(self.normalizer(obs))

    @property
    def std(self) -> torch.Tensor:
        return self.log_std[self._std_orbit].exp()

    def distribution(self, obs: torch.Tensor) -> Normal:
        mean = self(obs)
        return Normal(mean, self.std.expand_as(mean), validate_args=False)

    def to_plain(self) -> nn.Sequential:
        """The deterministic policy (the mean) as stock modules."""
        return _plain(self.normalizer, self.mean_net)


class InvariantValue(nn.Module):
    """Invariant critic: an equivariant MLP onto the 1-D trivial representation."""

    def __init__(
        self,
        in_rep: Representation,
        hidden_dims: Sequence[int] = (256, 256, 256),
        activation: str = "elu",
        obs_normalization: bool = False,
        obs_clip: float | None = None,
    ) -> None:
        super().__init__()
        self.obs_rep = in_rep
        self.normalizer = _make_normalizer(in_rep, obs_normalization, obs_clip)
        self.value_net = EquivariantMLP(in_rep, trivial(in_rep.group, 1), hidden_dims, activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value_net(self.normalizer(obs))

    def to_plain(self) -> nn.Sequential:
        return _plain(self.normalizer, self.value_net)


class _ExportedPolicy(nn.Module):
    """What rsl_rl's ``OnPolicyRunner.export_policy_to_jit`` / ``_onnx`` use from ``as_jit`` / ``as_onnx``."""

    is_recurrent: bool = False
    __jit_unused_properties__ = ["input_names", "output_names"]

    def __init__(self, policy: nn.Sequential, obs_dim: int) -> None:
        super().__init__()
        self.policy = policy
        self.input_size = obs_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.policy(x)

    @torch.jit.export
    def reset(self) -> None:
        pass

    def get_dummy_inputs(self) -> tuple[torch.Tensor]:
        return (torch.zeros(1, self.input_size),)

    @property
    def input_names(self) -> list[str]:
        return ["obs"]

    @property
    def output_names(self) -> list[str]:
        return ["actions"]


class _RslRlModel(nn.Module):
    """The non-recurrent part of rsl_rl's model protocol around ``net`` (an actor or a critic above)."""

    is_recurrent: bool = False

    def __init__(self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str, net: nn.Module) -> None:
        super().__init__()
        self.obs_groups = list(obs_groups[obs_set])
        for group in self.obs_groups:
            if obs[group].dim() != 2:
                raise ValueError(f"only 1-D observation groups are supported, {group!r} has shape {obs[group].shape}")
        self.obs_dim = sum(obs[group].shape[-1] for group in self.obs_groups)
        if self.obs_dim != net.obs_rep.dim:
            raise ValueError(
                f"observation set {obs_set!r} ({self.obs_groups}) has {self.obs_dim} dims "
                f"but its representation has {net.obs_rep.dim}"
            )
        self.net = net

    def _flat(self, obs: TensorDict, masks: torch.Tensor | None = None) -> torch.Tensor:
        if masks is not None:
            # rsl_rl pads trajectories when the other model is recurrent; undo it as MLPModel does.
            from rsl_rl.utils import unpad_trajectories

            obs = unpad_trajectories(obs, masks)
        return torch.cat([obs[group] for group in self.obs_groups], dim=-1)

    def reset(self, dones: torch.Tensor | None = None, hidden_state: None = None) -> None:
        pass

    def get_hidden_state(self) -> None:
        return None

    def detach_hidden_state(self, dones: torch.Tensor | None = None) -> None:
        pass

    def update_normalization(self, obs: TensorDict) -> None:
        # Like EmpiricalNormalization.update, statistics freeze outside training mode.
        if isinstance(self.net.normalizer, SymmetricNormalizer) and self.training:
            self.net.normalizer.update(self._flat(obs))


class EquivariantActorModel(_RslRlModel):
    """rsl_rl actor model wrapping :class:`EquivariantGaussianActor`."""

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        obs_rep: Representation,
        action_rep: Representation,
        hidden_dims: Sequence[int] = (256, 256, 256),
        activation: str = "elu",
        obs_normalization: bool = False,
        obs_clip: float | None = None,
        init_log_std: float = 0.0,
    ) -> None:
        if output_dim != action_rep.dim:
            raise ValueError(f"the env has {output_dim} actions but the action representation has {action_rep.dim}")
        actor = EquivariantGaussianActor(
            obs_rep, action_rep, hidden_dims, activation, obs_normalization, obs_clip, init_log_std
        )
        super().__init__(obs, obs_groups, obs_set, actor)
        self._distribution: Normal | None = None

    def forward(
        self,
        obs: TensorDict,
        masks: torch.Tensor | None = None,
        hidden_state: None = None,
        stochastic_output: bool = False,
    ) -> torch.Tensor:
        x = self._flat(obs, masks)
        if not stochastic_output:
            return self.net(x)
        self._distribution = self.net.distribution(x)
        return self._distribution.sample()

    @property
    def output_mean(self) -> torch.Tensor:
        return self._distribution.mean

    @property
    def output_std(self) -> torch.Tensor:
        return self._distribution.stddev

    @property
    def output_entropy(self) -> torch.Tensor:
        return self._distribution.entropy().sum(-1)

    @property
    def output_distribution_params(self) -> tuple[torch.Tensor, ...]:
        return self._distribution.mean, self._distribution.stddev

    def get_output_log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        return self._distribution.log_prob(outputs).sum(-1)

    def get_kl_divergence(
        self, old_params: tuple[torch.Tensor, ...], new_params: tuple[torch.Tensor, ...]
    ) -> torch.Tensor:
        return kl_divergence(Normal(*old_params), Normal(*new_params)).sum(-1)

    def as_jit(self) -> nn.Module:
        return _ExportedPolicy(self.net.to_plain(), self.obs_dim)

    def as_onnx(self, verbose: bool = False) -> nn.Module:
        return self.as_jit()  # the plain network exports to both


class InvariantCriticModel(_RslRlModel):
    """rsl_rl critic model wrapping :class:`InvariantValue`."""

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        obs_rep: Representation,
        hidden_dims: Sequence[int] = (256, 256, 256),
        activation: str = "elu",
        obs_normalization: bool = False,
        obs_clip: float | None = None,
    ) -> None:
        if output_dim != 1:
            raise ValueError(f"an invariant critic has one output, got output_dim={output_dim}")
        critic = InvariantValue(obs_rep, hidden_dims, activation, obs_normalization, obs_clip)
        super().__init__(obs, obs_groups, obs_set, critic)

    def forward(self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state: None = None) -> torch.Tensor:
        return self.net(self._flat(obs, masks))
