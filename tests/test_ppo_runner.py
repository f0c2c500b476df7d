"""The runner with SYMDEX's PPO learners (one per subtask) on the toy symmetric environment (CPU)."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import math
import os

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from symdex.groups import C2, trivial
from symdex.kernels.randomization import MAX_STAGE
from symdex.learning import checkpoint
from symdex.learning.checkpoint import CheckpointError
from symdex.learning.curriculum import CurriculumConfig, CurriculumManager
from symdex.learning.equivariant import SymmetricNormalizer, equivariance_error
from symdex.learning.learner import Episodes
from symdex.learning.models import ActorCritic, equivariant_actor_critic, mlp_actor_critic
from symdex.learning.ppo import (
    NO_WORLD,
    FiniteGuard,
    NonFiniteError,
    PPOConfig,
    SubtaskPPO,
    _match_run,
    _parameters_changed,
    adapted_lr,
    ppo_learners,
)
from symdex.learning.runner import (
    Runner,
    RunnerConfig,
    TensorBoardLogWriter,
    lowest_overloaded_world,
    scatter_subtask_actions,
)
from symdex.learning.storage import SubtaskRolloutStorage
from symdex.learning.vec_env import SubtaskSpec
from tests.toy_envs import NonFiniteReachEnv, ToyReachEnv

SMALL = mlp_actor_critic((32, 32))
SMALL_EQUIVARIANT = equivariant_actor_critic((32, 32), obs_normalization=True)


def small_config(**overrides) -> RunnerConfig:
    base = dict(
        num_steps_per_env=8,
        ppo=PPOConfig(num_learning_epochs=2, num_mini_batches=4),
        curriculum=CurriculumConfig(enabled=False),
        eval_interval=0,
    )
    base.update(overrides)
    return RunnerConfig(**base)


# The paper's PPO settings (boxLift's entropy 0), on 64 worlds with a 16-step horizon.
LEARNING = RunnerConfig(
    num_steps_per_env=16, ppo=PPOConfig(entropy_coef=0.0), curriculum=CurriculumConfig(enabled=False), eval_interval=0
)


def test_learns_toy_problem_from_both_sides():
    env = ToyReachEnv(num_envs=64, seed=0)
    runner = Runner(env, ppo_learners(mlp_actor_critic((64, 64))), LEARNING)
    before = runner.evaluate(30)
    assert before.success_rate < 0.3
    for _ in range(4):  # at most 20 iterations
        runner.learn(5)
        result = runner.evaluate(30)
        if result.success["original"] >= 0.9 and result.success["mirrored"] >= 0.9:
            break
    assert result.success["original"] >= 0.9 and result.success["mirrored"] >= 0.9, result
    assert result.episodes["original"] > 0 and result.episodes["mirrored"] > 0
    assert result.episodes["original"] + result.episodes["mirrored"] + result.num_unfinished == env.num_envs


def test_equivariant_models_learn_and_stay_equivariant():
    env = ToyReachEnv(num_envs=64, seed=0)
    runner = Runner(env, ppo_learners(equivariant_actor_critic((64, 64), obs_normalization=True)), LEARNING)
    runner.learn(10)
    result = runner.evaluate(30)
    assert result.success["original"] >= 0.9 and result.success["mirrored"] >= 0.9, result
    obs = env.get_observations()
    for spec in env.subtasks:
        alg = runner.algorithms[spec.name]
        # Rollouts run under inference mode, where the equivariant layers reuse cached projected
        # weights; they must have followed the optimiser's updates.
        with torch.inference_mode():
            acted = alg.act_inference(obs[spec.name])
        assert torch.allclose(acted, alg.actor(obs[spec.name]["policy"]), atol=1e-6)
        assert isinstance(alg.actor.normalizer, SymmetricNormalizer)
        assert int(alg.actor.normalizer.count) == 10 * 16 * 64 * C2.order  # updated after every iteration
        x = torch.randn(128, spec.obs_dim)
        assert equivariance_error(alg.actor, spec.obs_rep, spec.action_rep, x) < 1e-5
        xc = torch.randn(128, spec.critic_obs_dim)
        assert equivariance_error(alg.critic, spec.critic_obs_rep, trivial(C2, 1), xc) < 1e-5


class _ZeroMeanActor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.log_std = nn.Parameter(torch.zeros(1))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(obs)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self(obs), self.log_std.exp().expand_as(obs))


class _FirstFeatureCritic(nn.Module):
    """V(x) = x[0]: values are set through the observations."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.scale * obs[:, :1]


def _obs(x: float) -> TensorDict:
    return TensorDict({"policy": torch.tensor([[x]]), "critic": torch.tensor([[x]])}, [1])


@pytest.mark.parametrize(
    "mode, bootstrapped_r1",
    [
        ("final observation", 0.5 + 0.99 * 11.0),  # timeout: V(final obs) = 11
        ("fallback", 0.5 + 0.99 * 3.0),  # timeout without final obs: V(s_1) = 3, as rsl_rl
        ("terminal", 0.5),  # a real terminal state is not bootstrapped
    ],
)
def test_timeout_bootstrap_three_steps(mode: str, bootstrapped_r1: float):
    # Values V(s_0..s_2) = 2, 3, 5 and V(s_3) = 7; rewards 1, 0.5, -1; the episode ends after step 1
    # and s_2 is the first state of the next episode.
    rep = trivial(C2, 1)
    spec = SubtaskSpec("s", 1, 1, 1, rep, rep, rep)
    storage = SubtaskRolloutStorage(1, 3, _obs(0.0), 1, "cpu")
    models = ActorCritic(_ZeroMeanActor(), _FirstFeatureCritic())
    ppo = SubtaskPPO(spec, models, PPOConfig(normalize_value=False), storage, "cpu")
    timeout = mode != "terminal"
    final = _obs(11.0) if mode == "final observation" else None
    for x, reward, done, time_out in ((2.0, 1.0, False, False), (3.0, 0.5, True, timeout), (5.0, -1.0, False, False)):
        ppo.act(_obs(x))
        ppo.process_env_step(torch.tensor([reward]), torch.tensor([done]), torch.tensor([time_out]), final)
    ppo.finish_rollout(_obs(7.0), Episodes((1,), (0,)))

    gamma, lam = 0.99, 0.95
    a2 = -1.0 + gamma * 7.0 - 5.0
    a1 = bootstrapped_r1 - 3.0  # done: nothing flows back from s_2
    a0 = (1.0 + gamma * 3.0 - 2.0) + gamma * lam * a1
    assert storage.rewards[:, 0, 0].tolist() == pytest.approx([1.0, bootstrapped_r1, -1.0])
    assert storage.advantages[:, 0, 0].tolist() == pytest.approx([a0, a1, a2])
    assert storage.returns[:, 0, 0].tolist() == pytest.approx([a0 + 2.0, a1 + 3.0, a2 + 5.0])


