"""The paper's baselines as env adapters on the one runner (symdex.learning.adapters, symdex.algorithms):
their streams, equivariance on real env orbits, learning the toy problem, box-lift on the CPU with
checkpoints, resume, evaluation and export, and the comparison tool."""

import csv
import dataclasses
import json
import math
import typing

import numpy as np
import onnx
import pytest
import torch
from onnx.reference import ReferenceEvaluator
from tensordict import TensorDict

from symdex import compare
from symdex.algorithms import ALGOS, Algorithm
from symdex.config import ConfigError, from_dict
from symdex.groups import trivial
from symdex.learning.curriculum import CurriculumConfig
from symdex.learning.equivariant import equivariance_error
from symdex.learning.models import MLPGaussianActor
from symdex.learning.ppo import PPOConfig, ppo_learners
from symdex.learning.runner import TASK_REWARD, RunnerConfig, TensorBoardLogWriter
from symdex.policy import build_for_policy, load_policy
from symdex.tasks import TASKS
from symdex.experiment import (
    ModelConfig, TrainConfig, algorithm_runner, build, export_policies, load_train_config,
)
from symdex.train import main
from tests.toy_envs import ToyReachEnv
from refusals import assert_each_refused
from tiny_train import write_tiny_config

BASELINES = ("e-ppo", "ippo", "e-ippo", "sm-c")
EQUIVARIANT = ("symdex", "e-ppo", "e-ippo", "sm-c")
TINY_MODEL = ModelConfig(hidden_dims=(16, 16))
TINY_RUNNER = RunnerConfig(num_steps_per_env=4, eval_interval=1, eval_steps=8, save_interval=0,
                           ppo=PPOConfig(num_mini_batches=2, num_learning_epochs=2),
                           curriculum=CurriculumConfig(enabled=False))
TOY_RUNNER = dataclasses.replace(TINY_RUNNER, eval_interval=0)  # toy episodes are longer than 8 steps


def tiny_task(task: str, **env) -> object:
    """One world per group element (unless told), short episodes, the task's own env defaults
    otherwise (the four-arm task's elliptic friction cones)."""
    env_class, config_class = TASKS[task]
    config = config_class()
    config.env = dataclasses.replace(config.env, **{"num_envs": env_class.space.group.order, "episode_length": 8,
                                                    **env})
    return env_class(config)


def test_algo_lists_the_seven_choices():
    names = ("symdex", "symdex-mlp", "symdex-aug", "e-ppo", "ippo", "e-ippo", "sm-c")
    assert tuple(ALGOS) == names
    assert typing.get_args(typing.get_type_hints(TrainConfig)["algo"]) == names
    with pytest.raises(ConfigError, match="expected one of"):
        from_dict(TrainConfig, {"algo": "mappo"})


LEARNERS_BUILT: list[str] = []


def recorded_ppo_learners(networks):
    """PPO's learners, noting the streams they were built for (a row's ``learners`` names this)."""
    build = ppo_learners(networks)

    def recorded(env, obs, cfg):
        LEARNERS_BUILT.extend(s.name for s in env.subtasks)
        return build(env, obs, cfg)

    return recorded


def test_a_row_is_an_algorithm(monkeypatch):
    """docs/adding_an_algorithm.md's first worked example: SM-c's adapter on plain MLPs is one row,
    and the learner factory its ``learners`` names is the one the runner's learners come from."""
    row = Algorithm("SM-c's structure with plain MLPs", "CentralCritic", "mlp",
                    learners=f"{__name__}:recorded_ppo_learners")
    monkeypatch.setitem(ALGOS, "sm-c-mlp", row)
    LEARNERS_BUILT.clear()
    runner = algorithm_runner("sm-c-mlp", ToyReachEnv(num_envs=8), TINY_MODEL, TOY_RUNNER)
    assert LEARNERS_BUILT == ["fetch", "home"] and list(runner.algorithms) == ["fetch", "home"]
    fetch, home = runner.algorithms.values()
    assert isinstance(fetch.actor, MLPGaussianActor) and home.critic is fetch.critic and not home.trains_critic
    runner.learn(1)
    assert runner.iteration == runner.policy_updates == 1


