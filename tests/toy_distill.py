"""The toy's distillation: a scripted teacher of ToyReachEnv, its global view, and the runner that
distils it into a student (shared by the distillation tests and the learner contract)."""

import torch
from torch import nn
from torch.distributions import Normal

from symdex.learning.adapters import STUDENT_STREAM, StudentStream
from symdex.learning.distillation import DistillConfig, Teacher, distillation_runner_config, student_learners
from symdex.learning.runner import Runner
from symdex.tasks.global_view import GlobalView, action_representation
from toy_envs import STEP, ToyReachEnv, _mirror_rep


class ScriptedToyActor(nn.Module):
    """The toy's solution: a unit action towards the point the subtask observes at ``columns``
    (fetch: the object, home: the base), as a Gaussian of std 0.1."""

    def __init__(self, columns):
        super().__init__()
        self.columns = columns

    def forward(self, obs):
        return (obs[:, self.columns] / STEP).clamp(-1.0, 1.0)

    def distribution(self, obs):
        mean = self(obs)
        return Normal(mean, torch.full_like(mean, 0.1))


def toy_view() -> GlobalView:
    """Per arm: its point and the vector to the point its subtask goes to (fetch's columns 0-3,
    home's 0-1 and 4-5: the object, so that the student must tell from the scene who fetches)."""
    arm = _mirror_rep(2)
    return GlobalView(["fetch", "home"], [[0, 1, 2, 3], [0, 1, 4, 5]], arm, [], None, (1, 0),
                      action_representation(_mirror_rep(1), (1, 0)))


def toy_runner(folder, num_envs=16, seed=0, teacher_digest="toy", env=None, **settings) -> Runner:
    """The runner distilling the toy's scripted teacher (on ``env``, default a 30-step
    ``ToyReachEnv``); its student learner is ``learner(runner)``."""
    env = ToyReachEnv(num_envs=num_envs, max_episode_length=30, seed=seed) if env is None else env
    teacher = Teacher({"fetch": ScriptedToyActor([2, 3]), "home": ScriptedToyActor([2, 3])}, env.num_agents)
    cfg = DistillConfig(**{"hidden_dims": (32, 32), "steps_per_shard": 30, "collect_shards": 2, "epochs": 2,
                           "batch_size": 128, "eval_interval": 0, "save_interval": 0, **settings})
    return Runner(StudentStream(env, toy_view()), student_learners(cfg, teacher, folder, 1.0, teacher_digest),
                  distillation_runner_config(cfg, env.max_episode_length))


def learner(runner: Runner):
    return runner.algorithms[STUDENT_STREAM]


def run_schedule(runner: Runner, until: int | None = None) -> None:
    """The schedule's iterations up to ``until`` (default: all of them)."""
    last = len(learner(runner).schedule) if until is None else until
    runner.learn(last - runner.iteration)
