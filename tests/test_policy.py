"""Policy files, symdex.eval, and the shipped box-lift policy replayed to success on the CPU."""

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from symdex.eval import main as eval_main
from symdex.experiment import build, load_train_config
from symdex.kernels.randomization import MAX_STAGE
from symdex.learning.checkpoint import CheckpointError
from symdex.policy import build_for_policy, load_policy, save_policy
from refusals import assert_each_refused
from tiny_train import write_tiny_config

POLICIES = Path(__file__).resolve().parents[1] / "policies"
SHIPPED = POLICIES / "box_lift" / "policy.pt"


@pytest.mark.parametrize("task", sorted(path.parent.name for path in POLICIES.glob("*/policy.pt")))
def test_each_shipped_policy_succeeds_from_original_and_mirrored_starts_at_the_last_stage(task):
    """A GPU-trained teacher of policies/<task>/, on the CPU's physics at the last curriculum stage,
    which it was trained through: eight mirror pairs of worlds (orbit mode: world 2i + 1 starts as
    the mirror image of world 2i), one episode each; at least six of the eight succeed from each
    side, with no contact dropped. Which starts fail is the machine's: CPU physics is not bitwise the
    same across processors (docs/results.md), and a pair's two worlds part at the grasp's first
    contacts. At the lowest rate measured on a CPU for box-lift, 0.951, three failures of eight on
    either side would come on about one machine in 90 (starts taken as independent); a policy that
    succeeds from half its starts would pass one time in fifty."""
    policy = load_policy(str(POLICIES / task / "policy.pt"))
    assert policy.train_config().task == task and policy.stage == MAX_STAGE
    env, runner = build_for_policy(policy, num_envs=16, device="cpu", seed=1, orbit=True)
    result = runner.evaluate(env.max_episode_length)
    assert (result.episodes["original"], result.episodes["mirrored"], result.num_unfinished) == (8, 8, 0)
    assert result.num_overflowed == 0, result.describe()
    assert result.success["original"] >= 0.75 and result.success["mirrored"] >= 0.75, result


def test_a_policy_file_round_trips_the_actors_and_the_training_config(tmp_path):
    cfg = load_train_config("cpu_default", ["model.hidden_dims=[16, 16]"])
    env, runner = build(cfg, num_envs=2, device="cpu", seed=0)
    runner.curriculum.stage = 3
    path = tmp_path / "policy.pt"
    save_policy(str(path), runner, cfg, {"iterations": 0})
    policy = load_policy(str(path))
    assert policy.train_config() == cfg and policy.stage == 3 and policy.card == {"iterations": 0}
    env2, runner2 = build_for_policy(policy, num_envs=2, device="cpu", seed=0)
    assert env2.curriculum_stage == 3
    obs = env2.get_observations()
    for name in env.subtask_names:
        with torch.inference_mode():
            torch.testing.assert_close(runner2.algorithms[name].act_inference(obs[name]),
                                       runner.algorithms[name].act_inference(obs[name]), rtol=0, atol=0)


def test_a_training_checkpoint_loads_as_a_policy_and_names_a_missing_config(tmp_path):
    cfg = load_train_config("cpu_default", ["model.hidden_dims=[16, 16]"])
    env, runner = build(cfg, num_envs=2, device="cpu", seed=0)
    bare = tmp_path / "bare.pt"
    runner.save(str(bare))  # as the runner alone saves it: no training config
    with pytest.raises(CheckpointError, match="holds no training config"):
        load_policy(str(bare)).train_config()
    assert load_policy(str(bare)).train_config(cfg) == cfg
    runner.metadata["train_config"] = dataclasses.asdict(cfg)  # what the train CLI adds
    full = tmp_path / "full.pt"
    runner.save(str(full))
    assert load_policy(str(full)).train_config() == cfg


