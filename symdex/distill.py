"""Distil trained subtask teachers into one global policy: ``python -m symdex.distill --teacher PATH``.

The teacher is a policy file (``policies/<task>/policy.pt``, a run's ``export/policy.pt``) or a
training checkpoint; its env is rebuilt from the config it was trained with, at its curriculum
stage. The run collects the teacher's rollouts from original and mirrored starts into
``<log dir>/dataset`` (checksummed shards that stream from disk), trains the student (``gaussian``,
``equi-gaussian`` or ``equi-diffusion``) on the global observation, which holds no privileged
terms, evaluates it and the teacher on original and mirrored starts, and exports it (ONNX and a
student file). Progress bar, TensorBoard logs, checkpoints; ``--resume`` continues exactly.
DAgger rounds are ``--set dagger_rounds=N`` (off by default, see DistillConfig).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import logging
import os
import sys
import time
import warnings
from pathlib import Path

from .cli import Parser, int_argument, non_negative_int, positive_int, quiet_warp
from .config import ConfigError, from_dict, read_toml

STUDENT_FORMAT = "symdex-student-v1"


def load_distill_config(path: str | None, settings: list[str]):
    from .learning.distillation import DistillConfig
    from .train import apply_settings

    data = read_toml(path)[1] if path else {}
    apply_settings(data, settings)
    return from_dict(DistillConfig, data, path or "distillation settings")


def file_digest(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:16]


class Progress:
    """A progress bar over the run's iterations with the last loss, collection and evaluation."""

    def __init__(self, total: int, start: int) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=start, unit="it", dynamic_ncols=True, file=sys.stdout,
                        disable=None if sys.stdout.isatty() else True)
        self.interactive = not self.bar.disable

    def __call__(self, iteration: int, metrics) -> None:
        unit = next(k.removeprefix("unit/") for k in metrics if k.startswith("unit/"))
        text = f"{unit:7s} epochs {int(metrics['progress/epochs'])}"
        if "loss/train" in metrics:
            text += f"  loss {metrics['loss/train']:.4f}"
        if "dataset/samples" in metrics:
            text += (f"  samples {int(metrics['dataset/samples'])}  episodes {int(metrics['collect/episodes'])}  "
                     f"success orig {metrics['collect/success_original']:.3f} "
                     f"mirr {metrics['collect/success_mirrored']:.3f}")
        if "eval/success" in metrics:
            text += (f"  eval orig {metrics['eval/success_original']:.3f} "
                     f"mirr {metrics['eval/success_mirrored']:.3f}")
        if self.interactive:
            self.bar.set_postfix_str(text)
            self.bar.update(1)
        else:
            print(f"iter {iteration:5d}  {text}", flush=True)

    def close(self) -> None:
        self.bar.close()