def test_the_streams_each_algorithm_presents():
    """Names, widths, rows and critics (toy env: fetch obs 4 / critic 5, home 6 / 7, 2-D arms)."""
    expected = {  # streams (name, obs, critic, action), rows per world, distinct critics
        "symdex": ([("fetch", 4, 5, 2), ("home", 6, 7, 2)], 1, 2),
        "e-ppo": ([("global", 10, 12, 4)], 1, 1),
        "ippo": ([("arm_0", 12, 14, 2), ("arm_1", 12, 14, 2)], 1, 2),
        "e-ippo": ([("arms", 12, 14, 2)], 2, 1),
        "sm-c": ([("fetch", 4, 12, 2), ("home", 6, 12, 2)], 1, 1),
    }
    for name, (streams, rows, critics) in expected.items():
        runner = algorithm_runner(name, ToyReachEnv(num_envs=8), TINY_MODEL, TOY_RUNNER)
        env = runner.env
        assert [(s.name, s.obs_dim, s.critic_obs_dim, s.action_dim) for s in env.subtasks] == streams, name
        assert (env.num_envs, env.num_worlds, runner.num_worlds) == (8 * rows, 8, 8), name
        assert len({id(alg.critic) for alg in runner.algorithms.values()}) == critics, name


def test_arm_streams_observe_and_are_rewarded_by_the_subtask_their_arm_holds():
    """IPPO and E-IPPO on subtasks of different layouts: arm a's row is its subtask's observation in
    that subtask's block, the one-hot code, its subtask's reward; E-IPPO's row a N + w acts on arm
    a of world w."""
    env = ToyReachEnv(num_envs=16, seed=3)
    mirrored = env.mirrored.clone()
    assert mirrored.any() and (~mirrored).any()
    held = env.subtask_agent
    obs = env.get_observations()
    ippo = algorithm_runner("ippo", env, TINY_MODEL, TOY_RUNNER).env
    shared = algorithm_runner("e-ippo", env, TINY_MODEL, TOY_RUNNER).env
    arms, rows = ippo.observe(obs, held), shared.observe(obs, held)["arms"]["policy"]
    for w in range(16):
        fetcher = int(mirrored[w])  # the fetching arm
        expected = {fetcher: torch.cat([obs["fetch"]["policy"][w], torch.zeros(6), torch.tensor([1.0, 0.0])]),
                    1 - fetcher: torch.cat([torch.zeros(4), obs["home"]["policy"][w], torch.tensor([0.0, 1.0])])}
        for a in range(2):
            torch.testing.assert_close(arms[f"arm_{a}"]["policy"][w], expected[a])
            torch.testing.assert_close(rows[a * 16 + w], expected[a])
    rewards = torch.randn(16, 2)
    by_arm = torch.where(mirrored[:, None], rewards.flip(1), rewards)
    torch.testing.assert_close(ippo.stream_rewards(rewards, held), by_arm)
    torch.testing.assert_close(shared.stream_rewards(rewards, held), by_arm.T.reshape(-1, 1))
    row_actions = torch.arange(64.0).view(32, 2)
    joint = shared.task_actions(row_actions, held).view(16, 2, 2)
    torch.testing.assert_close(joint[5, 1], row_actions[16 + 5])


def test_arms_doing_subtasks_of_one_layout_share_their_columns():
    """Box-lift's sides share a layout and representation: an arm's row is its subtask's observation
    in the same columns for either subtask, then the code, so the one policy tells them apart by it."""
    env = tiny_task("box_lift", num_envs=4)
    obs, held = env.get_observations(), env.subtask_agent
    for algo in ("ippo", "e-ippo"):
        adapter = algorithm_runner(algo, env, TINY_MODEL, TINY_RUNNER).env
        spec = adapter.subtasks[0]
        assert (spec.obs_dim, spec.critic_obs_dim) == (103 + 2, 123 + 2)
        rows = adapter.observe(obs, held)
        for w in range(4):
            for k, subtask in enumerate(env.subtasks):
                arm = int(held[w, k])
                row = rows["arms"]["policy"][arm * 4 + w] if algo == "e-ippo" else rows[f"arm_{arm}"]["policy"][w]
                torch.testing.assert_close(row, torch.cat([obs[subtask.name]["policy"][w], torch.eye(2)[k]]))