def test_scatter_places_each_subtask_on_its_arm():
    fetch = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    home = -fetch
    subtask_agent = torch.tensor([[0, 1], [1, 0], [1, 0]])
    joint = scatter_subtask_actions([fetch, home], subtask_agent, num_agents=2)
    expected = torch.tensor([[1.0, 2.0, -1.0, -2.0], [-3.0, -4.0, 3.0, 4.0], [-5.0, -6.0, 5.0, 6.0]])
    assert torch.equal(joint, expected)
    assert int(lowest_overloaded_world(subtask_agent, num_agents=2)) == NO_WORLD
    assert int(lowest_overloaded_world(torch.tensor([[0, 1], [1, 1], [0, 0]]), num_agents=2)) == 1


class _OverloadingEnv(ToyReachEnv):
    """Assigns both subtasks to arm 1 in world 6 from the second step on."""

    steps = 0

    @property
    def subtask_agent(self) -> torch.Tensor:
        agents = super().subtask_agent
        if self.steps > 0:
            agents[6] = 1
        return agents

    def step(self, actions: torch.Tensor):
        self.steps += 1
        return super().step(actions)


def test_an_evaluation_shorter_than_an_episode_is_rejected():
    """It would count only the episodes that end early, so its success rate would be biased upwards."""
    env = ToyReachEnv(num_envs=8, max_episode_length=30)
    with pytest.raises(ValueError, match=r"eval_steps \(29\) must cover an episode \(30 steps\)"):
        Runner(env, ppo_learners(SMALL), small_config(eval_interval=1, eval_steps=29))
    Runner(env, ppo_learners(SMALL), small_config(eval_interval=0, eval_steps=29))  # no evaluation in learn()


def test_a_batch_that_cannot_be_split_into_minibatches_is_rejected():
    """The train CLI reports these in one line (--set runner.ppo.num_mini_batches=0 once ended in a
    ZeroDivisionError): no steps or no minibatches by the configs' ranges, more minibatches than
    pairs of samples by the learners."""
    env = ToyReachEnv(num_envs=4)
    with pytest.raises(ValueError, match=r"RunnerConfig.num_steps_per_env must be >= 1, got 0"):
        small_config(num_steps_per_env=0)
    for minibatches in (0, -1):
        with pytest.raises(ValueError, match=fr"PPOConfig.num_mini_batches must be >= 1, got {minibatches}"):
            PPOConfig(num_mini_batches=minibatches)
    with pytest.raises(ValueError, match=r"4 worlds x 4 steps cannot be split into 9 minibatches of at least 2"):
        Runner(env, ppo_learners(SMALL), small_config(num_steps_per_env=4, ppo=PPOConfig(num_mini_batches=9)))
    Runner(env, ppo_learners(SMALL), small_config(num_steps_per_env=4, ppo=PPOConfig(num_mini_batches=8)))


def test_rollout_raises_on_two_subtasks_for_one_arm():
    runner = Runner(_OverloadingEnv(num_envs=8), ppo_learners(SMALL), small_config())
    with pytest.raises(ValueError, match="two subtasks to one arm in world 6"):
        runner.learn(1)


class _ReusedBufferEnv(ToyReachEnv):
    """Hands out one observation buffer and rewrites it in place each step (breaks the contract)."""

    def get_observations(self) -> TensorDict:
        fresh = super().get_observations()
        if not hasattr(self, "_buffer"):
            self._buffer = fresh
        else:
            self._buffer.update_(fresh)
        return self._buffer


@pytest.mark.parametrize("factory,precision", [(SMALL, "highest"), (SMALL_EQUIVARIANT, "highest"), (SMALL, "high")],
                         ids=["mlp", "equivariant", "mlp-tf32"])
def test_an_env_that_rewrites_handed_out_observations_is_refused(factory, precision):
    """The shifted observations move the means by 0.041 (MLP) and 0.002 (equivariant) here: over
    the full-precision tolerance, and the MLP's over TF32's too, which a fresh equivariant policy's
    small steps stay under."""
    previous = torch.get_float32_matmul_precision()
    try:
        runner = Runner(_ReusedBufferEnv(num_envs=8, seed=0), ppo_learners(factory),
                        small_config(matmul_precision=precision))
        _refused_untouched(runner)
    finally:
        torch.set_float32_matmul_precision(previous)
    # The same env with copies trains.
    Runner(ToyReachEnv(num_envs=8, seed=0), ppo_learners(factory), small_config()).learn(1)


def _refused_untouched(runner: Runner) -> None:
    before = [p.clone() for alg in runner.algorithms.values() for p in alg.actor.parameters()]
    with pytest.raises(ValueError, match="observations changed after the actions were drawn"):
        runner.learn(1)
    after = [p for alg in runner.algorithms.values() for p in alg.actor.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(before, after)) and runner.iteration == 0
    assert all(alg.storage.step == 0 for alg in runner.algorithms.values())


