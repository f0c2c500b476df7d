"""The runner on the real box-lift env, the train CLI end to end, configs and the benchmark smoke test."""

import dataclasses
import json
import math
import re
import subprocess
import sys
import typing

import numpy as np
import onnx
import pytest
import torch
from onnx.reference import ReferenceEvaluator

from symdex.config import ConfigError, from_dict, load
from symdex.experiment import TrainConfig, build, load_train_config
from symdex.learning import runner as runner_module
from symdex.learning.checkpoint import CheckpointError, read_checkpoint, write_checksummed
from symdex.learning.models import equivariant_actor_critic, mlp_actor_critic
from symdex.learning.ppo import PPOConfig, ppo_learners
from symdex.learning.runner import Runner, RunnerConfig
from symdex.policy import POLICY_FORMAT, load_actors, load_policy
from symdex.runs import runs_newest_first
from symdex.tasks.base import EnvConfig
from symdex.tasks.box_lift import BoxLiftConfig, BoxLiftEnv, BoxLiftRewards
from symdex.train import main
from tests.toy_envs import ToyReachEnv
from refusals import assert_each_refused, files_under
from tiny_train import write_tiny_config

TINY_RUNNER = RunnerConfig(num_steps_per_env=6, eval_interval=0, save_interval=0,
                           ppo=PPOConfig(num_mini_batches=2, num_learning_epochs=2))


def tiny_env(seed: int = 0, rewards: BoxLiftRewards | None = None) -> BoxLiftEnv:
    return BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=2, seed=seed, episode_length=8),
                                    rewards=rewards or BoxLiftRewards()))


def test_runner_trains_box_lift_end_to_end_and_resumes(tmp_path):
    env = tiny_env()
    runner = Runner(env, ppo_learners(equivariant_actor_critic((32, 32), obs_normalization=True)), TINY_RUNNER)
    seen = []
    runner.callbacks.append(lambda it, m: seen.append(m))
    runner.learn(2)
    assert runner.iteration == 2 and len(seen) == 2
    for metrics in seen:
        assert all(math.isfinite(v) or math.isnan(v) for v in metrics.values())
        assert math.isfinite(metrics["reward/side_a"]) and "env/reward/side_a/palm_distance" in metrics
    path = tmp_path / "ckpt.pt"
    runner.save(str(path))

    fresh_env = tiny_env(seed=9)
    fresh = Runner(fresh_env, ppo_learners(equivariant_actor_critic((32, 32), obs_normalization=True)), TINY_RUNNER)
    fresh.load(str(path))
    assert fresh.iteration == 2
    for name in env.subtask_names:
        np.testing.assert_array_equal(fresh_env.get_observations()[name]["policy"].numpy(),
                                      env.get_observations()[name]["policy"].numpy())
        for a, b in zip(runner.algorithms[name].actor.parameters(), fresh.algorithms[name].actor.parameters()):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    # The physics state, the solver's warm start and the RNG counters came back: the same step.
    actions = torch.zeros(2, 44)
    _, r_a, _, _ = env.step(actions)
    _, r_b, _, _ = fresh_env.step(actions)
    torch.testing.assert_close(r_a, r_b, rtol=0, atol=0)


def test_a_resumed_box_lift_run_equals_an_unbroken_one_bit_for_bit(tmp_path):
    """2 iterations, save, load into a fresh runner and env, 2 more: every logged number and every
    network and optimiser tensor equals those of 4 iterations straight (CPU)."""
    def fresh():
        factory = equivariant_actor_critic((32, 32), obs_normalization=True)
        runner = Runner(tiny_env(seed=3), ppo_learners(factory), TINY_RUNNER)
        logged = []
        runner.callbacks.append(lambda iteration, metrics: logged.append(
            {k: v for k, v in metrics.items() if not k.startswith("perf/")}))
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
        differing = [k for k in expected if expected[k] != got[k] and not (math.isnan(expected[k]) and math.isnan(got[k]))]
        assert not differing, {k: (expected[k], got[k]) for k in differing}
    for name in straight.algorithms:
        a, b = straight.algorithms[name].state_dict(), resumed.algorithms[name].state_dict()
        for part in ("actor", "critic"):
            for key in a[part]:
                assert torch.equal(a[part][key], b[part][key]), (name, part, key)
        assert a["actor_optimizer"]["state"].keys() == b["actor_optimizer"]["state"].keys()
        for index, values in a["actor_optimizer"]["state"].items():
            for key, value in values.items():
                assert torch.equal(value, b["actor_optimizer"]["state"][index][key]), (name, index, key)


def test_resuming_with_other_task_settings_is_refused(tmp_path):
    """A changed reward weight would silently change what a resumed run optimises; the seed may
    differ (the checkpoint's env state restores it), as in the resume test above."""
    factory = equivariant_actor_critic((32, 32), obs_normalization=True)
    path = tmp_path / "ckpt.pt"
    Runner(tiny_env(), ppo_learners(factory), TINY_RUNNER).save(str(path))
    changed = Runner(tiny_env(rewards=BoxLiftRewards(progress=50.0)), ppo_learners(factory), TINY_RUNNER)
    with pytest.raises(CheckpointError, match=r"env config differs in \['rewards.progress: saved 100.0, now 50.0'\]"):
        changed.load(str(path))
    with pytest.warns(UserWarning, match="resuming with this run's env config"):
        changed.load(str(path), allow_config_change=True)
    assert changed.env.config.rewards.progress == 50.0