def test_a_rows_adapter_ends_every_row_of_a_world_with_it_and_counts_worlds_once():
    env = ToyReachEnv(num_envs=8, max_episode_length=3)
    runner = algorithm_runner("e-ippo", env, TINY_MODEL, TINY_RUNNER)
    runner.env.reset()
    ended = torch.zeros(8, dtype=torch.bool)
    for _ in range(3):
        _, rewards, dones, extras = runner.env.step(torch.zeros(16, 2))
        assert rewards.shape == (16, 1) and dones.shape == (16,)
        for rows in (dones, extras["time_outs"], extras["success"], extras["element"]):
            assert torch.equal(rows[:8], rows[8:])
        ended |= dones[:8]
    assert ended.all()  # every world's first episode ended within its 3 steps
    result = runner.evaluate(3)
    assert result.episodes["original"] + result.episodes["mirrored"] == 8 and result.num_unfinished == 0


def test_sm_c_trains_one_critic_on_the_total_reward():
    env = ToyReachEnv(num_envs=16)
    runner = algorithm_runner("sm-c", env, TINY_MODEL, TOY_RUNNER)
    first, second = runner.algorithms.values()
    assert first.critic is second.critic and first.value_normalizer is second.value_normalizer
    assert first.trains_critic and not second.trains_critic
    obs = runner.env.get_observations()
    torch.testing.assert_close(obs["fetch"]["critic"], obs["home"]["critic"])
    _, rewards, _, _ = runner.env.step(torch.zeros(16, 4))
    torch.testing.assert_close(rewards[:, 0], rewards[:, 1])
    runner._rollout()
    first.update()
    critic = [p.detach().clone() for p in first.critic.parameters()]
    losses = second.update()  # the second policy's update leaves the critic to the first
    assert all(torch.equal(a, b) for a, b in zip(critic, first.critic.parameters()))
    assert "value" not in losses and "critic_lr" not in losses
    assert set(second.state_dict()) == {"actor", "actor_optimizer"}


