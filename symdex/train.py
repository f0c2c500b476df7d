"""Train SYMDEX subtask policies: ``python -m symdex.train [--config NAME] [overrides]``.

A run reads a TOML config from configs/ (the default, ``cpu_default``, trains the approach phase of
box-lift on 64 CPU worlds in a few minutes), builds the task env and the ``--algo``'s networks
(default SYMDEX's: one equivariant actor-critic per subtask; the baselines: symdex.algorithms), and
runs them on the runner (symdex.experiment builds both) with TensorBoard logs, atomic checkpoints
(``--resume`` continues exactly), periodic evaluation from every group element's starts (C2:
original and mirrored), and ONNX export of every policy at the end.

Several GPUs: ``torchrun --nproc-per-node N -m symdex.train --distributed --device cuda ...`` runs
one process a GPU (NCCL; ``--device cpu`` runs N CPU processes over gloo). num_envs (``--num-envs``
or the config's) counts the worlds of all processes and must split evenly: each simulates its
share from its own seed, every PPO step averages the gradients of all, and rank 0 alone logs,
evaluates, exports and writes the checkpoints, which hold every process's state; a run resumes
with as many processes as it had (symdex.learning.distributed says what is shared).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

from .algorithms import ALGOS
from .cli import KernelBuildTimer, Parser, int_argument, kernel_cache, port, positive_int, quiet_warp
from .config import ConfigError
from .experiment import (
    ALGORITHMS, StopRequest, TrainConfig, build, config_device, export_policies, git_commit, load_train_config,
    rank_task_config, resolve_configs,
)


class ProgressPrinter:
    """A progress bar with throughput, reward and success, fed by the runner's callbacks."""

    def __init__(self, total: int, start: int, element_names: tuple[str, ...]) -> None:
        from tqdm import tqdm

        from .learning.runner import TASK_REWARD

        self.reward_key = TASK_REWARD
        self.element_names = element_names
        self.bar = tqdm(total=total, initial=start, unit="it", dynamic_ncols=True, file=sys.stdout,
                        disable=None if sys.stdout.isatty() else True)
        self.interactive = not self.bar.disable
        self.history: list[dict[str, float]] = []  # per iteration: the reward and the task's own measures

    def __call__(self, iteration: int, metrics: dict[str, float]) -> None:
        reward = metrics[self.reward_key]
        task = {k.removeprefix("env/task/"): v for k, v in metrics.items() if k.startswith("env/task/")}
        self.history.append({"reward per step": reward, **task})
        text = (f"reward {reward:8.3f}  success {metrics.get('episode/success', float('nan')):.3f}  "
                f"stage {int(metrics.get('curriculum/stage', 0))}  {metrics.get('perf/steps_per_s', 0):,.0f} steps/s")
        text += "".join(f"  {name} {value:.3f}" for name, value in task.items())
        kl = [f"{k.split('/')[1]} {v:.3f}" for k, v in metrics.items() if k.startswith("loss/") and k.endswith("/kl")]
        if kl:
            text += "  kl " + " ".join(kl)
        if "eval/success" in metrics:
            text += "  eval " + " ".join(f"{name} {metrics[f'eval/success_{name}']:.3f}"
                                         for name in self.element_names)
            if metrics.get("eval/overflowed_worlds", 0.0) > 0:
                text += f" (contacts dropped in {metrics['eval/overflowed_worlds']:.1%} of its worlds)"
        if self.interactive:
            self.bar.set_postfix_str(text)
            self.bar.update(1)
        else:
            print(f"iter {iteration:5d}  {text}", flush=True)

    def summary(self) -> list[str]:
        """First against last few iterations of the reward and each task measure (per-iteration
        means are noisy: a few are averaged)."""
        if len(self.history) < 2:
            return []
        span = max(1, min(5, len(self.history) // 2))
        lines = []
        for name in self.history[-1]:
            first = [h[name] for h in self.history[:span] if name in h]
            last = [h[name] for h in self.history[-span:] if name in h]
            if first and last:
                lines.append(f"{name}: first {span} iterations {sum(first) / len(first):.3f} -> "
                             f"last {span} iterations {sum(last) / len(last):.3f}")
        return lines

    def close(self) -> None:
        self.bar.close()


def closing_evaluation(runner, writer, max_iterations: int):
    """The evaluation a run ends with. Logged as ``eval/*`` at the last iteration once the run has
    reached ``max_iterations`` (a config that never evaluates while learning, such as the default,
    then still leaves symdex.compare a point), unless the periodic evaluation already logged that
    iteration. A run stopped early (SIGTERM) prints it but logs nothing: its curve goes on when it
    resumes, and a point at whichever iteration one seed stopped would be a point its other seeds lack."""
    result = runner.evaluate(runner.cfg.eval_steps)
    if runner.iteration >= max_iterations and runner.evaluated_at != runner.iteration:
        for tag, value in result.metrics().items():
            if not math.isnan(value):  # as the runner's own logging: NaN means no episode from that element
                writer.add_scalar(tag, value, runner.iteration)
    return result


def main(argv: list[str] | None = None) -> None:
    started = time.perf_counter()
    parser = Parser(prog="python -m symdex.train", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="cpu_default", help="a name under configs/ or a .toml path")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="settings",
                        help="override one config setting, e.g. task_config.rewards.progress=50.0 "
                             "(repeatable; applied before the flags below)")
    parser.add_argument("--task", help="override the config's task")
    parser.add_argument("--algo", choices=ALGORITHMS)
    parser.add_argument("--num-envs", type=positive_int, help="worlds in all (with --distributed: of all processes)")
    parser.add_argument("--device", help="cpu or cuda[:N] (with --distributed: cpu or cuda)")
    parser.add_argument("--seed", type=int_argument)
    parser.add_argument("--max-iterations", type=positive_int,
                        help="total iterations of the run (resumed runs included)")
    parser.add_argument("--resume", metavar="PATH|auto",
                        help="checkpoint to continue from, in its run's folder; 'auto': the newest intact one of the "
                             "newest run (of --log-dir, if given), or a new run if there is none (for jobs that are "
                             "preempted and restarted with the same command)")
    parser.add_argument("--allow-config-change", action="store_true",
                        help="resume although runner or task settings differ from the checkpoint's (e.g. a new "
                             "learning-rate schedule; the seed and device may differ anyway); the differences "
                             "are printed")
    parser.add_argument("--log-dir", help="the run's folder (default: a new one, <config log_dir>/<name>/<date_time>)")
    parser.add_argument("--dashboard", nargs="?", type=port, const=8080, metavar="PORT",
                        help="serve live training curves on 127.0.0.1:PORT (default 8080)")
    parser.add_argument("--distributed", action="store_true",
                        help="one of several processes started by torchrun, each on its own device (see above)")
    args = parser.parse_args(argv)

    try:
        cfg = load_train_config(args.config, args.settings)
    except ConfigError as error:
        parser.exit(2, f"error: {error}\n")
    overrides = {k: v for k, v in (("task", args.task), ("algo", args.algo), ("max_iterations", args.max_iterations))
                 if v is not None}
    cfg = dataclasses.replace(cfg, **overrides)

    from .learning.checkpoint import CheckpointError
    from .preflight import (UsageError, check_checkpoint_world_size, check_device, check_launch, check_networks,
                            check_writable_dir, launch_device)
    from .runs import choose_run

    quiet_warp()
    try:
        launch = check_launch(args.distributed, os.environ)
        device = args.device or config_device(cfg)
        origin = "--device" if args.device else f"config {cfg.name!r} sets task_config.env.device ="
        if launch is not None:
            device = launch_device(device, origin, launch)
        if device:
            check_device(device, origin)
        run = choose_run(Path(cfg.log_dir) / cfg.name, args.log_dir, args.resume)
        check_writable_dir(run.folder, "--log-dir" if args.log_dir else "run folder")
    except UsageError as error:
        parser.exit(2, f"error: {error}\n")
    except CheckpointError as error:
        parser.exit(2, f"error: cannot resume: {error}\n")

    import torch

    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    from .learning import distributed
    from .policy import POLICY_FORMAT

    if run.checkpoint is not None:
        try:
            if run.state.get("format") == POLICY_FORMAT:
                raise UsageError(f"{run.checkpoint} is a policy file (the actors alone); resume from a "
                                 "checkpoints/model_N.pt")
            check_networks((run.state.get("metadata") or {}).get("train_config"), cfg, str(run.checkpoint))
            check_checkpoint_world_size(run.state, launch, str(run.checkpoint))
        except UsageError as error:
            parser.exit(2, f"error: cannot resume: {error}\n")
    # The task's and the runner's tables are checked here, before the run says anything or makes its folder.
    try:
        _, task_config, _ = resolve_configs(cfg, args.num_envs, device, args.seed)
        if launch is not None:
            rank_task_config(task_config, launch, "--num-envs" if args.num_envs else "task_config.env.num_envs")
    except (ConfigError, KeyError, ValueError) as error:
        parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
    if launch is not None:
        distributed.init("nccl" if device.startswith("cuda") else "gloo", launch.rank, launch.world_size, device)
    try:
        with KernelBuildTimer() as builds:
            train(args, cfg, launch, device, run, parser)
    finally:
        distributed.shutdown()
    if launch is None or launch.rank == 0:
        total = time.perf_counter() - started
        print(f"symdex: {total:.0f} s in all, " + (
            f"{builds.seconds:.0f} s of it compiling Warp's kernels (once: later runs load them from "
            f"{kernel_cache()})" if builds.seconds >= 1 else "Warp's kernels loaded from its cache"))


def train(args, cfg: TrainConfig, launch, device: str | None, run, parser) -> None:
    """The run ``main`` checked the command line for (``run``: a ``symdex.runs.Run``); under
    torch.distributed, one process's part (rank 0 alone prints, logs, evaluates, exports and makes
    the run's folder; checkpoints are written by rank 0 for all)."""
    from .learning.checkpoint import CheckpointError, ResumeNote
    from .learning.ppo import NonFiniteError, RolloutCaptureError
    from .learning.runner import TensorBoardLogWriter
    from .policy import save_policy
    from .preflight import UsageError, announce_kernel_builds

    lead = launch is None or launch.rank == 0
    say = print if lead else (lambda *args, **kwargs: None)
    world_size = 1 if launch is None else launch.world_size
    say(f"symdex: {cfg.name} ({cfg.task}, {cfg.algo}){': ' + cfg.description if cfg.description else ''}")
    for note in run.notes:
        say(f"symdex: {note}")
    if lead:
        announce_kernel_builds()
    start = time.perf_counter()
    try:
        env, runner = build(cfg, args.num_envs, device, args.seed, launch=launch)
    except (ConfigError, KeyError, ValueError) as error:
        parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
    if run.checkpoint is not None:
        # What the load lets through and says (a setting changed on --allow-config-change, a checkpoint
        # without its env config) is a line of the run's log, not a warning naming this file's source;
        # any other warning is shown as it would have been.
        refused = None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ResumeNote)
            try:
                runner.load(str(run.checkpoint), allow_config_change=args.allow_config_change)
            except CheckpointError as error:
                refused = error
        for warning in caught:
            if not issubclass(warning.category, ResumeNote):
                warnings.showwarning(warning.message, warning.category, warning.filename, warning.lineno)
            elif refused is None:
                say(f"symdex: {warning.message}")
        if refused is not None:
            parser.exit(2, f"error: cannot resume: {refused}\n")
    # Made once nothing can refuse the run any more, by rank 0 alone: each process would name its own.
    try:
        run_dir = run.create() if lead else run.folder
    except UsageError as error:
        parser.exit(2, f"error: {error}\n")
    checkpoints = run_dir / "checkpoints"
    where = str(env.sim.device) if launch is None else f"each of {world_size} processes ({device.split(':')[0]})"
    say(f"built {env.num_envs} worlds on {where} in {time.perf_counter() - start:.1f} s; "
        f"subtasks {[s.name for s in env.subtasks]}, obs {env.obs_dim}, critic {env.critic_dim}; logs in {run_dir}")
    if ALGOS[cfg.algo].adapter != "SubtaskStreams":
        say(f"{cfg.algo} trains the streams " + ", ".join(f"{s.name} (obs {s.obs_dim}, critic {s.critic_obs_dim}, "
                                                         f"action {s.action_dim})" for s in runner.env.subtasks))
    if run.checkpoint is not None:
        say(f"resumed from {run.checkpoint} at iteration {runner.iteration}")
    runner.metadata["train_config"] = dataclasses.asdict(cfg)
    total_envs = env.num_envs * world_size
    if run.checkpoint is None and lead:
        # What symdex.compare groups runs by; the command line's overrides are not in the config.
        (run_dir / "run.json").write_text(json.dumps({
            "task": cfg.task, "algo": cfg.algo, "seed": runner.cfg.seed, "num_envs": total_envs,
            "device": str(env.sim.device), "processes": world_size, "commit": git_commit(),
            "train_config": runner.metadata["train_config"],
        }, indent=1) + "\n")
    writer = progress = dashboard = None
    if lead:
        writer = TensorBoardLogWriter(str(run_dir / "tensorboard"))
        runner.log_writers.append(writer)
        progress = ProgressPrinter(cfg.max_iterations, runner.iteration, env.group.element_names)
        runner.callbacks.append(progress)
        if args.dashboard is not None:
            from .dashboard.training import DashboardLogWriter

            dashboard = DashboardLogWriter(port=args.dashboard)
            runner.callbacks.append(dashboard)
            say(f"training dashboard: {dashboard.url}")
            # The policy playing is a second process: in this one its simulation would share the
            # training's device and threads (and its CUDA stream, which a captured step graph owns).
            say(f"the newest checkpoint playing next to these curves: python -m symdex.dashboard --task {cfg.task} "
                f"--run {run_dir}")
    # Wall-clock over every call of a resumed run, for the policy's card; the checkpoints carry it.
    wall_clock_before, learn_start = float(runner.metadata.get("wall_clock_s", 0.0)), time.perf_counter()
    runner.callbacks.append(lambda iteration, metrics: runner.metadata.update(
        wall_clock_s=wall_clock_before + time.perf_counter() - learn_start))
    stop = StopRequest()
    runner.callbacks.append(stop)
    remaining = max(cfg.max_iterations - runner.iteration, 0)
    try:
        try:
            runner.learn(remaining, checkpoint_dir=str(checkpoints))
        except StopRequest.Stop:
            path = checkpoints / f"model_{runner.iteration}.pt"
            runner.save(str(path))
            say(f"stopped at iteration {runner.iteration}; saved {path}")
        except (NonFiniteError, ValueError, RolloutCaptureError) as error:
            # The runner undid the failed update (or failed before its rollout's first step) and
            # dropped its rollout: the iterations since the last checkpoint stand and are kept.
            path = checkpoints / f"model_{runner.iteration}.pt"
            runner.save(str(path))
            parser.exit(1, f"error: training stopped at iteration {runner.iteration}: {error}; saved {path} "
                           "(--resume auto continues from it)\n" if lead else None)
        finally:
            stop.restore()
            for closing in (progress, dashboard):
                if closing is not None:
                    closing.close()
        if not lead:
            return
        result = closing_evaluation(runner, writer, cfg.max_iterations)
    finally:
        if writer is not None:
            writer.stop()
    print(f"evaluation: {result.describe()}")
    for line in progress.summary():
        print(line)
    for path in export_policies(runner, run_dir / "export"):
        print(f"exported {path}")
    policy_path = run_dir / "export" / "policy.pt"
    save_policy(str(policy_path), runner, cfg, {
        "config": cfg.name, "commit": git_commit(), "iterations": runner.iteration,
        "env_steps": runner.env_steps,
        "wall_clock_s": round(float(runner.metadata.get("wall_clock_s", 0.0)), 1),
        "device": str(env.sim.device), "num_envs": total_envs, "processes": world_size,
        "stage": runner.curriculum.stage, "success_by_element": result.success,
        "episodes_by_element": result.episodes})
    print(f"exported {policy_path} (python -m symdex.eval --checkpoint {policy_path})")


if __name__ == "__main__":
    main()