class _RecordingEnv(ToyReachEnv):
    def __init__(self, **kwargs) -> None:
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []
        super().__init__(**kwargs)

    def step(self, actions: torch.Tensor):
        self.calls.append((self.subtask_agent.clone(), actions.clone()))
        return super().step(actions)


def test_rollout_actions_follow_subtask_agent():
    env = _RecordingEnv(num_envs=16, max_episode_length=3, seed=1)
    runner = Runner(env, ppo_learners(SMALL), small_config())
    runner._rollout()  # keeps the storage filled (update() would clear it)
    assert len(env.calls) == 8
    both = set()
    for step, (subtask_agent, joint) in enumerate(env.calls):
        per_arm = joint.view(16, 2, 2)
        for k, name in enumerate(runner.algorithms):
            stored = runner.algorithms[name].storage.actions[step]
            assert torch.equal(per_arm[torch.arange(16), subtask_agent[:, k]], stored)
        both.update(subtask_agent[:, 0].tolist())
    assert both == {0, 1}  # both arms fetched at some point (mirrored and original worlds)


def test_episode_lengths_start_spread_and_respread_after_evaluation():
    """Worlds do not all time out on one step: lengths start uniform in [0, max), and again after
    an evaluation (which resets every world)."""
    env = ToyReachEnv(num_envs=64, max_episode_length=30)
    runner = Runner(env, ppo_learners(SMALL), small_config(num_steps_per_env=30, eval_interval=1, eval_steps=30))
    lengths = env.episode_length_buf.clone()
    assert 0 <= int(lengths.min()) and int(lengths.max()) < 30 and lengths.unique().numel() > 15
    runner._rollout()
    done_steps = runner.algorithms["fetch"].storage.dones.squeeze(-1).any(dim=1)
    assert int(done_steps.sum()) > 15  # episodes end on many different steps of the rollout
    for alg in runner.algorithms.values():
        alg.storage.clear()
    runner.learn(1)
    assert env.episode_length_buf.unique().numel() > 15
    synchronized = ToyReachEnv(num_envs=64, max_episode_length=30)
    Runner(synchronized, ppo_learners(SMALL), small_config(random_episode_lengths=False))
    assert bool(synchronized.episode_length_buf.eq(0).all())


class _StageRecorder:
    def __init__(self) -> None:
        self.stages: list[int] = []

    def set_curriculum_stage(self, stage: int) -> None:
        self.stages.append(stage)


def test_curriculum_advances_exactly_when_it_should():
    """From the env's stage up to the last one (MAX_STAGE, the env's randomisation's): here from two
    below it."""
    env = _StageRecorder()
    first = MAX_STAGE - 2
    cur = CurriculumManager(CurriculumConfig(update_freq=3, threshold=0.7, window=10), stage=first)
    cur.record(torch.tensor([False] * 3 + [True] * 7))  # rate 0.7: not above the threshold
    assert [cur.on_iteration_end(i, env) for i in (1, 2, 3)] == [False, False, False]
    cur.record(torch.tensor([True]))  # the window keeps the last 10 (one False drops out): rate 0.8
    assert not cur.on_iteration_end(4, env)  # not a multiple of update_freq
    assert cur.on_iteration_end(6, env) and cur.stage == first + 1 and env.stages == [first + 1]
    cur.record(torch.ones(9, dtype=torch.bool))  # window emptied on advancing: 9 < 10 episodes
    assert not cur.on_iteration_end(9, env)
    cur.record(torch.ones(1, dtype=torch.bool))
    saved = cur.state_dict()
    assert cur.on_iteration_end(12, env) and env.stages == [first + 1, MAX_STAGE]
    cur.record(torch.ones(10, dtype=torch.bool))
    assert not cur.on_iteration_end(15, env) and cur.stage == MAX_STAGE  # the last stage
    restored = CurriculumManager(cur.cfg)
    restored.load_state_dict(saved)
    assert restored.stage == first + 1 and restored.success_rate == 1.0
    assert restored.on_iteration_end(12, env) and restored.stage == MAX_STAGE
    with pytest.raises(ValueError, match=f"outside 0..{MAX_STAGE}"):
        restored.load_state_dict({**saved, "stage": MAX_STAGE + 1})


def _resume_config() -> RunnerConfig:
    # Adaptive lr, an evaluation after the resume point and curriculum advances all have to survive;
    # threshold -1 advances whenever the window is full, so the stage moves at iterations 2 and 4.
    return small_config(
        ppo=PPOConfig(num_learning_epochs=2, num_mini_batches=4, schedule="adaptive"),
        curriculum=CurriculumConfig(update_freq=2, threshold=-1.0, window=5),
        eval_interval=3,
        eval_steps=10,
        seed=7,
    )


def _snapshot(runner: Runner) -> dict[str, torch.Tensor]:
    out = {}
    for name, alg in runner.algorithms.items():
        for part, module in (("actor", alg.actor), ("critic", alg.critic)):
            out.update({f"{name}.{part}.{k}": v for k, v in module.state_dict().items()})
        out[f"{name}.value_norm"] = alg.value_normalizer._mean.clone()
        out[f"{name}.actor_lr"] = torch.tensor(alg.actor_optimizer.param_groups[0]["lr"])
        exp_avg = [s["exp_avg"] for s in alg.actor_optimizer.state.values()]
        out[f"{name}.adam"] = torch.cat([e.flatten() for e in exp_avg])
    out.update({f"env.{k}": v for k, v in runner.env.state_dict().items() if isinstance(v, torch.Tensor)})
    out["stage"] = torch.tensor(runner.curriculum.stage)
    out["rng"] = torch.rand(3)
    return out