class RecordingToyEnv(ToyReachEnv):
    """The toy env, keeping the sum of its rewards over subtasks and worlds at every step."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.reward_sums: list[float] = []

    def step(self, actions):
        obs, rewards, dones, extras = super().step(actions)
        self.reward_sums.append(float(rewards.sum()))
        return obs, rewards, dones, extras


@pytest.mark.parametrize("algo", tuple(ALGOS))
def test_the_task_reward_is_logged_alike_for_every_algorithm(algo):
    """reward/all_subtasks is the task's reward per world and step summed over subtasks, however
    the streams split it (E-IPPO's rows, SM-c's two copies of the total), so runs compare."""
    env = RecordingToyEnv(num_envs=8)
    runner = algorithm_runner(algo, env, TINY_MODEL, TOY_RUNNER)
    seen = []
    runner.callbacks.append(lambda iteration, metrics: seen.append(metrics))
    runner.learn(1)
    assert seen[0][TASK_REWARD] == pytest.approx(sum(env.reward_sums) / (len(env.reward_sums) * 8), rel=1e-5)


@pytest.mark.parametrize("algo", BASELINES)
def test_each_baseline_learns_the_toy_problem_from_both_sides(algo):
    """The paper's PPO settings (boxLift's entropy 0) on 64 worlds, as the SYMDEX runner test: success
    on original and mirrored starts within 30 iterations."""
    config = RunnerConfig(num_steps_per_env=16, ppo=PPOConfig(entropy_coef=0.0),
                          curriculum=CurriculumConfig(enabled=False), eval_interval=0)
    runner = algorithm_runner(algo, ToyReachEnv(num_envs=64, seed=0), ModelConfig(hidden_dims=(64, 64)), config)
    assert runner.evaluate(30).success_rate < 0.3
    for _ in range(6):
        runner.learn(5)
        result = runner.evaluate(30)
        if result.success["original"] >= 0.9 and result.success["mirrored"] >= 0.9:
            break
    assert result.success["original"] >= 0.9 and result.success["mirrored"] >= 0.9, (runner.iteration, result)
    assert result.episodes["original"] + result.episodes["mirrored"] + result.num_unfinished == 64


def world_zero_orbit(env, obs: TensorDict) -> TensorDict:
    """The task observations world g would have if it were exactly g . world 0 (each subtask's
    representation applied to world 0's rows): the simulator keeps an orbit only to float32
    round-off through contact, and a policy's action amplifies that; this isolates the adapters
    and networks from it."""
    return TensorDict({s.name: {key: torch.stack([rep.apply(g, obs[s.name][key][0]) for g in env.group.elements])
                                for key, rep in (("policy", s.obs_rep), ("critic", s.critic_obs_rep))}
                       for s in env.subtasks}, batch_size=[env.num_envs])


@pytest.mark.parametrize("task", sorted(TASKS))
def test_equivariant_policies_map_an_env_orbit_to_its_mirrored_actions(task):
    """Worlds g . s for the states s a few steps of an orbit visit (its assignment swapped, its
    layouts and previous actions filled): each policy that claims equivariance gives world g the
    scene's joint representation of g applied to world 0's joint action, each stream's observation
    of world g is its representation applied to world 0's, and each critic's value is the same.
    The plain-network baselines do not (so the check can fail)."""
    env = tiny_task(task, orbit=True, curriculum_stage=10)
    assert env.num_envs == env.group.order
    joints = env.symmetry.joints
    runners = {algo: algorithm_runner(algo, env, ModelConfig(hidden_dims=(32, 32)), TINY_RUNNER)
               for algo in EQUIVARIANT + ("ippo", "symdex-mlp")}
    policies = {algo: r.env.policy({name: alg.actor for name, alg in r.algorithms.items()})
                for algo, r in runners.items()}
    obs = env.reset_orbit(17)
    held = env.subtask_agent
    assert all(held[0, k] != held[1, k] for k in range(env.num_subtasks))  # the mirror swaps the arms
    for step in range(3):
        orbit = world_zero_orbit(env, obs)
        for algo, runner in runners.items():
            actions = policies[algo](orbit)
            error = max(float((actions[g] - joints.apply(g, actions[0])).abs().max() / actions[0].abs().max())
                        for g in env.group.elements)
            if algo not in EQUIVARIANT:
                assert error > 0.1, (algo, error)
                continue
            assert error < 1e-4, (algo, step, error)
            adapter = runner.env
            streams = adapter.observe(orbit, held)
            for spec in adapter.subtasks:
                alg = runner.algorithms[spec.name]
                for key, rep in (("policy", spec.obs_rep), ("critic", spec.critic_obs_rep)):
                    x = streams[spec.name][key]
                    if adapter.num_envs == env.num_envs:
                        pairs = [(g, x[0], x[g]) for g in env.group.elements]
                    else:  # E-IPPO's rows: the arm holding subtask k in world 0, and in world g
                        n = env.num_envs
                        pairs = [(g, x[held[0, k] * n], x[held[g, k] * n + g])
                                 for g in env.group.elements for k in range(env.num_subtasks)]
                    for g, original, image in pairs:
                        torch.testing.assert_close(image, rep.apply(g, original), atol=1e-6, rtol=0)
                        if key == "critic":
                            values = alg.value(torch.stack([original, image]))
                            torch.testing.assert_close(values[1], values[0], atol=1e-5, rtol=1e-5)
        # Driven on by SYMDEX's action for world 0 and its images, so the next states are an orbit's.
        first = policies["symdex"](orbit)[0]
        obs, _, _, _ = env.step(torch.stack([joints.apply(g, first) for g in env.group.elements]))
    for algo in EQUIVARIANT:
        runner = runners[algo]
        for spec in runner.env.subtasks:
            x = torch.randn(64, spec.obs_dim)
            assert equivariance_error(runner.algorithms[spec.name].actor, spec.obs_rep, spec.action_rep, x) < 1e-5
            assert equivariance_error(runner.algorithms[spec.name].critic, spec.critic_obs_rep,
                                      trivial(env.group, 1), torch.randn(64, spec.critic_obs_dim)) < 1e-5


@pytest.mark.parametrize("algo", tuple(ALGOS))
def test_each_algorithm_trains_box_lift_saves_and_loads(algo, tmp_path):
    """Two iterations with an evaluation each on 2 CPU worlds; a checkpoint restores the networks
    and the env into a fresh build, which then steps as the saved one does."""
    cfg = dataclasses.replace(load_train_config("cpu_default"), algo=algo, model=TINY_MODEL,
                              runner=dataclasses.asdict(TINY_RUNNER), task_config={"env": {"episode_length": 8}})
    env, runner = build(cfg, num_envs=2, device="cpu", seed=0)
    seen = []
    runner.callbacks.append(lambda iteration, metrics: seen.append(metrics))
    runner.learn(2)
    assert [m["perf/env_steps"] for m in seen] == [8.0, 16.0]
    for metrics in seen:
        assert "eval/success_original" in metrics and all(math.isfinite(v) or math.isnan(v) for v in metrics.values())
        assert all(math.isfinite(metrics[f"reward/{s.name}"]) for s in runner.env.subtasks)
    runner.save(str(tmp_path / "model_2.pt"))
    fresh_env, fresh = build(cfg, num_envs=2, device="cpu", seed=5)
    fresh.load(str(tmp_path / "model_2.pt"))
    for name, alg in runner.algorithms.items():
        for a, b in zip(alg.actor.state_dict().values(), fresh.algorithms[name].actor.state_dict().values()):
            assert torch.equal(a, b), name
    actions = torch.rand(2, env.num_actions) * 2 - 1
    torch.testing.assert_close(env.step(actions)[1], fresh_env.step(actions)[1], rtol=0, atol=0)


# Every task's own layouts through every adapter by default (box-lift's two iterations are the test
# above); resuming on and exporting every (task, algorithm) is the slow run's.
EVERY_TASK = [pytest.param(task, False, id=task) for task in sorted(TASKS) if task != "box_lift"] + [
    pytest.param(task, True, id=f"{task}-resume-export", marks=pytest.mark.slow) for task in sorted(TASKS)]


@pytest.mark.parametrize(("task", "full"), EVERY_TASK)
def test_every_algorithm_runs_on_every_task(task, full, tmp_path):
    """On one CPU world per group element of each task, every algorithm trains an iteration with an evaluation
    from each element's starts (C2: original and mirrored) and checkpoints into a fresh runner with
    the same networks; the full run also trains that one on and exports ONNX policies that compute
    its actors."""
    env = tiny_task(task)
    for algo in ALGOS:
        runner = algorithm_runner(algo, env, TINY_MODEL, TINY_RUNNER)
        seen = []
        runner.callbacks.append(lambda iteration, metrics: seen.append(metrics))
        runner.learn(1)
        (metrics,) = seen
        assert metrics["perf/env_steps"] == TINY_RUNNER.num_steps_per_env * env.num_envs, algo
        assert {f"eval/success_{name}" for name in env.group.element_names} <= set(metrics), algo
        assert all(math.isfinite(metrics[f"reward/{s.name}"]) for s in runner.env.subtasks), algo
        path = tmp_path / f"{algo}.pt"
        runner.save(str(path))
        resumed = algorithm_runner(algo, env, TINY_MODEL, TINY_RUNNER)
        resumed.load(str(path))
        for name, alg in runner.algorithms.items():
            for part in ("actor", "critic"):
                saved, loaded = getattr(alg, part).state_dict(), getattr(resumed.algorithms[name], part).state_dict()
                assert all(torch.equal(saved[key], loaded[key]) for key in saved), (algo, name, part)
        if not full:
            continue
        resumed.learn(1)
        assert resumed.iteration == 2, algo
        result = resumed.evaluate(env.max_episode_length)
        assert sum(result.episodes.values()) + result.num_unfinished == env.num_envs, algo
        obs = resumed.env.get_observations()
        for spec, onnx_path in zip(resumed.env.subtasks, export_policies(resumed, tmp_path / algo), strict=True):
            x = obs[spec.name]["policy"]
            expected = resumed.algorithms[spec.name].actor(x).detach().numpy()
            got = ReferenceEvaluator(onnx.load(str(onnx_path))).run(None, {"obs": x.numpy()})[0]
            np.testing.assert_allclose(got, expected, atol=1e-5, err_msg=f"{algo} {spec.name}")


@pytest.mark.parametrize("algo", ["e-ippo", "sm-c"])
def test_a_resumed_baseline_run_equals_an_unbroken_one(algo, tmp_path):
    """The rows adapter and the shared critic keep the runner's bitwise resume (CPU): 2 + 2 iterations
    across a checkpoint log what 4 straight ones do and end with the same networks."""
    cfg = dataclasses.replace(load_train_config("cpu_default"), algo=algo, model=TINY_MODEL,
                              runner=dataclasses.asdict(dataclasses.replace(TINY_RUNNER, eval_interval=0)),
                              task_config={"env": {"episode_length": 8}})

    def fresh():
        _, runner = build(cfg, num_envs=2, device="cpu", seed=3)
        logged = []
        runner.callbacks.append(lambda iteration, metrics: logged.append(
            {k: v for k, v in metrics.items() if not k.startswith("perf/") or k == "perf/env_steps"}))
        return runner, logged

    straight, straight_log = fresh()
    straight.learn(4)
    first, _ = fresh()
    first.learn(2)
    first.save(str(tmp_path / "half.pt"))
    resumed, resumed_log = fresh()
    resumed.load(str(tmp_path / "half.pt"))
    resumed.learn(2)
    for expected, got in zip(straight_log[2:], resumed_log, strict=True):
        assert expected.keys() == got.keys()
        assert all(expected[k] == got[k] or (math.isnan(expected[k]) and math.isnan(got[k])) for k in expected)
    for name, alg in straight.algorithms.items():
        for part in ("actor", "critic"):
            a, b = getattr(alg, part).state_dict(), getattr(resumed.algorithms[name], part).state_dict()
            assert all(torch.equal(a[key], b[key]) for key in a), (name, part)




def test_baseline_runs_from_the_cli_export_evaluate_and_compare(tmp_path, capsys):
    """Two tiny CLI runs (E-PPO's 44-D stream, E-IPPO's rows; the second resumed): checkpoints, ONNX
    exports that compute the stream's actor, a policy file symdex.eval's build replays, and the
    comparison tool's PNG and CSV of both."""
    config = write_tiny_config(tmp_path, max_iterations=2, eval_interval=1, num_envs=4)
    runs = {algo: tmp_path / algo for algo in ("e-ppo", "e-ippo")}
    main(["--config", str(config), "--algo", "e-ppo", "--log-dir", str(runs["e-ppo"]), "--seed", "1"])
    main(["--config", str(config), "--algo", "e-ippo", "--log-dir", str(runs["e-ippo"]), "--max-iterations", "1"])
    main(["--config", str(config), "--algo", "e-ippo", "--log-dir", str(runs["e-ippo"]), "--resume", "auto"])
    out = capsys.readouterr().out
    assert "e-ppo trains the streams global (obs 206, critic 246, action 44)" in out
    assert "resumed from" in out
    for algo, run in runs.items():
        assert json.loads((run / "run.json").read_text())["algo"] == algo
        assert (run / "checkpoints" / "model_2.pt").is_file()
        env, runner = build_for_policy(load_policy(str(run / "export" / "policy.pt")), 4, "cpu")
        obs = runner.env.get_observations()
        for spec in runner.env.subtasks:
            session = ReferenceEvaluator(onnx.load(str(run / "export" / f"{spec.name}.onnx")))
            x = obs[spec.name]["policy"].numpy()
            expected = runner.algorithms[spec.name].actor(torch.as_tensor(x)).detach().numpy()
            np.testing.assert_allclose(session.run(None, {"obs": x})[0], expected, atol=1e-5)
        result = runner.evaluate(env.max_episode_length)
        assert result.episodes["original"] + result.episodes["mirrored"] + result.num_unfinished == 4

    compare.main([str(tmp_path), "--out", str(tmp_path / "grid" / "compare.png")])
    png, table = tmp_path / "grid" / "compare.png", tmp_path / "grid" / "compare.csv"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(table.open()))
    assert {(row["task"], row["algo"]) for row in rows} <= {("box_lift", "e-ppo"), ("box_lift", "e-ippo")}
    assert rows and all(row["env_steps"] in ("16", "32") for row in rows)


