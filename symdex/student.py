"""Distilled students: the distillation run a teacher policy describes, and students as files.

``build_distillation`` rebuilds a teacher's env (``symdex.policy.build_for_policy``) and puts a
``StudentLearner`` on the training runner over it, the student seeing the task's global view
(``symdex.learning.adapters.StudentStream``). A student file (``save_student``) holds the
student's weights and settings, the teacher's training config and the global observation's terms;
``build_for_student`` rebuilds its env and an evaluation-only runner from it, ``export_student``
writes its ONNX form.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import warnings
from pathlib import Path

from .config import ConfigError, from_dict, read_toml
from .experiment import TrainConfig, apply_settings, build
from .learning.adapters import STUDENT_STREAM, StudentStream
from .learning.checkpoint import CheckpointError, read_checkpoint, write_checksummed
from .learning.distillation import DistillConfig, Teacher, distillation_runner_config, student_learners
from .learning.runner import Runner
from .policy import Policy, build_for_policy
from .tasks.global_view import global_view

STUDENT_FORMAT = "symdex-student-v1"


def load_distill_config(path: str | None, settings: list[str]) -> DistillConfig:
    data = read_toml(path)[1] if path else {}
    apply_settings(data, settings)
    return from_dict(DistillConfig, data, path or "distillation settings")


def file_digest(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:16]


def build_distillation(teacher_policy: Policy, teacher_digest: str, num_envs: int, device: str, cfg: DistillConfig,
                       dataset_dir: str | Path, stage: int | None = None):
    """The teacher's env (at ``stage``, default the teacher's) and the runner that distils it into
    ``cfg``'s student, collecting into ``dataset_dir``; the student stream's learner is
    ``runner.algorithms[STUDENT_STREAM]``."""
    env, ppo_runner = build_for_policy(teacher_policy, num_envs, device, seed=cfg.seed, stage=stage)
    teacher = Teacher({name: alg.actor for name, alg in ppo_runner.algorithms.items()}, env.num_agents)
    learners = student_learners(cfg, teacher, dataset_dir, env.sim.config.actions.clip, teacher_digest)
    runner_config = distillation_runner_config(cfg, env.max_episode_length, ppo_runner.cfg.matmul_precision)
    return env, Runner(StudentStream(env, global_view(env)), learners, runner_config)


def adopt_teacher_shards(runner, source: str | Path) -> None:
    """Start a new distillation run on another run's teacher shards (``StudentLearner.adopt_teacher_shards``):
    its collecting iterations are then done."""
    learner = runner.algorithms[STUDENT_STREAM]
    learner.adopt_teacher_shards(source)
    runner.iteration = learner.iteration


def export_student(runner, out_dir: Path) -> Path:
    """The student's deterministic policy as ONNX: obs -> action (Gaussian), or (obs, noise) ->
    action chunk (diffusion: the DDIM loop unrolled)."""
    import torch

    learner = runner.algorithms[STUDENT_STREAM]
    view = runner.env.view
    module = learner.student.export_module().cpu().eval()
    examples = (torch.zeros(2, view.dim),)
    names = ["obs"]
    if learner.cfg.student == "equi-diffusion":
        examples += (torch.zeros(2, learner.horizon * view.action_dim),)
        names.append("noise")
    path = out_dir / "student.onnx"
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_logger = logging.getLogger("torch.onnx")
    level = onnx_logger.level
    onnx_logger.setLevel(logging.ERROR)  # as for the policies' export: the exporter's notes are not the run's
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            batch = torch.export.Dim("batch")
            torch.onnx.export(module, examples, str(path), input_names=names, output_names=["action"],
                              dynamic_shapes=tuple({0: batch} for _ in examples), verbose=False)
    finally:
        onnx_logger.setLevel(level)
    return path


def build_for_student(path: str, num_envs: int, device: str, seed: int = 0, stage: int | None = None,
                      state: dict | None = None):
    """The env a student file's teacher was trained in (at the student's curriculum stage unless
    ``stage``), an evaluation-only runner whose student stream's learner holds the student, and what
    it is; ``state``: the file's contents, if already read. Raises ``CheckpointError`` for a file that
    is no student or does not fit the rebuilt env."""
    state = read_checkpoint(path) if state is None else state
    if state.get("format") != STUDENT_FORMAT:
        raise CheckpointError(f"{path}: not a student file (a distillation run's export/student.pt)")
    try:
        cfg = from_dict(DistillConfig, state["distill_config"], f"{path} (distillation settings)")
        train_config = from_dict(TrainConfig, state["teacher_train_config"], f"{path} (the teacher's config)")
    except (ConfigError, KeyError) as error:
        raise CheckpointError(str(error)) from error
    env, _ = build(train_config, num_envs=num_envs, device=device, seed=seed)
    env.set_curriculum_stage(int(state["stage"]) if stage is None else stage)
    view = global_view(env)
    saved, built = list(state["observation"]), list(view.names)
    if saved != built:
        first = next(i for i in range(min(len(saved), len(built)) + 1) if saved[i:i + 1] != built[i:i + 1])
        raise CheckpointError(f"{path}: the student reads other global observation terms than this code's "
                              f"{train_config.task} gives (term {first}: {saved[first:first + 1]} against "
                              f"{built[first:first + 1]}): made by another version?")
    runner = Runner(StudentStream(env, view), student_learners(cfg, None, None, env.sim.config.actions.clip),
                    distillation_runner_config(cfg, env.max_episode_length))
    student = runner.algorithms[STUDENT_STREAM].student
    try:
        student.load_state_dict(state["student"])
    except RuntimeError as error:
        raise CheckpointError(f"{path}: the student's weights do not fit its settings: {error}") from error
    student.eval()
    return env, runner, f"{cfg.student} student of a {train_config.task} teacher"


def save_student(path: Path, runner, teacher_policy: Policy, card: dict) -> None:
    learner = runner.algorithms[STUDENT_STREAM]
    write_checksummed(str(path), {
        "format": STUDENT_FORMAT, "distill_config": dataclasses.asdict(learner.cfg),
        "teacher_train_config": teacher_policy.saved_config, "stage": runner.env.curriculum_stage,
        "observation": list(runner.env.view.names),
        "student": {k: v.cpu() for k, v in learner.student.state_dict().items()}, "card": card})
