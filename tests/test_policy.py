"""Policy files, symdex.eval, and the shipped box-lift policy replayed to success on the CPU."""

import dataclasses
from pathlib import Path

import pytest
import torch

from symdex.eval import main as eval_main
from symdex.experiment import build, load_train_config
from symdex.learning.checkpoint import CheckpointError
from symdex.policy import build_for_policy, load_policy, save_policy

SHIPPED = Path(__file__).resolve().parents[1] / "policies" / "box_lift" / "policy.pt"


def test_the_shipped_box_lift_policy_lifts_the_box_from_original_and_mirrored_starts():
    """The GPU-trained policy, on the CPU's physics at its curriculum stage (the last): four mirror
    pairs of worlds (orbit mode: world 2i + 1 starts as the mirror image of world 2i), one episode
    each; at least three of the four succeed from each side (it succeeds in ~98 % of episodes, and a
    pair's two worlds part at the grasp's first contacts, so one pair may split)."""
    policy = load_policy(str(SHIPPED))
    env, runner = build_for_policy(policy, num_envs=8, device="cpu", seed=1, orbit=True)
    result = runner.evaluate(env.max_episode_length)
    assert (result.episodes["original"], result.episodes["mirrored"], result.num_unfinished) == (4, 4, 0)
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
    import warp

    eval_main(["--checkpoint", str(SHIPPED), "--num-envs", "2", "--seed", "3"])
    out = capsys.readouterr().out
    assert "success 1.000: original 1.000 on" in out and "mirrored 1.000 on" in out
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(SHIPPED.read_bytes()[:-10])
    (tmp_path / "side_a.onnx").write_bytes(b"\x08\x08")
    monkeypatch.setattr(warp, "is_cuda_available", lambda: False)  # as on a machine without a GPU
    for argv, message in ((["--checkpoint", str(tmp_path / "missing.pt")], "cannot read checkpoint"),
                          (["--checkpoint", str(corrupt)], "checksum mismatch"),
                          (["--checkpoint", str(tmp_path / "side_a.onnx")], "is an ONNX export"),
                          (["--checkpoint", str(SHIPPED), "--config", "cpu_default"],
                           "was trained with model.hidden_dims [256, 256, 256], --config cpu_default has [128, 128]"),
                          (["--checkpoint", str(SHIPPED), "--device", "cuda"], "Warp finds no CUDA device"),
                          (["--checkpoint", str(SHIPPED), "--num-envs", "0"], "--num-envs must be positive"),
                          (["--checkpoint", str(SHIPPED), "--stage", "11"], "curriculum stage must be in 0..10")):
        with pytest.raises(SystemExit) as stop:
            eval_main(argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err