def test_compare_averages_seeds_per_algorithm_and_task(tmp_path):
    """Synthetic runs: two seeds of one algorithm are averaged (mean, std over seeds) at each
    evaluation, other algorithms and tasks stay apart, an evaluation without mirrored starts has no
    mean."""
    def run(name, task, algo, seed, evals):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "run.json").write_text(json.dumps({"task": task, "algo": algo, "seed": seed}))
        writer = TensorBoardLogWriter(str(folder / "tensorboard"))
        for iteration, (original, mirrored) in evals.items():
            writer.add_scalar("perf/env_steps", 100.0 * iteration, iteration)
            writer.add_scalar("eval/success_original", original, iteration)
            if mirrored is not None:
                writer.add_scalar("eval/success_mirrored", mirrored, iteration)
        writer.stop()

    run("a", "box_lift", "symdex", 0, {10: (0.2, 0.4), 20: (0.8, 1.0)})
    run("b", "box_lift", "symdex", 1, {10: (0.4, 0.6), 20: (0.6, None)})
    run("c", "box_lift", "e-ppo", 0, {10: (0.0, 0.0)})
    run("d", "table_clean", "symdex", 0, {10: (1.0, 1.0)})
    compare.main([str(tmp_path), "--out", str(tmp_path / "out.png")])
    rows = {(r["task"], r["algo"], r["env_steps"]): r for r in csv.DictReader((tmp_path / "out.csv").open())}
    assert set(rows) == {("box_lift", "symdex", "1000"), ("box_lift", "symdex", "2000"),
                         ("box_lift", "e-ppo", "1000"), ("table_clean", "symdex", "1000")}
    first = rows["box_lift", "symdex", "1000"]
    assert (first["seeds"], float(first["success_mean"]), float(first["success_std"])) == ("2", pytest.approx(0.4),
                                                                                          pytest.approx(0.1))
    assert rows["box_lift", "symdex", "2000"]["seeds"] == "1"  # seed 1 had no mirrored start there
    assert float(rows["box_lift", "symdex", "2000"]["original_mean"]) == pytest.approx(0.7)
    assert (tmp_path / "out.png").stat().st_size > 0


