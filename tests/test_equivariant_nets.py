"""Equivariance, export and rsl_rl-integration tests of symdex.learning.equivariant (CPU, small nets)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
import pytest
import torch
from onnx.reference import ReferenceEvaluator
from torch import nn

from symdex.groups import (
    C2,
    C4,
    Representation,
    SignedPerm,
    block_permutation,
    direct_sum,
    mirror_xz,
    quarter_turn_z,
    rotation_rep,
    trivial,
)
from symdex.learning.equivariant import (
    EquivariantActorModel,
    EquivariantGaussianActor,
    EquivariantLinear,
    EquivariantMLP,
    InvariantCriticModel,
    InvariantValue,
    SymmetricNormalizer,
    equivariance_error,
    hidden_rep,
    orbit_index,
)

HIDDEN = [64, 64, 64]
TOL = 1e-5
JOINT = Representation(
    C2, SignedPerm(tuple(range(22)), tuple(float(s) for s in [-1, 1, 1, -1, 1, -1, -1, -1, -1] + [1] * 13)), "joint"
)


@dataclass
class Case:
    obs: Representation
    action: Representation
    n_std_params: int


def _cases() -> dict[str, Case]:
    hands = block_permutation(C2, [1, 0], JOINT)
    agents4 = [1, 2, 3, 0]
    return {
        # Single arm: the mirror only flips signs, so every action coordinate is its own orbit.
        "c2_signs": Case(
            direct_sum([mirror_xz(), rotation_rep(mirror_xz()), JOINT, JOINT, trivial(C2, 4)]), JOINT, 22
        ),
        # Two arms swapped by the mirror: 22 left/right pairs.
        "c2_swap": Case(direct_sum([hands, mirror_xz(), rotation_rep(mirror_xz()), trivial(C2, 2)]), hands, 22),
        # Four agents cycled by a quarter turn, plus world-frame vectors: 5 four-cycles, {x, y} and {z}.
        "c4_agents": Case(
            direct_sum(
                [
                    block_permutation(C4, agents4, trivial(C4, 4)),
                    block_permutation(C4, agents4, quarter_turn_z()),
                    quarter_turn_z(),
                    rotation_rep(quarter_turn_z()),
                    trivial(C4, 2),
                ]
            ),
            direct_sum([block_permutation(C4, agents4, trivial(C4, 5)), quarter_turn_z()]),
            7,
        ),
    }


CASES = _cases()


def _obs(rep: Representation, n: int = 128, seed: int = 0) -> torch.Tensor:
    """Deliberately non-symmetric data: offsets and scales differ per coordinate."""
    g = torch.Generator().manual_seed(seed)
    scale = torch.rand(rep.dim, generator=g) * 2 + 0.2
    offset = torch.randn(rep.dim, generator=g)
    return torch.randn(n, rep.dim, generator=g) * scale + offset


def _models(case: Case, seed: int = 0) -> tuple[EquivariantGaussianActor, InvariantValue]:
    torch.manual_seed(seed)
    actor = EquivariantGaussianActor(case.obs, case.action, HIDDEN, obs_normalization=True, obs_clip=3.0)
    critic = InvariantValue(case.obs, HIDDEN, obs_normalization=True)
    for normalizer in (actor.normalizer, critic.normalizer):
        normalizer.update(_obs(case.obs, 256, seed=1))
    return actor, critic


def _adam_steps(actor: EquivariantGaussianActor, critic: InvariantValue, case: Case, steps: int = 6) -> None:
    """A random, non-symmetric regression: if anything broke the symmetry, this would exploit it."""
    g = torch.Generator().manual_seed(3)
    x = _obs(case.obs, 256, seed=2)
    target_action = torch.randn(256, case.action.dim, generator=g) * torch.linspace(0.1, 3.0, case.action.dim)
    target_value = torch.randn(256, 1, generator=g) + x[:, :1]
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=1e-2)
    for _ in range(steps):
        dist = actor.distribution(x)
        loss = -dist.log_prob(target_action).sum(-1).mean() + (critic(x) - target_value).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def _distribution_errors(actor: EquivariantGaussianActor, case: Case) -> tuple[float, float]:
    x = _obs(case.obs, 64, seed=4)
    a = torch.randn(64, case.action.dim)
    with torch.no_grad():
        dist = actor.distribution(x)
        log_prob = dist.log_prob(a).sum(-1)
        lp_err, std_err = 0.0, 0.0
        for g in case.obs.group.elements:
            dist_g = actor.distribution(case.obs.apply(g, x))
            lp_err = max(lp_err, float((dist_g.log_prob(case.action.apply(g, a)).sum(-1) - log_prob).abs().max()))
            std_err = max(std_err, float((dist_g.stddev - case.action.apply(g, dist.stddev).abs()).abs().max()))
    return lp_err, std_err


def _check_all(actor: EquivariantGaussianActor, critic: InvariantValue, case: Case) -> None:
    x = _obs(case.obs, 64, seed=5)
    value_rep = trivial(case.obs.group, 1)
    for train in (True, False):  # train mode recomputes the projection, eval mode reuses the cache
        actor.train(train)
        critic.train(train)
        assert equivariance_error(actor, case.obs, case.action, x) < TOL
        assert equivariance_error(critic, case.obs, value_rep, x) < TOL
        lp_err, std_err = _distribution_errors(actor, case)
        assert lp_err < 1e-4 and std_err == 0.0
    actor.train()
    critic.train()


@pytest.mark.parametrize("name", sorted(CASES))
def test_actor_critic_symmetry_before_and_after_training(name: str) -> None:
    case = CASES[name]
    actor, critic = _models(case)
    assert actor.log_std.numel() == case.n_std_params
    assert torch.all(actor.log_std == 0)
    _check_all(actor, critic, case)

    before = [p.detach().clone() for p in actor.parameters()]
    _adam_steps(actor, critic, case)
    assert all(not torch.equal(b, p) for b, p in zip(before, actor.parameters()))
    # Adam moves every log-std by about the same step; spread them so the tie check has teeth.
    with torch.no_grad():
        actor.log_std.copy_(torch.linspace(-1.0, 0.5, case.n_std_params))
    _check_all(actor, critic, case)
    # Not vacuous: outputs are far from zero and not constant.
    x = _obs(case.obs, 64, seed=6)
    with torch.no_grad():
        assert actor(x).std(0).min() > 1e-4
        assert critic(x).std() > 1e-3


def test_untied_std_is_caught() -> None:
    """Control for the distribution check: a per-coordinate std breaks it on a permuting representation."""
    case = CASES["c2_swap"]
    actor, _ = _models(case)
    actor._std_orbit = torch.arange(case.action.dim)
    actor.log_std = nn.Parameter(torch.linspace(-1.0, 0.5, case.action.dim))
    lp_err, std_err = _distribution_errors(actor, case)
    assert lp_err > 1e-2 and std_err > 1e-2


def test_orbits_and_hidden_widths() -> None:
    assert orbit_index(block_permutation(C2, [1, 0], trivial(C2, 2))) == [0, 1, 0, 1]
    assert orbit_index(quarter_turn_z()) == [0, 0, 1]
    assert hidden_rep(C4, 8).dim == 8
    with pytest.raises(ValueError, match="not divisible"):
        EquivariantMLP(CASES["c4_agents"].obs, CASES["c4_agents"].action, [64, 62])
    with pytest.raises(ValueError, match="not divisible"):
        InvariantValue(CASES["c2_signs"].obs, [63])


@pytest.mark.parametrize("name", sorted(CASES))
def test_linear_projection_matches_dense_reynolds(name: str) -> None:
    """The gather-based projection equals 1/|G| sum_g M_out(g) W M_in(g)^T computed with dense matrices."""
    case = CASES[name]
    layer = EquivariantLinear(case.obs, case.action)
    with torch.no_grad():
        layer.weight.normal_()
        layer.bias.normal_()
        w_eq, b_eq = layer.projected()
    w = layer.weight.detach().double().numpy()
    m_in, m_out = case.obs.matrices(), case.action.matrices()
    dense_w = np.mean([mo @ w @ mi.T for mo, mi in zip(m_out, m_in)], axis=0)
    dense_b = np.mean([mo @ layer.bias.detach().double().numpy() for mo in m_out], axis=0)
    np.testing.assert_allclose(w_eq.detach().numpy(), dense_w, atol=1e-6)
    np.testing.assert_allclose(b_eq.detach().numpy(), dense_b, atol=1e-6)
    assert np.abs(w - dense_w).max() > 0.1  # the free weight itself is not equivariant
    for mo, mi in zip(m_out, m_in):
        np.testing.assert_allclose(mo @ dense_w, dense_w @ mi, atol=1e-9)


def test_perturbed_dense_layer_is_detected() -> None:
    case = CASES["c4_agents"]
    mlp = EquivariantMLP(case.obs, case.action, HIDDEN, output_gain=1.0)
    plain = mlp.to_plain()
    x = _obs(case.obs, 64)
    assert equivariance_error(plain, case.obs, case.action, x) < TOL
    with torch.no_grad():
        plain[2].weight[3, 5] += 0.05
    assert equivariance_error(plain, case.obs, case.action, x) > 1e-3
    dense = nn.Linear(case.obs.dim, case.action.dim)
    assert equivariance_error(dense, case.obs, case.action, x) > 1e-2


def test_eval_cache_follows_parameter_changes() -> None:
    case = CASES["c2_swap"]
    layer = EquivariantLinear(case.obs, case.action)
    other = EquivariantLinear(case.obs, case.action)
    x = _obs(case.obs, 16)
    layer.eval()
    with torch.no_grad():
        layer(x)
        cached = layer._cache[1]
        layer(x)
        assert layer._cache[1] is cached  # reused, not recomputed
        layer.weight.add_(torch.randn_like(layer.weight))  # what an optimiser step does
        w, b = layer.projected()
        torch.testing.assert_close(layer(x), x @ w.T + b)
        layer.load_state_dict(other.state_dict())
        torch.testing.assert_close(layer(x), other(x))
    layer.train()
    assert layer._cache is None
    # Eval mode with autograd on must still reach the free parameters.
    layer.eval()
    layer(x).square().sum().backward()
    assert layer.weight.grad is not None and layer.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("name", sorted(CASES))
def test_normalizer_statistics_and_equivariance(name: str) -> None:
    rep = CASES[name].obs
    norm = SymmetricNormalizer(rep, clip=2.0)
    batches = [_obs(rep, 100, seed=s) for s in range(3)]
    for b in batches:
        norm.update(b)
    # Reference: plain statistics of all data stacked with all its group images.
    stacked = torch.cat([rep.apply(g, b) for b in batches for g in rep.group.elements]).double()
    torch.testing.assert_close(norm.mean.double(), stacked.mean(0), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(norm.std.double(), stacked.std(0, unbiased=False), atol=1e-5, rtol=1e-5)
    assert norm.count == stacked.shape[0]
    # Invariance of the statistics holds exactly, not just to tolerance.
    for g in rep.group.elements:
        assert torch.equal(rep.apply(g, norm.mean), norm.mean)
        assert torch.equal(rep.apply(g, norm.std).abs(), norm.std)
    assert (norm.mean == 0).any() and (norm.mean != 0).any()
    x = _obs(rep, 64, seed=9) * 3
    assert equivariance_error(norm, rep, rep, x) == 0.0
    y = norm(x)
    assert y.abs().max() == 2.0  # clipping is active on this data
    assert ((y - (x - norm.mean) / (norm.std + norm.eps)).abs() < 1e-6).logical_or(y.abs() == 2.0).all()

    restored = SymmetricNormalizer(rep, clip=2.0)
    restored.load_state_dict(norm.state_dict())
    assert set(norm.state_dict()) == {"count", "orbit_mean", "orbit_var"}
    assert torch.equal(restored(x), y)


def test_normalizer_would_break_equivariance_without_symmetric_stats() -> None:
    """Control: per-coordinate statistics of the raw batch (what a stock normaliser keeps) are not equivariant."""
    rep = CASES["c2_swap"].obs
    x = _obs(rep, 200)
    mean, std = x.mean(0), x.std(0)
    assert equivariance_error(lambda v: (v - mean) / std, rep, rep, x) > 0.1


@pytest.mark.parametrize("name", sorted(CASES))
def test_plain_export_matches(name: str, tmp_path) -> None:
    case = CASES[name]
    actor, critic = _models(case)
    _adam_steps(actor, critic, case, steps=2)
    actor.eval()
    critic.eval()
    x = _obs(case.obs, 32, seed=7) * 2
    allowed = (nn.Linear, nn.ELU, nn.Hardtanh)
    for model, out_name in ((actor, "actions"), (critic, "value")):
        plain = model.to_plain()
        assert isinstance(plain, nn.Sequential)
        assert all(isinstance(m, allowed) or type(m).__name__ == "_Standardize" for m in plain)
        assert not any(isinstance(m, EquivariantLinear) for m in plain.modules())
        with torch.no_grad():
            reference = model(x)
            torch.testing.assert_close(plain(x), reference, atol=1e-6, rtol=0)
            torch.testing.assert_close(torch.jit.script(plain)(x), reference, atol=1e-6, rtol=0)
            torch.testing.assert_close(torch.jit.trace(plain, x[:1])(x), reference, atol=1e-6, rtol=0)
        path = tmp_path / f"{out_name}.onnx"
        batch = ({0: torch.export.Dim("batch")},)
        torch.onnx.export(
            plain, (x[:2],), str(path), input_names=["obs"], output_names=[out_name], dynamic_shapes=batch
        )
        result = ReferenceEvaluator(onnx.load(str(path))).run(None, {"obs": x.numpy()})[0]
        np.testing.assert_allclose(result, reference.numpy(), atol=1e-5, rtol=0)
    # The critic had no clip: its plain form is standardise + MLP only.
    assert sum(isinstance(m, nn.Hardtanh) for m in critic.to_plain()) == 0
    assert sum(isinstance(m, nn.Hardtanh) for m in actor.to_plain()) == 1


def test_rsl_rl_ppo_uses_adapters(tmp_path) -> None:
    from rsl_rl.algorithms import PPO
    from tensordict import TensorDict

    case = CASES["c2_swap"]
    n_envs, n_steps = 32, 8
    split = case.obs.dim - 2

    class Env:
        num_envs = n_envs
        num_actions = case.action.dim

    def observe() -> TensorDict:
        x = _obs(case.obs, n_envs, seed=int(torch.randint(0, 10**6, ())))
        return TensorDict({"policy": x[:, :split], "extra": x[:, split:]}, batch_size=[n_envs])

    common = {"hidden_dims": [32, 32], "obs_normalization": True}
    cfg = {
        "algorithm": {"class_name": "PPO", "num_learning_epochs": 2, "num_mini_batches": 2},
        "actor": {
            "class_name": "symdex.learning.equivariant:EquivariantActorModel",
            "obs_rep": case.obs,
            "action_rep": case.action,
            "obs_clip": 5.0,
            **common,
        },
        "critic": {"class_name": "symdex.learning.equivariant:InvariantCriticModel", "obs_rep": case.obs, **common},
        "obs_groups": {"actor": ["policy", "extra"], "critic": ["policy", "extra"]},
        "num_steps_per_env": n_steps,
        "multi_gpu": None,
    }
    torch.manual_seed(0)
    obs = observe()
    alg = PPO.construct_algorithm(obs, Env(), cfg, "cpu")
    assert isinstance(alg.actor, EquivariantActorModel) and isinstance(alg.critic, InvariantCriticModel)
    alg.train_mode()
    before = [p.detach().clone() for p in alg.actor.parameters()]
    for _ in range(2):
        with torch.inference_mode():
            for _ in range(n_steps):
                alg.act(obs)
                obs = observe()
                dones = torch.rand(n_envs) < 0.1
                alg.process_env_step(obs, torch.randn(n_envs), dones, {"time_outs": torch.zeros(n_envs)})
            alg.compute_returns(obs)
        losses = alg.update()
        assert all(np.isfinite(v) for v in losses.values())
    assert all(not torch.equal(b, p) for b, p in zip(before, alg.actor.parameters()))
    assert alg.actor.net.normalizer.count == 2 * n_envs * n_steps * 2  # two updates of the doubled storage

    x = _obs(case.obs, 64, seed=8)
    assert equivariance_error(alg.actor.net, case.obs, case.action, x) < TOL
    assert equivariance_error(alg.critic.net, case.obs, trivial(C2, 1), x) < TOL
    # The interface PPO uses for its ratio, entropy and KL terms.
    td = TensorDict({"policy": x[:, :split], "extra": x[:, split:]}, batch_size=[64])
    actions = alg.actor(td, stochastic_output=True)
    assert actions.shape == (64, case.action.dim)
    assert alg.actor.get_output_log_prob(actions).shape == (64,)
    assert alg.actor.output_entropy.shape == (64,)
    mean, std = alg.actor.output_distribution_params
    torch.testing.assert_close(mean, alg.actor(td))
    assert torch.all(alg.actor.get_kl_divergence((mean, std), (mean, std)) == 0)

    # Runner-style exports and checkpoint round trip.
    policy = torch.jit.script(alg.get_policy().as_jit())
    policy.reset()
    alg.eval_mode()
    with torch.no_grad():
        torch.testing.assert_close(policy(x), alg.actor(td), atol=1e-6, rtol=0)
    fresh = PPO.construct_algorithm(obs, Env(), cfg, "cpu")
    fresh.load(alg.save(), None, strict=True)
    fresh.eval_mode()
    with torch.no_grad():
        assert torch.equal(fresh.actor(td), alg.actor(td))
        assert torch.equal(fresh.critic(td), alg.critic(td))