def test_eval_prints_success_on_both_starts_and_one_line_for_bad_input(tmp_path, capsys, monkeypatch):
    """On an untrained policy of 8-step episodes (how well the shipped one does is the test above's)."""
    import warp

    cfg = load_train_config(str(write_tiny_config(tmp_path)))
    _, runner = build(cfg, num_envs=2, device="cpu", seed=0)
    save_policy(str(tmp_path / "untrained.pt"), runner, cfg, {"iterations": 0})
    eval_main(["--checkpoint", str(tmp_path / "untrained.pt"), "--num-envs", "4", "--seed", "3"])
    out = capsys.readouterr().out
    assert "(box_lift, symdex, trained config 'tiny'); 4 worlds on cpu, stage 0, 8-step episodes" in out
    counts = re.search(r"success \d\.\d{3}: original \d\.\d{3} on (\d) starts, mirrored \d\.\d{3} on (\d) "
                       r"\(\d+ s\)", out)
    assert counts and int(counts[1]) + int(counts[2]) == 4, out
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(SHIPPED.read_bytes()[:-10])
    (tmp_path / "side_a.onnx").write_bytes(b"\x08\x08")
    (tmp_path / "latin1.toml").write_bytes('name = "Größe"\n'.encode("latin-1"))
    monkeypatch.setattr(warp, "is_cuda_available", lambda: False)  # as on a machine without a GPU
    shipped = ["--checkpoint", str(SHIPPED)]
    assert_each_refused(eval_main, (
        (["--checkpoint", str(tmp_path / "missing.pt")], "cannot read checkpoint"),
        (["--checkpoint", str(corrupt)], "checksum mismatch"),
        (["--checkpoint", str(tmp_path / "side_a.onnx")], "is an ONNX export"),
        (shipped + ["--config", "cpu_default"],
         "was trained with model.hidden_dims [256, 256, 256], --config cpu_default has [128, 128]"),
        (shipped + ["--config", str(tmp_path / "latin1.toml")], "latin1.toml: not UTF-8 text"),
        (shipped + ["--set", "seed=1"], "--set needs --config"),
        (shipped + ["--device", "cuda"], "Warp finds no CUDA device"),
        (shipped + ["--num-envs", "0"], "argument --num-envs: must be positive, got 0"),
        (shipped + ["--seed", "1.5"], "argument --seed: expected a whole number, got '1.5'"),
        (shipped + ["--stage", "-1"], "argument --stage: must be 0 or more, got -1"),
        (["--num-envs", "2"], "the following arguments are required: --checkpoint"),
    ), capsys, kept=tmp_path)
    with pytest.raises(SystemExit) as stop:  # found by the build (the stages are the env's)
        eval_main(shipped + ["--stage", "11", "--num-envs", "2"])
    assert stop.value.code == 2 and capsys.readouterr().err == "error: curriculum stage must be in 0..10, got 11\n"


def test_eval_says_when_the_simulation_dropped_contacts_in_the_evaluated_episodes(tmp_path, capsys):
    """Room for 8 constraint rows a world, where the box resting on the table alone needs 16: every
    world's episode is simulated wrongly, and the line that gives its success says so."""
    cfg = load_train_config(str(write_tiny_config(tmp_path)), ["task_config.env.sim.solver.njmax=8"])
    _, runner = build(cfg, num_envs=2, device="cpu", seed=0)
    save_policy(str(tmp_path / "cramped.pt"), runner, cfg, {"iterations": 0})
    eval_main(["--checkpoint", str(tmp_path / "cramped.pt"), "--num-envs", "4"])
    assert ("; NOT TO BE TRUSTED: the simulation dropped contacts or constraint rows in 4 of the 4 worlds' episodes "
            "(raise task_config.env.sim.solver.nconmax / njmax)") in capsys.readouterr().out


def test_a_refused_command_prints_its_one_line_alone(tmp_path):
    """A real process: no traceback, and on a machine without a GPU driver no warning from Warp's
    native library before the line (every CPU command started with one)."""
    done = subprocess.run([sys.executable, "-m", "symdex.eval", "--checkpoint", str(tmp_path / "missing.pt")],
                          capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1], timeout=300)
    assert (done.returncode, done.stdout) == (2, "") and done.stderr.startswith("error: cannot read checkpoint")
    assert len(done.stderr.splitlines()) == 1, done.stderr