@pytest.mark.parametrize("factory", [SMALL, SMALL_EQUIVARIANT], ids=["mlp", "equivariant"])
def test_checkpoint_resume_equals_uninterrupted(tmp_path, factory):
    straight = Runner(ToyReachEnv(num_envs=16, max_episode_length=6, seed=3), ppo_learners(factory), _resume_config())
    straight.learn(4)
    expected = _snapshot(straight)

    first = Runner(ToyReachEnv(num_envs=16, max_episode_length=6, seed=3), ppo_learners(factory), _resume_config())
    first.learn(2)
    path = str(tmp_path / "ckpt.pt")
    first.save(path)
    assert os.listdir(tmp_path) == ["ckpt.pt"]  # the temporary file was renamed, none left behind
    resumed = Runner(ToyReachEnv(num_envs=16, max_episode_length=6, seed=99), ppo_learners(factory), _resume_config())
    resumed.load(path)
    assert resumed.iteration == 2
    resumed.learn(2)
    got = _snapshot(resumed)

    assert expected["stage"] == 2  # the curriculum moved, so its restored state mattered
    assert got.keys() == expected.keys()
    for key in expected:
        assert torch.equal(got[key], expected[key]), key


def _graphed_act_config() -> RunnerConfig:
    config = _resume_config()
    return dataclasses.replace(config, ppo=dataclasses.replace(config.ppo, cuda_graph_act=True))


def test_sampling_from_fixed_buffers_trains_exactly_as_sampling_eagerly():
    """PPOConfig.cuda_graph_act on the CPU: the rollout step's fixed input and output buffers (what
    its CUDA graph reads and writes), with the outputs reused by every step, change nothing."""
    snapshots = []
    for config in (_resume_config(), _graphed_act_config()):  # one after the other: the runner seeds torch
        runner = Runner(ToyReachEnv(num_envs=16, max_episode_length=6, seed=3), ppo_learners(SMALL_EQUIVARIANT), config)
        runner.learn(4)
        snapshots.append(_snapshot(runner))
    eager, fixed = snapshots
    for key in eager:
        assert torch.equal(fixed[key], eager[key]), key