def export_student(runner, out_dir: Path) -> Path:
    """The student's deterministic policy as ONNX: obs -> action (Gaussian), or (obs, noise) ->
    action chunk (diffusion: the DDIM loop unrolled)."""
    import torch

    module = runner.student.export_module().cpu().eval()
    examples = (torch.zeros(2, runner.view.dim),)
    names = ["obs"]
    if runner.cfg.student == "equi-diffusion":
        examples += (torch.zeros(2, runner.horizon * runner.view.action_dim),)
        names.append("noise")
    path = out_dir / "student.onnx"
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_logger = logging.getLogger("torch.onnx")
    level = onnx_logger.level
    onnx_logger.setLevel(logging.ERROR)  # as in symdex.train: the exporter's notes are not the run's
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
    ``stage``), an evaluation-only DistillationRunner holding the student, and what it is; ``state``:
    the file's contents, if already read. Raises ``CheckpointError`` for a file that is no student or
    does not fit the rebuilt env."""
    from .learning.distillation import DistillationRunner, DistillConfig
    from .learning.runner import CheckpointError, read_checkpoint
    from .tasks.global_view import global_view
    from .train import TrainConfig, build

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
    runner = DistillationRunner(env, None, view, cfg, None, action_clip=env.sim.config.actions.clip)
    try:
        runner.student.load_state_dict(state["student"])
    except RuntimeError as error:
        raise CheckpointError(f"{path}: the student's weights do not fit its settings: {error}") from error
    runner.student.eval()
    return env, runner, f"{cfg.student} student of a {train_config.task} teacher"


def save_student(path: Path, runner, teacher_policy, card: dict) -> None:
    from .learning.runner import write_checksummed

    write_checksummed(str(path), {
        "format": STUDENT_FORMAT, "distill_config": dataclasses.asdict(runner.cfg),
        "teacher_train_config": teacher_policy.saved_config, "stage": runner.env.curriculum_stage,
        "observation": list(runner.view.names), "student": {k: v.cpu() for k, v in runner.student.state_dict().items()},
        "card": card})


def dataset_folder(path: Path) -> Path:
    """The dataset a ``--dataset`` names: a dataset folder, a run's (its ``dataset/``) or, in an
    experiment's folder of runs, its newest run's that holds one. Raises ``UsageError``."""
    from .preflight import UsageError
    from .runs import runs_newest_first

    for folder in (path, path / "dataset", *(run / "dataset" for run in runs_newest_first(path))):
        if (folder / "manifest.json").is_file():
            return folder
    raise UsageError(f"{path} holds no dataset (a manifest.json in it, in its dataset/ or in a run's under it)")


def main(argv: list[str] | None = None) -> None:
    from .learning.students import STUDENTS

    parser = Parser(prog="python -m symdex.distill", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teacher", required=True, metavar="PATH", help="policy file or training checkpoint")
    parser.add_argument("--student", choices=STUDENTS, help="the student (default: the settings', equi-gaussian)")
    parser.add_argument("--config", metavar="TOML", help="a file of DistillConfig settings")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="settings",
                        help="override one setting, e.g. epochs=50 or diffusion.horizon=8 (repeatable)")
    parser.add_argument("--num-envs", type=positive_int, default=16, help="worlds (default 16)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default cpu)")
    parser.add_argument("--seed", type=int_argument, help="seed of the env and the student (default: the settings', 0)")
    parser.add_argument("--stage", type=non_negative_int, help="curriculum stage to distil at (default: the teacher's)")
    parser.add_argument("--log-dir",
                        help="the run's folder (default: a new one, runs/distill/<task>_<student>/<date_time>)")
    parser.add_argument("--resume", metavar="PATH|auto",
                        help="checkpoint to continue from, in its run's folder; 'auto': the newest intact one of the "
                             "newest run (of --log-dir, if given)")
    parser.add_argument("--dataset", metavar="DIR",
                        help="train on the teacher shards another run of this teacher collected (its dataset/, its "
                             "folder, or its experiment's: the newest run's with a dataset): students compared on the "
                             "same data, collected once")
    args = parser.parse_args(argv)

    try:
        cfg = load_distill_config(args.config, args.settings)
        overrides = {k: v for k, v in (("student", args.student), ("seed", args.seed)) if v is not None}
        cfg = dataclasses.replace(cfg, **overrides)
    except (ConfigError, ValueError) as error:
        parser.exit(2, f"error: {error}\n")

    from .learning.distillation import CHECKPOINT_FORMAT, RolloutDataset
    from .learning.runner import CheckpointError
    from .policy import load_policy
    from .preflight import UsageError, announce_kernel_builds, check_device, check_launch, check_writable_dir
    from .runs import choose_run

    quiet_warp()
    try:
        teacher_policy = load_policy(args.teacher)
        task = teacher_policy.train_config().task
    except CheckpointError as error:
        parser.exit(2, f"error: teacher: {error}\n")
    try:
        check_launch(False, os.environ, "symdex.distill")
        check_device(args.device, "--device")
        run = choose_run(Path("runs") / "distill" / f"{task}_{cfg.student}", args.log_dir, args.resume)
        run_dir, dataset_dir = run.folder, run.folder / "dataset"
        check_writable_dir(run_dir, "--log-dir" if args.log_dir else "run folder")
        if run.checkpoint is None and (dataset_dir / "manifest.json").exists():
            how = ("it has no checkpoint to resume from; --log-dir DIR starts anew" if args.resume else
                   "--resume auto continues it, --log-dir DIR starts a new one elsewhere")
            raise UsageError(f"{run_dir} already holds a distillation run (its dataset): {how}")
        if run.checkpoint is not None:
            if run.state.get("format") != CHECKPOINT_FORMAT:
                raise UsageError(f"{run.checkpoint} is not a distillation checkpoint; resume from a run's "
                                 "checkpoints/model_N.pt")
            RolloutDataset(dataset_dir)  # a manifest that does not read is refused before the build
    except CheckpointError as error:
        parser.exit(2, f"error: cannot resume: {error}\n")
    except UsageError as error:
        parser.exit(2, f"error: {error}\n")
    if args.dataset:
        try:
            source = dataset_folder(Path(args.dataset))
            RolloutDataset(source)
        except (CheckpointError, UsageError) as error:
            parser.exit(2, f"error: --dataset: {error}\n")

    from .learning.distillation import DistillationRunner, Teacher
    from .learning.runner import TensorBoardLogWriter
    from .policy import build_for_policy
    from .tasks.global_view import global_view
    from .train import StopRequest, git_commit

    print(f"symdex.distill: {cfg.student} student from {args.teacher} ({task})")
    for note in run.notes:
        print(f"symdex.distill: {note}")
    announce_kernel_builds()
    start = time.perf_counter()
    try:
        env, ppo_runner = build_for_policy(teacher_policy, args.num_envs, args.device, seed=cfg.seed, stage=args.stage)
        view = global_view(env)
        teacher = Teacher({name: alg.actor for name, alg in ppo_runner.algorithms.items()}, env.num_agents)
        runner = DistillationRunner(env, teacher, view, cfg, dataset_dir, action_clip=env.sim.config.actions.clip)
        run_dir = run.create()  # once nothing has refused the command line
    except (CheckpointError, ConfigError, KeyError, UsageError, ValueError) as error:
        parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
    checkpoints = run_dir / "checkpoints"
    runner.metadata["teacher"] = {"path": str(args.teacher), "sha256": file_digest(args.teacher)}
    print(f"built {env.num_envs} worlds on {env.sim.device} in {time.perf_counter() - start:.1f} s, stage "
          f"{env.curriculum_stage}; global observation {view.dim} (no privileged terms), action {view.action_dim}; "
          f"{len(runner.schedule)} iterations ({cfg.collect_shards} shards of {cfg.steps_per_shard} steps, "
          f"{cfg.epochs} epochs, {cfg.dagger_rounds} DAgger rounds); run in {run_dir}")
    if run.checkpoint is not None:
        try:
            runner.load(str(run.checkpoint))
        except CheckpointError as error:
            parser.exit(2, f"error: cannot resume: {error}\n")
        print(f"resumed from {run.checkpoint} at iteration {runner.iteration}")
    else:
        if args.dataset:
            try:
                runner.adopt_teacher_shards(source)
            except (CheckpointError, OSError) as error:
                parser.exit(2, f"error: --dataset: {error}\n")
            print(f"training on {runner.dataset.num_samples} samples of {source}")
        result = runner.evaluate("teacher")
        runner.metadata["teacher_success"] = [result.success_original, result.success_mirrored]
        print(f"teacher: success original {result.success_original:.3f} on {result.num_original}, mirrored "
              f"{result.success_mirrored:.3f} on {result.num_mirrored}")
    writer = TensorBoardLogWriter(str(run_dir / "tensorboard"))
    runner.log_writers.append(writer)
    progress = Progress(len(runner.schedule), runner.iteration)
    stop = StopRequest()
    runner.callbacks += [progress, stop]
    try:
        runner.run(checkpoints)
    except StopRequest.Stop:
        path = checkpoints / f"model_{runner.iteration}.pt"
        runner.save(str(path))
        print(f"stopped at iteration {runner.iteration}; saved {path}")
        return
    except CheckpointError as error:
        parser.exit(2, f"error: {error}\n")
    finally:
        stop.restore()
        progress.close()
        writer.stop()
    result = runner.evaluate()
    teacher_o, teacher_m = runner.metadata.get("teacher_success", [float("nan")] * 2)
    print(f"student: success original {result.success_original:.3f} on {result.num_original}, mirrored "
          f"{result.success_mirrored:.3f} on {result.num_mirrored} (teacher {teacher_o:.3f}, {teacher_m:.3f}); "
          f"{runner.dataset.num_samples} samples in {len(runner.dataset.shards)} shards")
    onnx_path = export_student(runner, run_dir / "export")
    student_path = run_dir / "export" / "student.pt"
    save_student(student_path, runner, teacher_policy, {
        "teacher": runner.metadata["teacher"], "commit": git_commit(), "device": str(env.sim.device),
        "num_envs": env.num_envs, "samples": runner.dataset.num_samples,
        "success_original": result.success_original, "success_mirrored": result.success_mirrored,
        "teacher_success": runner.metadata.get("teacher_success")})
    print(f"exported {onnx_path} and {student_path}")


if __name__ == "__main__":
    main()
