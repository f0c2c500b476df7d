"""Config ranges: declared once per field, refused with the key path and the range whether a value
comes from a TOML file, from --set or from code."""

import dataclasses
import math
import typing

import pytest

from symdex.config import CONFIG_ROOT, Ascending, Checked, ConfigError, Range, from_dict
from symdex.experiment import TrainConfig, load_train_config, resolve_configs
from symdex.learning.distillation import DistillConfig
from symdex.learning.ppo import PPOConfig
from symdex.learning.runner import RunnerConfig
from symdex.learning.students import DiffusionConfig
from symdex.sim.simulation import SimConfig, SolverConfig
from symdex.tasks import TASKS
from symdex.tasks.box_lift import BoxLiftConfig, BoxLiftRandomization
from symdex.tasks.handover import HandoverConfig
from symdex.train import main
from refusals import assert_each_refused
from tiny_train import write_tiny_config


def test_every_shipped_config_loads_within_its_ranges():
    """Each configs/*.toml, its task's and runner's tables included, as training reads it."""
    names = sorted(path.stem for path in CONFIG_ROOT.glob("*.toml"))
    assert len(names) >= 15 and "cpu_default" in names and "four_arm_box" in names
    for name in names:
        cfg = load_train_config(name)
        _, task_config, runner_config = resolve_configs(cfg, None, None, None)
        assert task_config.env.num_envs >= 1 and runner_config.num_steps_per_env >= 1, name


@pytest.mark.parametrize("cls, data, message", [
    (BoxLiftConfig, {"env": {"sim": {"physics_dt": 0}}}, "t.env.sim.physics_dt must be > 0, got 0.0"),
    (BoxLiftConfig, {"env": {"sim": {"decimation": 0}}}, "t.env.sim.decimation must be >= 1, got 0"),
    (BoxLiftConfig, {"env": {"sim": {"contact_gap": -0.01}}}, "t.env.sim.contact_gap must be >= 0, got -0.01"),
    (BoxLiftConfig, {"env": {"sim": {"solver": {"njmax": 0}}}}, "t.env.sim.solver.njmax must be >= 1, got 0"),
    (BoxLiftConfig, {"env": {"sim": {"solver": {"tolerance": -1e-9}}}}, "t.env.sim.solver.tolerance must be >= 0, got -1e-09"),
    (BoxLiftConfig, {"env": {"sim": {"actions": {"ema_alpha": 0.0}}}},
     "t.env.sim.actions.ema_alpha must be in (0, 1], got 0.0"),
    (BoxLiftConfig, {"env": {"sim": {"actions": {"joint_scales": {"jth3": -0.1}}}}},
     "t.env.sim.actions.joint_scales.jth3 must be >= 0, got -0.1"),
    (BoxLiftConfig, {"env": {"num_envs": 0}}, "t.env.num_envs must be >= 1, got 0"),
    (BoxLiftConfig, {"env": {"mirror_probability": 1.5}}, "t.env.mirror_probability must be in [0, 1], got 1.5"),
    (BoxLiftConfig, {"env": {"curriculum_stage": 11}}, "t.env.curriculum_stage must be in [0, 10], got 11"),
    (BoxLiftConfig, {"env": {"obs_clip": 0}}, "t.env.obs_clip must be > 0, got 0.0"),
    (BoxLiftConfig, {"randomization": {"mass": [0.0, 0.5]}}, "t.randomization.mass[0] must be > 0, got 0.0"),
    (BoxLiftConfig, {"randomization": {"box_x": [0.2, 0.0]}},
     "t.randomization.box_x must be (low, high) with low <= high, got (0.2, 0.0)"),
    (BoxLiftConfig, {"randomization": {"mass": [0.5, 0.1]}},
     "t.randomization.mass must be (low, high) with low <= high, got (0.5, 0.1)"),
    (HandoverConfig, {"randomization": {"friction": [1.6, math.nan]}},
     "t.randomization.friction must be (low, high) with low <= high, got (1.6, nan)"),
    (BoxLiftConfig, {"randomization": {"joint_position_noise": -0.005}},
     "t.randomization.joint_position_noise must be >= 0, got -0.005"),
    (BoxLiftConfig, {"hold_steps": 0}, "t.hold_steps must be >= 1, got 0"),
    (HandoverConfig, {"goal_cos": 1.5}, "t.goal_cos must be in [-1, 1], got 1.5"),
    (RunnerConfig, {"ppo": {"gamma": math.nan}}, "t.ppo.gamma must be in [0, 1], got nan"),
    (RunnerConfig, {"ppo": {"max_grad_norm": 0}}, "t.ppo.max_grad_norm must be > 0, got 0.0"),
    (RunnerConfig, {"subtask_ppo": {"side_a": {"actor_lr": 0}}}, "t.subtask_ppo.side_a.actor_lr must be > 0, got 0.0"),
    (RunnerConfig, {"curriculum": {"threshold": 1.0}}, "t.curriculum.threshold must be < 1, got 1.0"),
    (RunnerConfig, {"eval_steps": 0}, "t.eval_steps must be >= 1, got 0"),
    (RunnerConfig, {"save_interval": -1}, "t.save_interval must be >= 0, got -1"),
    (TrainConfig, {"model": {"hidden_dims": [64, 0]}}, "t.model.hidden_dims[1] must be >= 1, got 0"),
    (DistillConfig, {"diffusion": {"horizon": 0}}, "t.diffusion.horizon must be >= 1, got 0"),
])
def test_a_value_out_of_its_range_is_refused_with_its_key_and_the_range(cls, data, message):
    with pytest.raises(ConfigError) as refused:
        from_dict(cls, data, "t")
    assert str(refused.value) == message