def test_compare_reads_each_group_elements_rate_from_new_and_old_event_files(tmp_path, capsys):
    """A four-arm run logs eval/success_element_G for its four elements; one from before the
    elements had their own tags logged a pooled eval/success_mirrored beside them, which is not
    read. C2 runs keep "original" and "mirrored" (old ones logged element_0/element_1 too, the same
    rates). The CSV has each element's mean; --metric names one element."""
    def run(name, task, tags):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "run.json").write_text(json.dumps({"task": task, "algo": "symdex", "seed": 0}))
        writer = TensorBoardLogWriter(str(folder / "tensorboard"))
        writer.add_scalar("perf/env_steps", 1000.0, 10)
        for tag, value in tags.items():
            writer.add_scalar(f"eval/success_{tag}", value, 10)
        writer.stop()

    elements = {f"element_{g}": rate for g, rate in enumerate((1.0, 0.5, 0.0, 0.5))}
    run("c4", "four_arm_box", elements)
    run("c4_old", "four_arm_box", {**elements, "original": 1.0, "mirrored": 1.0 / 3})
    run("c2_old", "box_lift", {"original": 0.2, "mirrored": 0.4, "element_0": 0.2, "element_1": 0.4})
    compare.main([str(tmp_path), "--out", str(tmp_path / "out.png")])
    rows = {r["task"]: r for r in csv.DictReader((tmp_path / "out.csv").open())}
    four = rows["four_arm_box"]
    assert (four["seeds"], float(four["success_mean"]), float(four["success_std"])) == ("2", 0.5, 0.0)
    assert [float(four[f"element_{g}_mean"]) for g in range(4)] == [1.0, 0.5, 0.0, 0.5]
    assert float(rows["box_lift"]["success_mean"]) == pytest.approx(0.3) and rows["box_lift"]["element_0_mean"] == ""
    assert float(rows["box_lift"]["original_mean"]) == pytest.approx(0.2)
    assert rows["four_arm_box"]["original_mean"] == ""
    compare.main([str(tmp_path / "c4"), str(tmp_path / "c4_old"), "--out", str(tmp_path / "e2.png"),
                  "--metric", "element_2"])
    assert float(next(csv.DictReader((tmp_path / "e2.csv").open()))["success_mean"]) == 0.0
    capsys.readouterr()
    assert_each_refused(compare.main, (
        ([str(tmp_path / "c4"), "--out", str(tmp_path / "m.png"), "--metric", "mirrored"],
         f"--metric mirrored: {tmp_path / 'c4'} reports the elements element_0, element_1, element_2, element_3 "
         "(or mean)"),
    ), capsys, kept=tmp_path)


