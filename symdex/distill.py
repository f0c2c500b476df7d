"""Distil trained subtask teachers into one global policy: ``python -m symdex.distill --teacher PATH``.

The teacher is a policy file (``policies/<task>/policy.pt``, a run's ``export/policy.pt``) or a
training checkpoint; its env is rebuilt from the config it was trained with, at its curriculum
stage. The run (built by ``symdex.student``, on the training runner) collects the teacher's
rollouts from every group element's starts (C2: original and mirrored) into ``<log dir>/dataset``
(checksummed shards that stream from disk), trains the student (``gaussian``, ``equi-gaussian`` or
``equi-diffusion``) on the global observation, which holds no privileged terms, evaluates it and
the teacher per group element, and exports it (ONNX and a student file). Progress bar,
TensorBoard logs, checkpoints; ``--resume`` continues exactly. DAgger rounds are ``--set
dagger_rounds=N`` (off by default, see DistillConfig).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

from .cli import Parser, int_argument, non_negative_int, positive_int, quiet_warp
from .config import ConfigError


class Progress:
    """A progress bar over the run's iterations with the last loss, collection and evaluation."""

    def __init__(self, total: int, start: int, element_names: tuple[str, ...]) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=start, unit="it", dynamic_ncols=True, file=sys.stdout,
                        disable=None if sys.stdout.isatty() else True)
        self.interactive = not self.bar.disable
        self.element_names = element_names

    def __call__(self, iteration: int, metrics) -> None:
        unit = next(k.removeprefix("unit/") for k in metrics if k.startswith("unit/"))
        text = f"{unit:7s} epochs {int(metrics['progress/epochs'])}"
        if "loss/student/train" in metrics:
            text += f"  loss {metrics['loss/student/train']:.4f}"
        if "episode/count" in metrics:
            text += (f"  samples {int(metrics['dataset/samples'])}  episodes {int(metrics['episode/count'])}  success "
                     + " ".join(f"{name} {metrics[f'episode/success_{name}']:.3f}" for name in self.element_names))
        if "eval/success" in metrics:
            text += "  eval " + " ".join(f"{name} {metrics[f'eval/success_{name}']:.3f}"
                                         for name in self.element_names)
        if self.interactive:
            self.bar.set_postfix_str(text)
            self.bar.update(1)
        else:
            print(f"iter {iteration:5d}  {text}", flush=True)

    def close(self) -> None:
        self.bar.close()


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
    from .student import load_distill_config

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

    from .learning.checkpoint import CheckpointError
    from .learning.distillation import RolloutDataset, check_distillation_checkpoint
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
            check_distillation_checkpoint(run.state, str(run.checkpoint))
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

    from .experiment import StopRequest, git_commit
    from .learning.adapters import STUDENT_STREAM
    from .learning.runner import TensorBoardLogWriter
    from .student import adopt_teacher_shards, build_distillation, export_student, file_digest, save_student

    print(f"symdex.distill: {cfg.student} student from {args.teacher} ({task})")
    for note in run.notes:
        print(f"symdex.distill: {note}")
    announce_kernel_builds()
    start = time.perf_counter()
    teacher_digest = file_digest(args.teacher)
    try:
        env, runner = build_distillation(teacher_policy, teacher_digest, args.num_envs, args.device, cfg, dataset_dir,
                                         stage=args.stage)
        run_dir = run.create()  # once nothing has refused the command line
    except (CheckpointError, ConfigError, KeyError, UsageError, ValueError) as error:
        parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
    checkpoints = run_dir / "checkpoints"
    learner, view = runner.algorithms[STUDENT_STREAM], runner.env.view
    runner.metadata["teacher"] = {"path": str(args.teacher), "sha256": teacher_digest}
    print(f"built {env.num_envs} worlds on {env.sim.device} in {time.perf_counter() - start:.1f} s, stage "
          f"{env.curriculum_stage}; global observation {view.dim} (no privileged terms), action {view.action_dim}; "
          f"{len(learner.schedule)} iterations ({cfg.collect_shards} shards of {cfg.steps_per_shard} steps, "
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
                adopt_teacher_shards(runner, source)
            except (CheckpointError, OSError) as error:
                parser.exit(2, f"error: --dataset: {error}\n")
            print(f"training on {learner.dataset.num_samples} samples of {source}")
        result = runner.evaluate(env.max_episode_length, acting={STUDENT_STREAM: learner.teacher_acting()})
        runner.metadata["teacher_success"] = result.success
        print(f"teacher: {result.describe()}")
    writer = TensorBoardLogWriter(str(run_dir / "tensorboard"))
    runner.log_writers.append(writer)
    progress = Progress(len(learner.schedule), runner.iteration, env.group.element_names)
    stop = StopRequest()
    runner.callbacks += [progress, stop]
    try:
        runner.learn(len(learner.schedule) - runner.iteration, str(checkpoints))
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
    result = runner.evaluate(env.max_episode_length)
    teacher = runner.metadata.get("teacher_success", {})
    print(f"student: {result.describe()} (teacher " + ", ".join(f"{name} {rate:.3f}" for name, rate in teacher.items())
          + f"); {learner.dataset.num_samples} samples in {len(learner.dataset.shards)} shards")
    onnx_path = export_student(runner, run_dir / "export")
    student_path = run_dir / "export" / "student.pt"
    save_student(student_path, runner, teacher_policy, {
        "teacher": runner.metadata["teacher"], "commit": git_commit(), "device": str(env.sim.device),
        "num_envs": env.num_envs, "samples": learner.dataset.num_samples, "success_by_element": result.success,
        "teacher_success": runner.metadata.get("teacher_success")})
    print(f"exported {onnx_path} and {student_path}")


if __name__ == "__main__":
    main()