def test_the_ends_of_a_range_are_allowed_where_it_includes_them():
    task = from_dict(BoxLiftConfig, {"env": {"mirror_probability": 1.0, "curriculum_stage": 10,
                                             "sim": {"actions": {"ema_alpha": 1.0}, "contact_gap": 0.0}}})
    assert task.env.mirror_probability == 1.0 and task.env.sim.actions.ema_alpha == 1.0
    runner = from_dict(RunnerConfig, {"eval_interval": 0, "save_interval": 0, "ppo": {"entropy_coef": 0.0, "lam": 0.0},
                                      "curriculum": {"threshold": -1.0}})
    assert runner.ppo.lam == 0.0 and runner.curriculum.threshold == -1.0
    assert SolverConfig(nconmax=None, njmax=None).njmax is None  # None: Newton's own capacity


def test_a_config_made_in_code_is_held_to_the_same_ranges():
    with pytest.raises(ValueError, match=r"^SimConfig.physics_dt must be > 0, got 0$"):
        SimConfig(physics_dt=0)
    with pytest.raises(ValueError, match=r"^PPOConfig.gamma must be in \[0, 1\], got 1.5$"):
        dataclasses.replace(PPOConfig(), gamma=1.5)
    with pytest.raises(ValueError, match=r"^BoxLiftRandomization.box_yaw must be \(low, high\) with low <= high, "
                                         r"got \(0.7, -0.7\)$"):
        BoxLiftRandomization(box_yaw=(0.7, -0.7))
    with pytest.raises(ValueError, match=r"^DiffusionConfig.train_steps must be >= 1, got 0$"):
        DiffusionConfig(train_steps=0, sample_steps=0)  # the range, before the class's check across fields
    with pytest.raises(ValueError, match=r"sample_steps must be at most train_steps \(20\), got 30"):
        DiffusionConfig(train_steps=20, sample_steps=30)


def _dataclasses_under(annotation) -> list[type]:
    if dataclasses.is_dataclass(annotation):
        return [annotation]
    return [found for arg in typing.get_args(annotation) for found in _dataclasses_under(arg)]


def _declares_a_range(annotation) -> bool:
    if typing.get_origin(annotation) is typing.Annotated and any(
            isinstance(mark, (Range, Ascending)) for mark in annotation.__metadata__):
        return True
    return any(_declares_a_range(arg) for arg in typing.get_args(annotation))


def test_every_config_class_that_declares_a_range_checks_it_when_made_in_code():
    """from_dict checks any class's ranges; one made in code is checked only if its class derives
    from Checked, which a class declaring a range must not forget."""
    seen, pending, ranged = set(), [TrainConfig, RunnerConfig, DistillConfig, *(c for _, c in TASKS.values())], []
    while pending:
        cls = pending.pop()
        if cls in seen:
            continue
        seen.add(cls)
        hints = typing.get_type_hints(cls, include_extras=True)
        if any(_declares_a_range(hint) for hint in hints.values()):
            ranged.append(cls)
        pending += [found for hint in hints.values() for found in _dataclasses_under(hint)]
    assert {"SimConfig", "EnvConfig", "PPOConfig", "BoxLiftRandomization", "FourArmBoxConfig"} <= {
        cls.__name__ for cls in ranged}
    assert [cls.__name__ for cls in ranged if not issubclass(cls, Checked)] == []


def test_the_train_cli_refuses_a_value_out_of_range_in_one_line_and_writes_nothing(tmp_path, capsys):
    config = write_tiny_config(tmp_path)
    run = ["--config", str(config), "--log-dir", str(tmp_path / "run"), "--device", "cpu"]
    assert_each_refused(main, (
        (run + ["--set", "task_config.env.sim.physics_dt=0"], "tiny.task_config.env.sim.physics_dt must be > 0, got 0.0"),
        (run + ["--set", "task_config.randomization.friction=[-0.1, 1.0]"],
         "tiny.task_config.randomization.friction[0] must be >= 0, got -0.1"),
        (run + ["--set", "task_config.randomization.box_yaw=[0.7, -0.7]"],
         "tiny.task_config.randomization.box_yaw must be (low, high) with low <= high, got (0.7, -0.7)"),
        (run + ["--set", "runner.ppo.gamma=1.01"], "tiny.runner.ppo.gamma must be in [0, 1], got 1.01"),
        (run + ["--set", "runner.curriculum.window=0"], "tiny.runner.curriculum.window must be >= 1, got 0"),
        (run + ["--set", "torch_threads=-1"], "tiny.toml.torch_threads must be >= 0, got -1"),
    ), capsys, kept=tmp_path)
    assert not (tmp_path / "run").exists()