def test_a_checkpoint_from_before_env_configs_were_saved_loads_with_a_warning(tmp_path, monkeypatch):
    factory = equivariant_actor_critic((32, 32), obs_normalization=True)
    path = tmp_path / "old.pt"

    @typing.runtime_checkable
    class Unconfigured(typing.Protocol):
        never_present: int

    with monkeypatch.context() as patch:  # what a runner before ConfiguredEnv wrote
        patch.setattr(runner_module, "ConfiguredEnv", Unconfigured)
        Runner(tiny_env(), ppo_learners(factory), TINY_RUNNER).save(str(path))
    reweighted = Runner(tiny_env(rewards=BoxLiftRewards(progress=50.0)), ppo_learners(factory), TINY_RUNNER)
    with pytest.warns(UserWarning, match="saved without its env config"):
        reweighted.load(str(path))


def test_the_rollout_stores_the_observation_each_action_was_drawn_from():
    """The env's kernels rewrite its observation buffers every step; the storage must still pair each
    action with the observation it was sampled from, so that the update's policy on the stored
    observations is the rollout's policy (zero KL, equal log-probs and values before any step)."""
    env = tiny_env()
    runner = Runner(env, ppo_learners(equivariant_actor_critic((32, 32), obs_normalization=True)), TINY_RUNNER)
    runner._rollout()
    for name, alg in runner.algorithms.items():
        st = alg.storage
        with torch.no_grad():
            dist = alg.actor.distribution(st.observations["policy"])
            values = alg.value(st.observations["critic"])
        torch.testing.assert_close(dist.mean, st.distribution_params[0], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(dist.log_prob(st.actions).sum(-1, keepdim=True), st.actions_log_prob,
                                   rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(values, st.values, rtol=1e-5, atol=1e-5)
        assert not torch.equal(st.observations["policy"][0], st.observations["policy"][1])  # the obs did move


def test_observations_handed_out_stay_valid_after_the_next_step():
    env = tiny_env()
    obs = env.get_observations()
    kept = obs.clone()
    _, _, _, extras = env.step(torch.rand(2, 44) * 2 - 1)
    final = extras["final_observations"].clone()
    env.step(torch.rand(2, 44) * 2 - 1)
    for name in env.subtask_names:
        for key in ("policy", "critic"):
            torch.testing.assert_close(obs[name][key], kept[name][key], rtol=0, atol=0)
            torch.testing.assert_close(extras["final_observations"][name][key], final[name][key], rtol=0, atol=0)


def test_train_cli_runs_again_and_again_resumes_and_writes_matching_onnx_policies(tmp_path, capsys):
    """The README's first command, twice in a row: each run in a folder of its own, named by its
    start, beside the other; --resume auto continues the newest from its newest intact checkpoint."""
    config = write_tiny_config(tmp_path, max_iterations=2)
    again = ["--config", str(config), "--set", f'log_dir="{tmp_path / "runs"}"', "--seed", "3"]
    main(again + ["--dashboard", "0"])
    main(again)
    out = capsys.readouterr().out
    assert "training dashboard: http://127.0.0.1:" in out and out.count("evaluation: success") == 2
    totals = re.findall(r"symdex: \d+ s in all, (\d+ s of it compiling Warp's kernels|Warp's kernels loaded)", out)
    assert len(totals) == 2, out
    second, first = runs_newest_first(tmp_path / "runs" / "tiny")
    for run in (first, second):
        assert (run / "checkpoints" / "model_2.pt").is_file() and (run / "run.json").is_file()
        assert any((run / "tensorboard").iterdir()) and f"logs in {run}" in out
    env = tiny_env()
    runner = Runner(env, ppo_learners(equivariant_actor_critic((16, 16), obs_normalization=True)),
                                dataclasses.replace(TINY_RUNNER, num_steps_per_env=4, eval_steps=8, save_interval=1))
    runner.load(str(first / "checkpoints" / "model_2.pt"))  # the tiny config's, built by hand: only the seed differs
    obs = env.get_observations()
    for name in env.subtask_names:
        session = ReferenceEvaluator(onnx.load(str(first / "export" / f"{name}.onnx")))
        x = obs[name]["policy"].numpy()
        expected = runner.algorithms[name].actor(torch.as_tensor(x)).detach().numpy()
        np.testing.assert_allclose(session.run(None, {"obs": x})[0], expected, atol=1e-5)

    # Another seed resumes too (the checkpoint restores the RNG states); the damaged newest is passed over.
    first_run = files_under(first)
    damaged = second / "checkpoints" / "model_2.pt"
    damaged.write_bytes(damaged.read_bytes()[:-9])
    main(again[:4] + ["--resume", "auto", "--seed", "4"])
    out = capsys.readouterr().out
    assert f"symdex: passing over a damaged checkpoint: {damaged} is corrupt: checksum mismatch" in out
    assert f"resumed from {second / 'checkpoints' / 'model_1.pt'} at iteration 1" in out
    assert read_checkpoint(str(damaged))["iteration"] == 2 and files_under(first) == first_run
    # Another setting is refused, and then allowed if asked for, naming the difference.
    with pytest.raises(SystemExit) as refused:
        main(again + ["--resume", "auto", "--set", "task_config.rewards.progress=50.0"])
    assert refused.value.code == 2 and "rewards.progress" in capsys.readouterr().err
    changed = tmp_path / "changed.toml"
    changed.write_text(config.read_text().replace("num_mini_batches = 2",
                                                  'num_mini_batches = 2\nschedule = "adaptive"'))
    changed_again = ["--config", str(changed), *again[2:], "--resume", "auto"]
    with pytest.raises(SystemExit) as refused:
        main(changed_again)
    assert refused.value.code == 2 and "ppo.schedule" in capsys.readouterr().err
    main(changed_again + ["--allow-config-change"])
    out = capsys.readouterr().out
    assert f"symdex: {damaged}: resuming with this run's config [\"ppo.schedule: saved 'fixed', now 'adaptive'\"]" in out
    assert f"resumed from {damaged} at iteration 2" in out
    assert files_under(first) == first_run


def fake_checkpoint(path, train_config=None, **payload):
    """A checksummed file with only what the checks before the build read: they must not need one."""
    write_checksummed(str(path), {"format_version": 1, "metadata": {"train_config": train_config}, **payload})


def test_bad_input_stops_the_train_cli_before_the_build_in_one_line(tmp_path, capsys, monkeypatch):
    import warp

    def build_called(*args, **kwargs):
        raise AssertionError("the env was built")

    monkeypatch.setattr("symdex.train.build", build_called)
    monkeypatch.setattr(warp, "is_cuda_available", lambda: False)  # as on a machine without a GPU
    config = write_tiny_config(tmp_path)
    tiny = dataclasses.asdict(load_train_config(str(config)))
    existing = tmp_path / "existing"
    (existing / "checkpoints").mkdir(parents=True)
    fake_checkpoint(existing / "checkpoints" / "model_3.pt", tiny)
    fake_checkpoint(existing / "checkpoints" / "model_5.pt", tiny)
    (existing / "export").mkdir()
    (existing / "export" / "policy.pt").write_bytes(b"the run's policy")
    damaged = tmp_path / "damaged" / "checkpoints"
    damaged.mkdir(parents=True)
    (damaged / "model_1.pt").write_bytes(b"cut short")
    fake_checkpoint(tmp_path / "mlp.pt", {**tiny, "algo": "symdex-mlp"})
    fake_checkpoint(tmp_path / "wide.pt", {**tiny, "model": {**tiny["model"], "hidden_dims": (64, 64)}})
    write_checksummed(str(tmp_path / "policy.pt"), {"format": POLICY_FORMAT})
    (tmp_path / "a_file").write_text("")
    (tmp_path / "latin1.toml").write_bytes('description = "Größe"\n'.encode("latin-1"))
    run = ["--config", str(config), "--log-dir", str(tmp_path / "run")]
    assert_each_refused(main, (
        (["--config", str(config), "--log-dir", str(existing)],
         "already holds a run (model_5.pt): --resume auto continues it; another --log-dir, or none"),
        (["--config", str(config), "--log-dir", str(existing), "--resume",
          str(existing / "checkpoints" / "model_3.pt")],
         "model_3.pt is not its run's newest checkpoint (model_5.pt is): continuing it there would overwrite"),
        (["--config", str(config), "--log-dir", str(existing), "--resume", str(tmp_path / "wide.pt")],
         "holds another run (model_5.pt): continuing"),
        (["--config", str(config), "--log-dir", str(tmp_path / "damaged"), "--resume", "auto"],
         "checkpoints is intact (" + str(damaged / "model_1.pt") + " is not a SYMDEX checkpoint (bad header))"),
        (["--config", str(config), "--log-dir", str(existing), "--max-iterations", "0"],
         "argument --max-iterations: must be positive, got 0"),
        (run + ["--max-iterations", "-3"], "argument --max-iterations: must be positive, got -3"),
        (run + ["--set", "max_iterations=0"], "tiny.toml.max_iterations must be >= 1, got 0"),
        (run + ["--num-envs", "0"], "argument --num-envs: must be positive, got 0"),
        (run + ["--num-envs", "two"], "argument --num-envs: expected a whole number, got 'two'"),
        (run + ["--dashboard", "70000"], "argument --dashboard: a port is 0 (any free one) to 65535, got 70000"),
        (run + ["--algo", "ppo"], "argument --algo: invalid choice: 'ppo'"),
        (run + ["--iterations", "3"], "unrecognized arguments: --iterations 3"),
        (["--config", str(tmp_path / "latin1.toml")], "latin1.toml: not UTF-8 text (byte 17 is 0xf6)"),
        (run + ["--device", "cuda"],
         "--device 'cuda', but Warp finds no CUDA device on this machine; use --device cpu"),
        (["--config", "box_lift", "--log-dir", str(tmp_path / "run")],
         "config 'box_lift' sets task_config.env.device = 'cuda', but Warp finds no CUDA device"),
        (["--config", str(config), "--log-dir", str(tmp_path / "a_file" / "run")], "a_file is a file, not a folder"),
        (run + ["--resume", str(tmp_path / "missing.pt")], "cannot resume: cannot read checkpoint"),
        (run + ["--resume", str(tmp_path / "policy.pt")], "is a policy file"),
        (run + ["--resume", str(tmp_path / "mlp.pt")], "was trained with --algo symdex-mlp, this run is symdex"),
        (run + ["--resume", str(tmp_path / "wide.pt")], "model.hidden_dims [64, 64], this run has [16, 16]"),
    ), capsys, kept=tmp_path)
    with pytest.raises(ConfigError, match=r"tiny.task_config.env.num_envs must be >= 1, got 0"):  # set in a config
        build(load_train_config(str(config), ["task_config.env.num_envs=0"]), None, None, None)


def test_a_checkpoint_of_other_networks_is_refused_in_one_line(tmp_path):
    """A checkpoint without the train CLI's config (nothing to compare before the load): the load
    says the networks differ and in what, not torch's list of every tensor."""
    runner_config = RunnerConfig(num_steps_per_env=4, eval_interval=0, ppo=PPOConfig(num_mini_batches=2))
    path = str(tmp_path / "model_0.pt")
    Runner(ToyReachEnv(num_envs=4), ppo_learners(mlp_actor_critic((16, 16))), runner_config).save(path)
    other = Runner(ToyReachEnv(num_envs=4), ppo_learners(mlp_actor_critic((32, 32, 32))), runner_config)
    with pytest.raises(CheckpointError) as refused:
        other.load(path)
    with pytest.raises(CheckpointError) as actors_refused:
        load_actors(load_policy(path), other.env.subtasks, {n: a.actor for n, a in other.algorithms.items()})
    for error in (refused.value, actors_refused.value):
        assert "\n" not in str(error) and "trained with another --algo or model settings?" in str(error)
    assert "(actor: 6 tensors of other shapes (e.g. mlp.0.weight saved [16, 4], here [32, 4]) and 2 missing " \
           "(e.g. mlp.6.weight); critic: " in str(refused.value), refused.value


def test_a_first_run_says_that_it_compiles_kernels(tmp_path, capsys, monkeypatch):
    import warp

    from symdex.preflight import announce_kernel_builds

    warp.init()  # it sets the cache folder
    monkeypatch.setattr(warp.config, "kernel_cache_dir", str(tmp_path))
    announce_kernel_builds()
    assert "has none of symdex's kernels cached" in capsys.readouterr().out
    (tmp_path / "wp_symdex.kernels.actions_00f1e05").mkdir()
    announce_kernel_builds()
    assert capsys.readouterr().out == ""


def test_a_corrupt_checkpoint_stops_the_cli_with_a_clear_message(tmp_path):
    config = write_tiny_config(tmp_path)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit) as stop:
        main(["--config", str(config), "--log-dir", str(tmp_path / "run"), "--resume", str(bad)])
    assert stop.value.code == 2


def test_command_line_settings_override_the_config():
    cfg = load_train_config("box_lift", ["task_config.rewards.progress=50.0", "runner.ppo.actor_lr=1e-4",
                                         "model.hidden_dims=[32, 32]", "task_config.env.device=cpu"])
    assert cfg.runner["ppo"]["actor_lr"] == 1e-4 and cfg.runner["ppo"]["critic_lr"] == 5e-4  # the rest stays
    assert cfg.model.hidden_dims == (32, 32) and cfg.task_config["env"]["num_envs"] == 4096
    env, runner = build(cfg, num_envs=2, device=None, seed=None)
    assert env.config.rewards.progress == 50.0 and env.config.rewards.box_rotation == 4.0
    assert str(env.sim.device) == "cpu" and runner.cfg.ppo.actor_lr == 1e-4
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        load_train_config("box_lift", ["runner.ppo.actor_lr"])
    with pytest.raises(ConfigError, match="max_iterations: expected int, got 'many'"):
        load_train_config("box_lift", ["max_iterations=many"])
    with pytest.raises(ConfigError, match="model.hidden_dims is a value, not a table"):
        load_train_config("box_lift", ["model.hidden_dims.width=3"])
    with pytest.raises(ConfigError, match="neither TOML nor a bare word"):
        load_train_config("box_lift", ["runner.ppo.actor_lr=.5"])
    with pytest.raises(ConfigError, match="set its keys one by one"):
        load_train_config("box_lift", ["task_config.rewards={box_rotation = 2.0}"])
    misspelt = load_train_config("box_lift", ["task_config.rewards.progres=100.0"])
    with pytest.raises(ConfigError, match="unknown key.*progres"):
        build(misspelt, num_envs=2, device="cpu", seed=None)


def test_configs_are_loaded_strictly(tmp_path):
    for name in ("cpu_default", "box_lift"):
        cfg = load_train_config(name)
        assert isinstance(cfg, TrainConfig) and cfg.task == "box_lift"
    paper = load_train_config("box_lift")
    assert paper.task_config["env"]["num_envs"] == 4096 and paper.runner["ppo"]["clip_param"] == 0.15
    bad = tmp_path / "bad.toml"
    bad.write_text('task = "box_lift"\nmax_iteratons = 3\n')
    with pytest.raises(ConfigError, match="unknown key.*max_iteratons"):
        load_train_config(str(bad))
    bad.write_text("task = [unclosed\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_train_config(str(bad))
    with pytest.raises(ConfigError, match=r"not found.*available in configs/: \[.*'box_lift'"):
        load_train_config("no_such_config")
    with pytest.raises(ConfigError, match="expected a number"):
        from_dict(BoxLiftConfig, {"goal_tolerance": "near"})
    with pytest.raises(ConfigError, match=r"env\.num_envs: expected int"):
        from_dict(BoxLiftConfig, {"env": {"num_envs": 2.5}})
    with pytest.raises(ConfigError, match="mirror_probability"):
        from_dict(BoxLiftConfig, {"env": {"mirror_probability": 2.0}})
    with pytest.raises(ConfigError, match="not found"):
        load(BoxLiftConfig, tmp_path / "missing.toml")


def test_benchmark_runs_on_cpu():
    """Every measurement, on networks and updates small enough for a smoke test (the paper's: 64
    minibatch steps of [256, 256, 256] networks an update, a minute and a half on 2 cores)."""
    from symdex.bench import measure_random, table

    row = measure_random("box_lift", 4, "cpu", repeats=1, horizon=4, iterations=1, hidden_dims=(16, 16),
                         ppo=PPOConfig(num_mini_batches=2, num_learning_epochs=1))
    for key in ("a_physics_env_steps_per_s", "b_env_env_steps_per_s", "c_inference_env_steps_per_s",
                "rollout_env_steps_per_s", "d_update_env_steps_per_s", "e_train_env_steps_per_s"):
        assert row[key] > 0
    assert row["rollout_beyond_env_step_ms"] == pytest.approx(1e3 * row["rollout_s"] / 4 - row["env_step_ms"])
    assert "(b) env step" in table([row]) and "rollout - (b), ms a step" in table([row])


def test_the_update_profile_splits_one_updates_time_by_kind_of_kernel():
    """On the CPU it counts the operators' own times; on CUDA the kernels', named as below."""
    from symdex.bench import measure_random, update_kind, update_profile_table

    row = measure_random("box_lift", 4, "cpu", repeats=1, horizon=4, iterations=1, profile=True, hidden_dims=(16, 16),
                         ppo=PPOConfig(num_mini_batches=2, num_learning_epochs=1))
    profile = row["update_profile"]
    assert sum(profile["kinds"].values()) == pytest.approx(profile["device_ms"])
    assert profile["kinds"]["matrix products"] > 0 and profile["kinds"]["optimiser"] > 0, profile["kinds"]
    assert 0 < profile["device_ms"] <= profile["wall_ms"]  # the operators' own times do not overlap
    assert "| matrix products |" in update_profile_table([row])
    assert [update_kind(name) for name in (
        "sm90_xmma_gemm_f32f32_tf32f32_f32_nt_n_tilesize128x128x32_warpgroupsize1x1x1_execute_kernel__5x_cublas",
        "void at::native::index_elementwise_kernel<128, 4, at::native::gpu_index_kernel<...> >",
        "void at_cuda_detail::cub::DeviceRadixSortOnesweepKernel<...>",
        "void at::native::(anonymous namespace)::multi_tensor_apply_kernel<at::native::FusedAdamMathFunctor<...> >",
        "void at::native::reduce_kernel<512, 1, at::native::ReduceOp<float, at::native::MeanOps<float, float> > >",
        "Memcpy DtoD (Device -> Device)",
        "void at::native::vectorized_elementwise_kernel<4, at::native::elu_kernel(...)::{lambda(float)#1}, ...>",
    )] == ["matrix products", "indexing and sorting", "indexing and sorting", "optimiser", "reductions",
           "memory copies and sets", "elementwise and other"]


def test_policy_benchmark_measures_the_policy_state_and_each_variant_with_its_own_settings():
    from symdex.bench import measure_policy, pair_table, phase_table
    from symdex.policy import load_policy

    policy = load_policy("policies/box_lift/policy.pt")
    small = ["runner.num_steps_per_env=4", "runner.ppo.num_mini_batches=2", "runner.ppo.num_learning_epochs=1"]
    rows = [measure_policy(policy, name, small + settings, 4, "cpu", repeats=1, warm_steps=2, iterations=1,
                           stage=None, evaluate=False, profile=False)
            for name, settings in (("plain", []), ("two iterations", ["task_config.env.sim.solver.iterations=2"]))]
    plain, capped = rows
    assert plain["stage"] == policy.stage and plain["contacts_mean"] > 0
    assert plain["physics_step_ms"] == plain["phases_ms"]["physics"] > 0
    assert set(plain["phases_ms"]) == {"actions", "physics", "success and rewards", "final observations", "resets",
                                       "observations"}
    assert plain["solver"]["iterations"] != 2 and capped["solver"]["iterations"] == 2
    assert "| physics |" in phase_table(rows)
    # Two steps in, the box still rests on the table on its four corners and the fingers reach it;
    # every contact is counted once, and robot parts are named by their role.
    by_pair = plain["contacts_by_pair"]
    assert sum(by_pair.values()) == pytest.approx(plain["contacts_mean"])
    assert by_pair["box / table"] == 4.0 and by_pair["box / finger link"] > 0, by_pair
    assert set(" / ".join(by_pair).split(" / ")) <= {"box", "table", "palm", "arm", "fingertip", "finger link"}
    assert "| box / finger link |" in pair_table(rows)


def test_the_benchmark_checks_its_command_line_before_measuring(tmp_path, capsys, monkeypatch):
    import warp

    from symdex import bench

    for measure in ("measure_random", "measure_policy"):
        monkeypatch.setattr(bench, measure, lambda *args: pytest.fail("measured"))
    monkeypatch.setattr(warp, "is_cuda_available", lambda: False)  # as on a machine without a GPU
    (tmp_path / "rows.json").write_text("the last measurements")
    (tmp_path / "a_file").write_text("")
    cpu = ["--device", "cpu"]
    assert_each_refused(bench.main, (
        (cpu + ["--num-envs", "64", "0"], "argument --num-envs: must be positive, got 0"),
        (cpu + ["--num-envs", "many"], "argument --num-envs: expected a whole number, got 'many'"),
        (cpu + ["--repeats", "0"], "argument --repeats: must be positive, got 0"),
        (cpu + ["--horizon", "-4"], "argument --horizon: must be positive, got -4"),
        (cpu + ["--iterations", "0"], "argument --iterations: must be positive, got 0"),
        (cpu + ["--task", "box_lfit"], "--task 'box_lfit' is not a task; choose from ['bowl_stir', 'box_lift'"),
        ([], "--device 'cuda', but Warp finds no CUDA device on this machine; use --device cpu"),
        (cpu + ["--json", str(tmp_path)], f"--json {tmp_path} is a folder; name the file to write"),
        (cpu + ["--json", str(tmp_path / "a_file" / "rows.json")], "a_file is a file, not a folder"),
        (cpu + ["--warm-steps", "-1"], "argument --warm-steps: must be 0 or more, got -1"),
        (cpu + ["--variant", "fewer iterations"], "argument --variant: expected NAME:KEY=VALUE[,KEY=VALUE...]"),
        (cpu + ["--policy", "--variant", "same:"], "argument --variant: expected NAME:KEY=VALUE[,KEY=VALUE...]"),
        (cpu + ["--set", "task_config.env.sim.solver.iterations=2"],
         "--set only shapes the policy's rows: add --policy (alone, the shipped box-lift policy)"),
        (cpu + ["--evaluate", "--stage", "3", "--warm-steps", "5", "--random"],
         "--random, --stage, --warm-steps, --evaluate only shape the policy's rows: add --policy"),
        (cpu + ["--policy", "--task", "handover", "--horizon", "8"],
         "--task, --horizon only shape the random-action rows, which --policy leaves out unless --random"),
        (cpu + ["--policy", str(tmp_path / "missing.pt")], "--policy: cannot read checkpoint"),
        (cpu + ["--policy", str(tmp_path / "rows.json")], f"--policy: {tmp_path / 'rows.json'} is not a SYMDEX"),
        (cpu + ["--policy", "--variant", "v:task_config.env.sim.solver.iteration=2"], "unknown key(s) ['iteration']"),
        (cpu + ["--policy", "--variant", "v:task_config.env.sim.native_ccd=false"],
         "box_lift.task_config.env.sim: unknown key(s) ['native_ccd']; valid keys are ['actions',"),
        (cpu + ["--policy", "--variant", "v:task_config.env.sim.solver.iterations=many"],
         "box_lift.task_config.env.sim.solver.iterations: expected int, got 'many'"),
        (cpu + ["--policy", "--set", "task_config.env.sim.solver.iterations"], "expected KEY=VALUE"),
        (cpu + ["--policy", "--set", "task=foo"], "unknown task 'foo'"),
        (cpu + ["--policy", "--stage", "11"], "--stage 11: the curriculum's stages are 0..10"),
    ), capsys, kept=tmp_path)
    monkeypatch.setattr(bench, "measure_random", lambda task, num_envs, device, repeats, horizon, *args:
                        {"variant": task, "num_envs": num_envs, "horizon": horizon})
    monkeypatch.setattr(bench, "measure_policy", lambda policy, name, settings, num_envs, device, repeats, warm_steps,
                        *args: {"variant": name, "num_envs": num_envs, "settings": settings, "warm_steps": warm_steps})
    rows = tmp_path / "new" / "rows.json"
    bench.main(cpu + ["--num-envs", "4", "--json", str(rows)])
    assert json.loads(rows.read_text())["rows"] == [{"variant": "box_lift", "num_envs": 4, "horizon": 64}]
    two = "task_config.env.sim.solver.iterations=2"
    for warm_steps in ([], ["--warm-steps", "5"]):
        bench.main(cpu + ["--num-envs", "4", "--json", str(rows), "--policy", "--variant", f"two:{two}", *warm_steps])
        assert json.loads(rows.read_text())["rows"] == [
            {"variant": variant, "num_envs": 4, "settings": settings, "warm_steps": 5 if warm_steps else 40}
            for variant, settings in (("policy's config", []), ("two", [two]))]


def test_a_benchmark_row_that_fails_is_one_line_and_the_rows_after_it_are_still_measured(tmp_path, capsys, monkeypatch):
    """Call 28 lost its printed tables to one variant's traceback: a failed row is reported in one
    line (when it fails and again at the end, exit status 1), and the next rows are measured and kept."""
    from symdex import bench

    def measure_policy(policy, name, settings, num_envs, *args):
        if name == "broken":
            raise RuntimeError("subtask 'side_a': CUDA graph capture of the rollout's sampling failed\nmore detail")
        return {"variant": name, "num_envs": num_envs}

    monkeypatch.setattr(bench, "measure_policy", measure_policy)
    rows, two = tmp_path / "rows.json", "task_config.env.sim.solver.iterations=2"
    with pytest.raises(SystemExit) as ended:
        bench.main(["--device", "cpu", "--num-envs", "4", "--json", str(rows), "--policy",
                    "--variant", f"broken:{two}", "--variant", f"after:{two}"])
    assert ended.value.code == 1
    assert [row["variant"] for row in json.loads(rows.read_text())["rows"]] == ["policy's config", "after"]
    out, err = capsys.readouterr()
    line = "error: broken at 4 worlds failed: RuntimeError: subtask 'side_a': CUDA graph capture of the rollout's sampling failed"
    assert err.splitlines() == [line, line]
    assert "| after |" in out


def test_a_failed_update_stops_the_train_cli_in_one_line_and_keeps_the_iterations(tmp_path, capsys, monkeypatch):
    """A NaN in the third update (the runner has undone it and dropped its rollout) ends the run with
    one line naming it, after saving the two iterations done since the last checkpoint; the run
    resumes from there."""
    from symdex.learning.ppo import NonFiniteError, SubtaskPPO

    config = write_tiny_config(tmp_path, max_iterations=4)
    config.write_text(config.read_text().replace("save_interval = 1", "save_interval = 0"))
    run = tmp_path / "run"
    real_update, updates = SubtaskPPO.update, []

    def update(self):
        updates.append(self.name)
        if len(updates) == 5:  # two subtasks an iteration: the first subtask of the third
            raise NonFiniteError(self.name, "value loss", 0)
        return real_update(self)

    monkeypatch.setattr(SubtaskPPO, "update", update)
    with pytest.raises(SystemExit) as stopped:
        main(["--config", str(config), "--log-dir", str(run)])
    err = capsys.readouterr().err.strip().splitlines()
    saved = run / "checkpoints" / "model_2.pt"
    assert stopped.value.code == 1 and err == [
        f"error: training stopped at iteration 2: non-finite value loss for subtask 'side_a', first in world 0; "
        f"saved {saved} (--resume auto continues from it)"]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["model_2.pt"]
    monkeypatch.setattr(SubtaskPPO, "update", real_update)
    main(["--config", str(config), "--log-dir", str(run), "--resume", "auto"])
    out = capsys.readouterr().out
    assert f"resumed from {saved} at iteration 2" in out and (run / "checkpoints" / "model_4.pt").is_file()


def test_a_rollout_that_cannot_be_recorded_stops_the_train_cli_in_one_line_and_keeps_the_iterations(
        tmp_path, capsys, monkeypatch):
    """runner.ppo.cuda_graph_act's capture failing (on CUDA; raised by hand here) at the third
    iteration's first step: one line that says how to go on, the two iterations saved."""
    from symdex.learning.ppo import RolloutCaptureError, SubtaskPPO

    config = write_tiny_config(tmp_path, max_iterations=4)
    config.write_text(config.read_text().replace("save_interval = 1", "save_interval = 0"))
    run = tmp_path / "run"
    real_act, steps = SubtaskPPO.act, []

    def act(self, obs):
        steps.append(self.name)
        if len(steps) == 2 * 4 * 2 + 1:  # two subtasks a step, four steps an iteration
            raise RolloutCaptureError("subtask 'side_a': CUDA graph capture of the rollout's sampling failed (why)")
        return real_act(self, obs)

    monkeypatch.setattr(SubtaskPPO, "act", act)
    with pytest.raises(SystemExit) as stopped:
        main(["--config", str(config), "--log-dir", str(run)])
    saved = run / "checkpoints" / "model_2.pt"
    assert stopped.value.code == 1 and capsys.readouterr().err.strip().splitlines() == [
        "error: training stopped at iteration 2: subtask 'side_a': CUDA graph capture of the rollout's sampling "
        f"failed (why); saved {saved} (--resume auto continues from it)"]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["model_2.pt"]


def test_sigterm_saves_a_checkpoint_and_exports(tmp_path):
    import os
    import signal
    import time

    config = write_tiny_config(tmp_path)
    config.write_text(config.read_text().replace("max_iterations = 1", "max_iterations = 10000")
                      .replace("save_interval = 1", "save_interval = 0"))
    run = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "symdex.train", "--config", str(config), "--log-dir", str(run)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 240
    for line in process.stdout:
        if line.startswith("iter ") or time.time() > deadline:
            break
    os.kill(process.pid, signal.SIGTERM)
    out, _ = process.communicate(timeout=240)
    assert process.returncode == 0, out
    assert "SIGTERM received" in out and "stopped at iteration" in out
    assert list((run / "checkpoints").glob("model_*.pt"))
    assert all((run / "export" / f"side_{side}.{kind}").is_file() for side in "ab" for kind in ("onnx", "pt"))
    # A newcomer's first run ends with the export: the ONNX exporter's progress, warnings and logging
    # (some printed once per process) would be its last lines. The run's own lines alone follow the stop.
    ending = out[out.index("stopped at iteration"):].splitlines()[1:]
    own = re.compile(r"evaluation: success |[\w ]+: first \d+ iterations |exported |symdex: \d+ s in all, ")
    assert ending and all(own.match(line) for line in ending), ending


def test_algorithms_select_networks_and_augmentation(tmp_path):
    from symdex.learning.equivariant import EquivariantGaussianActor

    cfg = load_train_config(str(write_tiny_config(tmp_path)))
    for algo, equivariant, augmented in (("symdex", True, False), ("symdex-mlp", False, False),
                                         ("symdex-aug", False, True)):
        _, runner = build(dataclasses.replace(cfg, algo=algo), num_envs=2, device="cpu", seed=0)
        for alg in runner.algorithms.values():
            assert isinstance(alg.actor, EquivariantGaussianActor) == equivariant
            assert alg.cfg.symmetry_augmentation == augmented


def test_fixed_length_tuples_are_read_from_toml_and_set():
    """A goal, reset range or ready pose given in a config or with --set (a TOML list) becomes the
    task's tuple, value by value in order; a list of the wrong length names the key."""
    cfg = load_train_config("box_lift", ["task_config.goal=[0.1, 0.0, 0.2]",
                                         "task_config.randomization.box_x=[0.05, 0.15]",
                                         "task_config.ready_arm_q=[0.9, -0.7, -0.5, 1.0, 1.7, 0.2]"])
    task = from_dict(BoxLiftConfig, cfg.task_config)
    assert task.goal == (0.1, 0.0, 0.2) and task.randomization.box_x == (0.05, 0.15)
    assert task.ready_arm_q == (0.9, -0.7, -0.5, 1.0, 1.7, 0.2)
    with pytest.raises(ConfigError, match=r"task_config.goal: expected 3 values, got 2"):
        from_dict(BoxLiftConfig, {"goal": [0.1, 0.2]}, "task_config")


@pytest.mark.slow
def test_the_cpu_default_visibly_learns(tmp_path, capsys):
    """The README's first command (~5 minutes on 2 cores): the palms close in on their grasp points
    and worlds with both palms in the reward's gate appear, as its last lines report (seeds 0-2:
    0.19-0.20 -> 0.11-0.14 m, 0.00 -> 0.31-0.51 of worlds aligned)."""
    main(["--seed", "0", "--log-dir", str(tmp_path / "run")])
    out = capsys.readouterr().out
    measured = {}
    for name in ("palm_distance", "both_aligned"):
        line = next(line for line in out.splitlines() if line.startswith(f"{name}: first"))
        first, last = (float(part.split()[-1]) for part in line.split("->"))
        measured[name] = (first, last)
    (distance_first, distance_last), (aligned_first, aligned_last) = measured.values()
    assert distance_last < 0.85 * distance_first, measured
    assert aligned_first < 0.02 and aligned_last > 0.25, measured


def test_a_checkpoint_from_before_the_solver_state_and_the_group_element_resumes(tmp_path):
    """The shipped GPU run's checkpoints keep a mirrored flag and no solver warm start: they load,
    the flag as the group element, the solver cold (with a warning)."""
    factory = equivariant_actor_critic((32, 32), obs_normalization=True)
    saved = Runner(tiny_env(seed=3), ppo_learners(factory), TINY_RUNNER)
    saved.learn(1)
    saved.save(str(tmp_path / "new.pt"))
    state = read_checkpoint(str(tmp_path / "new.pt"))
    env_state = state["env"]
    element = env_state.pop("element")
    env_state.pop("solver_qacc_warmstart")
    env_state["mirrored"] = element.bool()
    write_checksummed(str(tmp_path / "old.pt"), state)
    resumed = Runner(tiny_env(seed=4), ppo_learners(factory), TINY_RUNNER)
    with pytest.warns(UserWarning, match="cold solver"):
        resumed.load(str(tmp_path / "old.pt"))
    np.testing.assert_array_equal(resumed.env.element.numpy(), element.numpy())
    assert resumed.iteration == 1