def test_compare_refuses_bad_input_in_one_line(tmp_path, capsys):
    runs = tmp_path / "runs"
    for name, content in (("no_algo", json.dumps({"task": "box_lift", "seed": 0}).encode()),
                          ("latin1", '{"task": "box_lift", "algo": "symdex", "note": "ö"}'.encode("latin-1")),
                          ("cut", b'{"task": "box_lift", "al'), ("fine", json.dumps({"task": "box_lift",
                                                                                  "algo": "symdex"}).encode())):
        (runs / name).mkdir(parents=True)
        (runs / name / "run.json").write_bytes(content)
    (tmp_path / "empty").mkdir()
    (tmp_path / "a_file").write_text("")
    (tmp_path / "taken.png").mkdir()
    (tmp_path / "blocked_table.csv").mkdir()  # where the table beside blocked.png would go
    fine = str(runs / "fine")
    assert_each_refused(compare.main, (
        ([str(tmp_path / "empty")], "holds no symdex.train run (no run.json at or under it)"),
        ([str(runs / "no_algo")], "no_algo/run.json does not name the run's task and algo (KeyError('algo'))"),
        ([str(runs / "latin1")], "latin1/run.json does not name the run's task and algo (UnicodeDecodeError"),
        ([str(runs / "cut")], "cut/run.json does not name the run's task and algo (JSONDecodeError"),
        ([fine], "no evaluations in these runs"),
        ([fine, "--out", str(tmp_path / "curves.pdf")], "--out names the PNG to write (the CSVs go beside it)"),
        ([fine, "--out", str(tmp_path / "a_file" / "compare.png")], "a_file is a file, not a folder"),
        ([fine, "--out", str(tmp_path / "taken.png")], "taken.png is a folder; name the file to write"),
        ([fine, "--metric", "median"], "--metric 'median': expected mean, original, mirrored or element_G"),
        ([fine, "--threshold", "1.5"], "--threshold is a success rate in (0, 1], got 1.5"),
        ([fine, "--threshold", "0"], "--threshold is a success rate in (0, 1], got 0.0"),
        ([fine, "--out", str(tmp_path / "blocked.png")], "blocked_table.csv is a folder; name the file to write"),
    ), capsys, kept=tmp_path)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("algo", tuple(ALGOS))
def test_each_algorithm_trains_box_lift_on_cuda_graphs(algo, tmp_path):
    """On the GPU the env step and every stream's PPO step replay CUDA graphs (a stream that reads
    another's critic captures its actor's step alone); a checkpoint loads and trains on."""
    cfg = dataclasses.replace(load_train_config("cpu_default"), algo=algo, model=TINY_MODEL,
                              runner=dataclasses.asdict(TINY_RUNNER), task_config={"env": {"episode_length": 8}})
    env, runner = build(cfg, num_envs=64, device="cuda", seed=0)
    runner.learn(3)  # the first update warms up and captures
    assert env._graph is not None and all(alg._graph is not None for alg in runner.algorithms.values())
    runner.save(str(tmp_path / "model_3.pt"))
    _, fresh = build(cfg, num_envs=64, device="cuda", seed=1)
    fresh.load(str(tmp_path / "model_3.pt"))
    fresh.learn(2)
    assert fresh.iteration == 5 and all(alg._graph is not None for alg in fresh.algorithms.values())
