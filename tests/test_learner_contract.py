"""What the runner relies on of every learner (``symdex.learning.learner``), on the toy env: a
checkpoint holds all a learner carries from one iteration to the next (a resumed run is the
unbroken one, bit for bit), and a rollout dropped after an error leaves nothing behind. Every
learner factory that ``symdex.algorithms`` names, and distillation's, has a case here."""

import shutil

import pytest
import torch

from symdex.algorithms import ALGOS
from symdex.learning.curriculum import CurriculumConfig
from symdex.learning.models import equivariant_actor_critic, mlp_actor_critic
from symdex.learning.ppo import NonFiniteError, PPOConfig, ppo_learners
from symdex.learning.runner import Runner, RunnerConfig
from symdex.learning.students import DiffusionConfig
from toy_distill import toy_runner
from toy_envs import NonFiniteReachEnv, ToyReachEnv

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PPO_CONFIG = RunnerConfig(num_steps_per_env=8, ppo=PPOConfig(num_learning_epochs=2, num_mini_batches=4),
                          curriculum=CurriculumConfig(enabled=False), eval_interval=0, save_interval=0)
# Collect, train, then a DAgger round: the student acts in the rollout, so its action plans
# (a diffusion student's chunks) are state that spans iterations.
DAGGER = {"dagger_rounds": 1, "dagger_shards": 2, "dagger_epochs": 1}


def ppo(factory):
    return lambda folder, env: Runner(env, ppo_learners(factory), PPO_CONFIG)


def student(**settings):
    return lambda folder, env: toy_runner(folder, env=env, **settings)


# Per case: the learner factory it covers, the runner on a given env (a folder for what the
# learner writes), the iterations of the run and the one its checkpoint is taken after.
CASES = {
    "ppo-mlp": ("symdex.learning.ppo:ppo_learners", ppo(mlp_actor_critic((32, 32))), 4, 2),
    "ppo-equivariant": ("symdex.learning.ppo:ppo_learners",
                        ppo(equivariant_actor_critic((32, 32), obs_normalization=True)), 4, 2),
    "student-gaussian": ("symdex.learning.distillation:student_learners", student(student="gaussian", **DAGGER), 7, 5),
    "student-equi-diffusion": ("symdex.learning.distillation:student_learners", student(
        student="equi-diffusion", diffusion=DiffusionConfig(horizon=3, action_steps=2, sample_steps=3, train_steps=20),
        **DAGGER), 7, 5),
}


def toy_env(seed: int = 3) -> ToyReachEnv:
    return ToyReachEnv(num_envs=8, max_episode_length=30, seed=seed)


def assert_same(a, b, where: str = "state") -> None:
    """Equal values all the way down (NaN equal to NaN: a value that was never measured)."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} against {type(b).__name__}"
    if isinstance(a, dict):
        assert a.keys() == b.keys(), f"{where}: keys {sorted(a)} against {sorted(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{where}: {len(a)} against {len(b)} entries"
        for index, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{index}]")
    elif isinstance(a, torch.Tensor):
        assert a.shape == b.shape and torch.equal(a.isnan(), b.isnan()), where
        assert torch.equal(a.nan_to_num(), b.nan_to_num()), f"{where} differs"
    else:
        assert a == b or (a != a and b != b), f"{where}: {a!r} against {b!r}"


def assert_same_learners(a: Runner, b: Runner) -> None:
    assert a.iteration == b.iteration
    for name in a.algorithms:
        assert_same(a.algorithms[name].state_dict(), b.algorithms[name].state_dict(), name)


def test_every_learner_factory_has_a_case():
    covered = {factory for factory, *_ in CASES.values()}
    named = {algo.learners for algo in ALGOS.values()} | {"symdex.learning.distillation:student_learners"}
    assert named == covered, f"learners without a case here: {sorted(named - covered)}"


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_resumed_run_equals_an_unbroken_one(case, tmp_path):
    """Saved after ``at`` iterations, the run going on past the checkpoint (what a crash loses),
    resumed in a fresh env (another seed: the checkpoint restores the env's state) and runner."""
    _, make, iterations, at = CASES[case]
    unbroken = make(tmp_path / "unbroken", toy_env())
    unbroken.learn(iterations)

    broken = make(tmp_path / "broken", toy_env())
    broken.learn(at)
    broken.save(str(tmp_path / "checkpoint.pt"))
    if (tmp_path / "broken").exists():
        shutil.copytree(tmp_path / "broken", tmp_path / "resumed")
    broken.learn(iterations - at)
    resumed = make(tmp_path / "resumed", toy_env(seed=99))
    resumed.load(str(tmp_path / "checkpoint.pt"))
    resumed.learn(iterations - at)
    assert_same_learners(unbroken, resumed)
    assert_same_learners(unbroken, broken)


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_rollout_dropped_after_an_error_leaves_nothing_behind(case, tmp_path):
    """The first rollout fails on its third step; what the learner collected of it is dropped, so
    the run from there equals a fresh runner's from a checkpoint taken there (a checkpoint holds
    what spans iterations, and nothing of a dropped rollout)."""
    _, make, iterations, _ = CASES[case]
    survivor = make(tmp_path / "survivor", NonFiniteReachEnv("obs", [5], num_envs=8, max_episode_length=30, seed=3))
    with pytest.raises(NonFiniteError, match="critic obs"):
        survivor.learn(1)
    assert survivor.iteration == 0
    survivor.save(str(tmp_path / "checkpoint.pt"))
    survivor.learn(iterations)
    fresh = make(tmp_path / "fresh", toy_env(seed=99))
    fresh.load(str(tmp_path / "checkpoint.pt"))
    fresh.learn(iterations)
    assert_same_learners(survivor, fresh)