_NEEDS_CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="the rollout step's CUDA graph needs a GPU")


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=_NEEDS_CUDA)])
def test_every_stored_step_holds_the_current_networks_outputs_for_its_own_observations(device, tmp_path):
    """Rollouts after updates and after a checkpoint's load: each stored transition's value,
    mean, std and log-probability are the networks' as they are for that rollout, of that step's
    observation and action. On CUDA the steps are replayed from a graph recorded at each rollout's
    first step, which would hold the weights, projections or value statistics of an earlier one if
    it were not recorded again."""
    runner = Runner(ToyReachEnv(num_envs=16, max_episode_length=6, seed=3, device=device),
                    ppo_learners(SMALL_EQUIVARIANT), _graphed_act_config())
    other = Runner(ToyReachEnv(num_envs=16, max_episode_length=6, seed=5, device=device),
                   ppo_learners(SMALL_EQUIVARIANT), _graphed_act_config())
    other.learn(3)
    other.save(str(tmp_path / "other.pt"))
    checked = 0
    for iteration in range(5):
        if iteration == 3:
            runner.load(str(tmp_path / "other.pt"))  # other weights and value statistics
        runner._rollout()
        for alg in runner.algorithms.values():
            st = alg.storage
            with torch.inference_mode():
                obs = st.observations.flatten(0, 1)
                dist = alg.actor.distribution(obs["policy"])
                values = alg.value(obs["critic"])
            actions = st.actions.flatten(0, 1)
            torch.testing.assert_close(st.values.flatten(0, 1), values, rtol=1e-5, atol=1e-5)
            mean, std = (p.flatten(0, 1) for p in st.distribution_params)
            torch.testing.assert_close(mean, dist.mean, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(std, dist.stddev, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(st.actions_log_prob.flatten(0, 1).squeeze(-1),
                                       dist.log_prob(actions).sum(-1), rtol=1e-5, atol=1e-5)
            # A replayed graph draws anew: no two steps' standardised noise alike.
            noise = ((actions - mean) / std).reshape(st.num_transitions_per_env, -1)
            assert torch.cdist(noise, noise).add(torch.eye(len(noise), device=device)).min() > 0.1
            checked += 1
        for alg in runner.algorithms.values():
            alg.update()
    assert checked == 5 * len(runner.algorithms)
    recorded = 4 if device == "cuda" else 0  # every rollout after the first, from its graphs
    assert all((alg._act_graph.recorded, alg._process_graph.recorded) == (recorded, recorded)
               for alg in runner.algorithms.values())


@_NEEDS_CUDA
def test_rollout_work_that_waits_for_the_host_is_left_eager_with_a_warning():
    """A value function that reads a number back to the host cannot be recorded: found by the
    warm-up before any capture (a failed capture that drew random numbers would leave torch's CUDA
    generator unusable), and the rollout runs eagerly, storing the same outputs."""
    runner = Runner(ToyReachEnv(num_envs=16, max_episode_length=6, seed=3, device="cuda"),
                    ppo_learners(SMALL_EQUIVARIANT), _graphed_act_config())
    for alg in runner.algorithms.values():
        def waiting_value(critic_obs, value=alg.value):
            out = value(critic_obs)
            float(out.sum())
            return out
        alg.value = waiting_value
    with pytest.warns(RuntimeWarning, match="waits for the host"):
        runner.learn(2)  # the second rollout's first step would record
    runner._rollout()
    for alg in runner.algorithms.values():
        assert alg._act_graph.recorded == 0
        with torch.inference_mode():
            values = alg.value(alg.storage.observations.flatten(0, 1)["critic"])
        torch.testing.assert_close(alg.storage.values.flatten(0, 1), values, rtol=1e-5, atol=1e-5)


def test_bad_checkpoints_raise_clear_errors(tmp_path):
    runner = Runner(ToyReachEnv(num_envs=8, seed=0), ppo_learners(SMALL), small_config())
    runner.learn(1)
    path = tmp_path / "ckpt.pt"
    runner.save(str(path))
    good = path.read_bytes()

    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF
    (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
    (tmp_path / "truncated.pt").write_bytes(good[: len(good) - 100])
    (tmp_path / "garbage.pt").write_bytes(b"definitely not a checkpoint")
    fresh = Runner(ToyReachEnv(num_envs=8, seed=0), ppo_learners(SMALL), small_config())
    for name, message in (
        ("flipped.pt", "corrupt"),
        ("truncated.pt", "corrupt"),
        ("garbage.pt", "not a SYMDEX checkpoint"),
        ("missing.pt", "cannot read"),
    ):
        with pytest.raises(CheckpointError, match=message):
            fresh.load(str(tmp_path / name))

    # Well-formed files (valid checksum) whose content is not a usable checkpoint.
    for name, payload, message in (
        ("future.pt", {"format_version": 2}, "format version 2"),
        ("partial.pt", {"format_version": 1}, "incomplete or inconsistent"),
    ):
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        data = buffer.getvalue()
        header = checkpoint.MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n"
        (tmp_path / name).write_bytes(header + data)
        with pytest.raises(CheckpointError, match=message):
            fresh.load(str(tmp_path / name))

    # A checkpoint from before a setting existed loads, with a warning, and the run's value applies.
    payload = checkpoint.read_checkpoint(str(path))
    del payload["config"]["random_episode_lengths"], payload["config"]["ppo"]["cuda_graph"]
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    (tmp_path / "older.pt").write_bytes(checkpoint.MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n" + data)
    with pytest.warns(UserWarning, match=r"settings \['ppo.cuda_graph', 'random_episode_lengths'\]|"
                                         r"settings \['random_episode_lengths', 'ppo.cuda_graph'\]"):
        fresh.load(str(tmp_path / "older.pt"))
    assert fresh.iteration == 1
    # From before the stage count was the env's alone and before learners other than PPO's: a saved
    # curriculum.max_stage at that count loads, every iteration counts as an update of 8 steps.
    for max_stage in (MAX_STAGE, 7):
        payload = checkpoint.read_checkpoint(str(path))
        payload["config"]["curriculum"]["max_stage"] = max_stage
        del payload["policy_updates"], payload["env_steps"]
        checkpoint.write_checksummed(str(tmp_path / "before_learners.pt"), payload)
        if max_stage != MAX_STAGE:
            with pytest.raises(CheckpointError, match=r"sets curriculum.max_stage = 7, which is no longer a setting "
                                                      rf"\(fixed at {MAX_STAGE}\)"):
                fresh.load(str(tmp_path / "before_learners.pt"))
            continue
        fresh.load(str(tmp_path / "before_learners.pt"))
        assert (fresh.iteration, fresh.policy_updates, fresh.env_steps) == (1, 1, 8 * 8)
    # A per-subtask override is data, not a new setting: its absence from the checkpoint is a difference.
    overriding = small_config(subtask_ppo={"fetch": PPOConfig(num_learning_epochs=2, num_mini_batches=4,
                                                               clip_param=0.3)})
    with pytest.raises(CheckpointError, match="subtask_ppo.fetch"):
        Runner(ToyReachEnv(num_envs=8), ppo_learners(SMALL), overriding).load(str(path))

    other_config = Runner(ToyReachEnv(num_envs=8), ppo_learners(SMALL), small_config(num_steps_per_env=4))
    with pytest.raises(CheckpointError, match="num_steps_per_env"):
        other_config.load(str(path))
    other_envs = Runner(ToyReachEnv(num_envs=4), ppo_learners(SMALL), small_config())
    with pytest.raises(CheckpointError, match="num_envs"):
        other_envs.load(str(path))
    other_model = Runner(ToyReachEnv(num_envs=8), ppo_learners(mlp_actor_critic((16,))), small_config())
    with pytest.raises(CheckpointError, match="subtask 'fetch' does not load"):
        other_model.load(str(path))


@pytest.mark.parametrize(
    "target, message",
    [
        ("reward", "reward for subtask 'home', first in world 5"),
        ("obs", "critic obs for subtask 'fetch', first in world 7"),
    ],
)
def test_non_finite_input_names_subtask_term_and_world(target: str, message: str):
    worlds = [5, 9] if target == "reward" else [12, 7]
    runner = Runner(NonFiniteReachEnv(target, worlds, num_envs=16), ppo_learners(SMALL), small_config())
    with pytest.raises(NonFiniteError, match=message):
        runner.learn(1)
    runner.learn(1)  # the bad rollout was dropped: a caller that handles the error can train on
    assert runner.iteration == 1


def test_finite_guard_reports_the_first_bad_record_and_its_lowest_world():
    # Mini-batch samples come shuffled: a record names the lowest world among its bad samples.
    guard = FiniteGuard()
    worlds = torch.tensor([4, 11, 2, 9])
    guard.record("fetch", {"surrogate loss": torch.zeros(4), "value loss": torch.zeros(4)}, worlds)
    guard.raise_if_any()  # nothing bad yet
    value_loss = torch.tensor([0.0, math.nan, 1.0, math.inf])
    guard.record("fetch", {"surrogate loss": torch.zeros(4), "value loss": value_loss}, worlds)
    # A later record is ignored: once a NaN reached the networks it is everywhere.
    guard.record("home", {"reward": torch.full((4,), math.nan)})
    with pytest.raises(NonFiniteError, match="value loss for subtask 'fetch', first in world 9"):
        guard.raise_if_any()
    guard.raise_if_any()  # raising forgets what was recorded
    guard.record("home", {"reward": torch.tensor([0.0, 0.0, math.inf, math.nan])})
    with pytest.raises(NonFiniteError, match="reward for subtask 'home', first in world 2"):
        guard.raise_if_any()


def _training_state(alg: SubtaskPPO) -> list[torch.Tensor]:
    optimizer_state = [v for opt in (alg.actor_optimizer, alg.critic_optimizer) for s in opt.state.values()
                       for v in s.values() if torch.is_tensor(v)]
    lrs = [torch.as_tensor(g["lr"]) for opt in (alg.actor_optimizer, alg.critic_optimizer) for g in opt.param_groups]
    value_stats = [alg.value_normalizer._mean, alg.value_normalizer._var, alg.value_normalizer._std]
    return [t.detach().clone() for t in (*alg.actor.parameters(), *alg.critic.parameters(), *optimizer_state, *lrs,
                                         *value_stats)]


@pytest.mark.parametrize("previous_updates", [0, 1])
def test_non_finite_loss_restores_the_models(previous_updates: int):
    """A NaN loss surfaces after the epochs; networks, optimisers, the adapted learning rate and the
    value statistics are as before that update."""
    adaptive = PPOConfig(num_learning_epochs=2, num_mini_batches=4, schedule="adaptive")
    runner = Runner(ToyReachEnv(num_envs=16), ppo_learners(SMALL_EQUIVARIANT), small_config(ppo=adaptive))
    runner.learn(previous_updates)
    runner._rollout()
    alg = runner.algorithms["home"]
    before = _training_state(alg)
    alg.storage.actions_log_prob = alg.storage.actions_log_prob.clone()
    alg.storage.actions_log_prob[3, 11] = math.nan  # one sample of world 11: its ratio is NaN
    with pytest.raises(NonFiniteError, match="surrogate loss for subtask 'home', first in world 11"):
        alg.update()
    after = _training_state(alg)
    assert len(after) == len(before)
    assert all(torch.equal(b, a) for b, a in zip(before, after))
    runner.algorithms["fetch"].storage.clear()  # its update was not run here
    runner.learn(1)  # the runner trains on from the restored state
    assert all(torch.isfinite(p).all() for p in alg.actor.parameters())


def test_bounds_loss_pulls_saturated_means_back():
    """With the bounds loss, an update moves action means that sit far outside the clip towards it;
    without it, the surrogate alone leaves them out there."""
    means = {}
    for coef in (0.0, 1.0):
        # A large learning rate: Adam moves each parameter by about lr per step whatever the loss scale.
        config = small_config(ppo=PPOConfig(num_learning_epochs=4, num_mini_batches=2, entropy_coef=0.0,
                                            actor_lr=0.05, bounds_loss_coef=coef))
        runner = Runner(ToyReachEnv(num_envs=16), ppo_learners(SMALL), config)
        actor = runner.algorithms["fetch"].actor
        with torch.no_grad():
            actor.mlp[-1].bias.fill_(5.0)  # every mean saturated at +5
        runner._rollout()
        obs = runner.algorithms["fetch"].storage.observations["policy"][0]
        runner.algorithms["fetch"].update()
        runner.algorithms["home"].storage.clear()
        with torch.no_grad():
            means[coef] = float(actor(obs).mean())
    assert means[1.0] < 4.9 and means[1.0] < means[0.0] - 0.1, means


def test_update_reports_the_clipped_share_and_the_largest_minibatch_kl():
    """clip_fraction is the mean over minibatches of the share of samples whose ratio left
    [1 - clip, 1 + clip] before the step; kl_max is the largest minibatch KL, not the mean."""
    ppo = PPOConfig(num_learning_epochs=4, num_mini_batches=2, schedule="fixed", actor_lr=0.02)
    runner = Runner(ToyReachEnv(num_envs=16), ppo_learners(SMALL), small_config(ppo=ppo))
    alg = runner.algorithms["fetch"]
    runner._rollout()
    shares, kls = [], []
    step = alg._minibatch_step

    def observed_step():
        mb = alg._minibatch
        with torch.no_grad():
            log_prob = alg.actor.distribution(mb["obs"]).log_prob(mb["actions"]).sum(-1)
            ratio = torch.exp(log_prob - mb["old_log_prob"])
            shares.append(float(((ratio - 1.0).abs() > ppo.clip_param).float().mean()))
        step()
        kls.append(float(alg._kl))

    alg._minibatch_step = observed_step
    result = alg.update()
    runner.algorithms["home"].storage.clear()
    assert len(shares) == 8 and shares[0] == 0.0, shares  # the first step sees the rollout's own policy
    assert max(shares) > 0.0 and len(set(kls)) > 1, (shares, kls)
    assert result["clip_fraction"] == pytest.approx(sum(shares) / len(shares), abs=1e-6)
    assert result["kl_max"] == pytest.approx(max(kls), rel=1e-5)
    assert result["kl_max"] > result["kl"] == pytest.approx(sum(kls) / len(kls), rel=1e-5)


def test_update_reports_the_critics_explained_variance_and_the_policy_std():
    """Both describe the rollout as collected: explained variance from its stored values and returns
    (1 - Var(R - V) / Var(R)), the std as the mean of the Gaussians the actions were drawn from."""
    runner = Runner(ToyReachEnv(num_envs=16), ppo_learners(SMALL), small_config())
    alg = runner.algorithms["fetch"]
    runner._rollout()
    returns, values = alg.storage.returns.flatten(), alg.storage.values.flatten()
    expected = float(1.0 - (returns - values).var() / returns.var())
    with torch.no_grad():
        std = float(alg.actor.distribution(alg.storage.observations["policy"][0]).stddev.mean())
    result = alg.update()
    runner.algorithms["home"].storage.clear()
    assert result["explained_variance"] == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert result["policy_std"] == pytest.approx(std, rel=1e-5)


def test_adaptive_learning_rate_rule():
    lr = torch.tensor([1e-3, 1e-3, 1e-3, 1e-3, 1.2e-5, 8e-3])
    kl = torch.tensor([0.03, 0.004, 0.01, 0.0, 0.05, 0.001])
    expected = [1e-3 / 1.5, 1.5e-3, 1e-3, 1e-3, 1e-5, 1e-2]  # down, up, hold, hold (no KL), floor, cap
    torch.testing.assert_close(adapted_lr(lr, kl, desired_kl=0.01), torch.tensor(expected))


def _device_learning_rate(alg: SubtaskPPO) -> None:
    """Hold the actor's learning rate in a tensor adapted by the device rule, as a graphed adaptive run does."""
    alg._lr_on_device = True
    _match_run(alg.actor_optimizer, alg._capturable, lr_on_device=True)


def test_adaptive_rule_on_a_device_tensor_follows_the_host_rule():
    """A graphed run adapts the learning rate in a float32 device tensor, an eager one on the host in
    float64: over updates whose KL crosses both thresholds they stay together."""
    results = []
    for on_device in (False, True):
        torch.manual_seed(0)
        ppo = PPOConfig(num_learning_epochs=2, num_mini_batches=4, schedule="adaptive")
        runner = Runner(ToyReachEnv(num_envs=64), ppo_learners(SMALL_EQUIVARIANT), small_config(ppo=ppo))
        if on_device:
            for alg in runner.algorithms.values():
                _device_learning_rate(alg)
        lrs = []
        for _ in range(3):
            runner._rollout()
            torch.manual_seed(1)
            lrs += [alg.update()["actor_lr"] for alg in runner.algorithms.values()]
        params = [p.detach().clone() for alg in runner.algorithms.values() for p in alg.actor.parameters()]
        results.append((lrs, params))
    (host_lrs, host_params), (device_lrs, device_params) = results
    assert len(set(host_lrs)) > 2, "the learning rate should have moved"
    assert device_lrs == pytest.approx(host_lrs, rel=1e-5)
    for a, b in zip(host_params, device_params):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("schedule", ["fixed", "adaptive"])
def test_cuda_graph_replay_repeats_the_eager_step(schedule: str):
    """From the same state and minibatch, a replay of the captured step changes networks, Adam state,
    (adaptive) learning rate and KL exactly as the eager step does, at every step of an update."""
    ppo = PPOConfig(num_learning_epochs=2, num_mini_batches=4, schedule=schedule)
    runner = Runner(ToyReachEnv(num_envs=64, device="cuda"), ppo_learners(SMALL_EQUIVARIANT), small_config(ppo=ppo))
    runner._rollout()
    for alg in runner.algorithms.values():
        alg.update()  # warm-up and capture
    runner._rollout()
    for alg in runner.algorithms.values():
        assert alg._graph is not None
        names = [name for name, _ in alg._named_state_tensors()]
        rollout = alg._flat_rollout()
        learning_rates = set()
        for step, index in enumerate(alg.storage.minibatch_indices(ppo.num_mini_batches, ppo.num_learning_epochs)):
            alg._load_minibatch(rollout, index)
            before = alg._snapshot()
            alg._minibatch_step()
            eager = [t.detach().clone() for t in alg._state_tensors()] + [alg._kl.clone()]
            alg._restore(before)
            alg._graph.replay()
            _parameters_changed(alg.actor, alg.critic)
            replayed = alg._state_tensors() + [alg._kl]
            learning_rates.add(float(alg.actor_optimizer.param_groups[0]["lr"]))
            for name, a, b in zip(names + ["kl"], eager, replayed, strict=True):
                torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-7,
                                           msg=lambda m, n=name, k=step, s=alg.name: f"{s}, step {k}, {n}: {m}")
        assert (len(learning_rates) > 1) == (schedule == "adaptive"), learning_rates


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_graph_update_matches_eager():
    """Three graphed updates end where three eager ones do (fixed learning rate: the adaptive rule's
    thresholds would turn float noise into different decisions)."""
    results = []
    for graphed in (True, False):
        ppo = PPOConfig(num_learning_epochs=2, num_mini_batches=4, cuda_graph=graphed)
        runner = Runner(ToyReachEnv(num_envs=64, device="cuda"), ppo_learners(SMALL_EQUIVARIANT), small_config(ppo=ppo))
        losses = []
        for _ in range(3):  # warm-up and capture in the first update, replays after
            runner._rollout()
            torch.manual_seed(1)
            losses.append([alg.update() for alg in runner.algorithms.values()])
        assert all((alg._graph is not None) == graphed for alg in runner.algorithms.values())
        params = [p.detach().cpu() for alg in runner.algorithms.values() for p in alg.actor.parameters()]
        results.append((losses, params))
    (graph_losses, graph_params), (eager_losses, eager_params) = results
    for a, b in zip(graph_params, eager_params):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    for a, b in zip(graph_losses, eager_losses):
        for la, lb in zip(a, b):
            assert la == pytest.approx(lb, rel=1e-3, abs=1e-5)


class _FirstEpisodeEnv(ToyReachEnv):
    """Episodes last at most 4 steps; a world's first episode succeeds iff mirrored, every later one succeeds."""

    def __init__(self, **kwargs) -> None:
        super().__init__(max_episode_length=4, **kwargs)
        self.episodes = torch.zeros(self.num_envs, dtype=torch.long)

    def reset(self):
        self.episodes = torch.zeros(self.num_envs, dtype=torch.long)
        return super().reset()

    def step(self, actions: torch.Tensor):
        obs, rewards, dones, extras = super().step(actions)
        extras["success"] = dones & torch.where(self.episodes == 0, extras["element"] != 0, True)
        self.episodes += dones.long()
        return obs, rewards, dones, extras


def test_evaluate_splits_first_episodes_by_mirroring():
    env = _FirstEpisodeEnv(num_envs=32, seed=5)
    runner = Runner(env, ppo_learners(SMALL), small_config())
    result = runner.evaluate(10)
    assert result.success == {"original": 0.0, "mirrored": 1.0}
    assert sum(result.episodes.values()) == 32 and result.num_unfinished == 0
    assert result.success_rate == result.episodes["mirrored"] / 32 == result.successes["mirrored"] / 32
    assert result.describe() == (f"success {result.success_rate:.3f}: original 0.000 on {result.episodes['original']} "
                                 f"starts, mirrored 1.000 on {result.episodes['mirrored']}")
    short = runner.evaluate(3)  # too short for most first episodes: those count as unfinished
    assert short.num_unfinished > 0
    assert short.episodes["original"] + short.episodes["mirrored"] + short.num_unfinished == 32
    assert result.num_overflowed == short.num_overflowed == 0 and result.metrics()["eval/overflowed_worlds"] == 0


class _OverflowingEnv(_FirstEpisodeEnv):
    """The simulation drops contacts in worlds 0-4 throughout their first episode, and in worlds 5-9
    only once their first episode has ended."""

    def step(self, actions: torch.Tensor):
        obs, rewards, dones, extras = super().step(actions)
        worlds = torch.arange(self.num_envs)
        first = (self.episodes == 0) | (dones & (self.episodes == 1))  # counted after this step's end
        extras["capacity_overflow"] = ((worlds < 5) & first) | ((worlds >= 5) & (worlds < 10) & ~first)
        return obs, rewards, dones, extras


def test_evaluation_names_the_worlds_whose_first_episode_lost_contacts():
    """Such an outcome was simulated wrongly: it is counted, and the line that reports it says so."""
    runner = Runner(_OverflowingEnv(num_envs=32, seed=5), ppo_learners(SMALL), small_config())
    result = runner.evaluate(10)
    assert result.num_overflowed == 5 and result.metrics()["eval/overflowed_worlds"] == 5 / 32
    assert result.describe().endswith("; NOT TO BE TRUSTED: the simulation dropped contacts or constraint rows in 5 "
                                      "of the 32 worlds' episodes (raise task_config.env.sim.solver.nconmax / njmax)")


class _ChangingLogEnv(ToyReachEnv):
    """Logs nothing on some steps and a different set of names on others."""

    steps = 0

    def step(self, actions: torch.Tensor):
        obs, rewards, dones, extras = super().step(actions)
        self.steps += 1
        extras["log"] = [{}, {"a": 1.0}, {"a": 3.0, "b": torch.tensor(4.0)}][self.steps % 3]
        return obs, rewards, dones, extras


def test_env_logs_are_averaged_per_name_over_the_rollout():
    runner = Runner(_ChangingLogEnv(num_envs=4), ppo_learners(SMALL), small_config(num_steps_per_env=6))
    log = runner._rollout()["env_log"]
    assert log == pytest.approx({"a": (1.0 + 3.0) * 2 / 6, "b": 4.0 * 2 / 6})


def test_logging_writes_tensorboard_and_calls_back(tmp_path):
    seen: list[tuple[int, dict[str, float]]] = []
    writer = TensorBoardLogWriter(str(tmp_path))
    runner = Runner(
        ToyReachEnv(num_envs=16, max_episode_length=5),
        ppo_learners(SMALL),
        small_config(eval_interval=1, eval_steps=6, save_interval=2),
        log_writers=[writer],
        callbacks=[lambda it, m: seen.append((it, dict(m)))],
    )
    runner.learn(3, checkpoint_dir=str(tmp_path / "ckpt"))
    writer.stop()
    assert [it for it, _ in seen] == [1, 2, 3]
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["model_2.pt", "model_3.pt"]  # every 2nd and the last
    metrics = seen[-1][1]
    for key in (
        "reward/fetch",
        "reward/home",
        "episode/success",
        "episode/success_original",
        "episode/success_mirrored",
        "eval/success_original",
        "eval/success_mirrored",
        "curriculum/stage",
        "perf/steps_per_s",
        "loss/fetch/surrogate",
        "loss/home/value",
        "lr/home/actor",
        "env/fetch_distance",
    ):
        assert key in metrics, key
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path))


def test_symmetry_augmentation_trains_on_group_images():
    """SM-aug: each minibatch is followed by its mirror images (g.o, g.a), with the original
    advantages and old log-probabilities; a plain MLP then learns both sides."""
    env = ToyReachEnv(num_envs=64, seed=0)
    config = dataclasses.replace(LEARNING, ppo=dataclasses.replace(LEARNING.ppo, symmetry_augmentation=True))
    runner = Runner(env, ppo_learners(mlp_actor_critic((64, 64))), config)
    spec, alg = env.subtasks[0], runner.algorithms[env.subtasks[0].name]
    seen = []
    original = alg.actor.distribution
    alg.actor.distribution = lambda obs: seen.append(obs.detach().clone()) or original(obs)
    runner.learn(1)
    alg.actor.distribution = original
    update_inputs = [x for x in seen if x.shape[0] == 2 * (16 * 64 // LEARNING.ppo.num_mini_batches)]
    assert update_inputs, "the update saw no augmented minibatch"
    half = update_inputs[0].shape[0] // 2
    torch.testing.assert_close(update_inputs[0][half:], spec.obs_rep.apply(1, update_inputs[0][:half]))
    runner.learn(9)
    result = runner.evaluate(30)
    assert result.success["original"] >= 0.9 and result.success["mirrored"] >= 0.9, result
