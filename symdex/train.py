"""Train SYMDEX subtask policies: ``python -m symdex.train [--config NAME] [overrides]``.

A run reads a TOML config from configs/ (the default, ``cpu_default``, trains the approach phase of
box-lift on 64 CPU worlds in a few minutes), builds the task env and the ``--algo``'s networks
(default SYMDEX's: one equivariant actor-critic per subtask; the baselines: symdex.algorithms), and
runs the multi-critic PPO runner with TensorBoard logs, atomic checkpoints (``--resume`` continues
exactly), periodic evaluation on original and mirrored starts, and ONNX export of every policy
at the end.

Several GPUs: ``torchrun --nproc-per-node N -m symdex.train --distributed --device cuda ...`` runs
one process a GPU (NCCL; ``--device cpu`` runs N CPU processes over gloo). num_envs (``--num-envs``
or the config's) counts the worlds of all processes and must split evenly: each simulates its
share from its own seed, every PPO step averages the gradients of all, and rank 0 alone logs,
evaluates, exports and writes the checkpoints, which hold every process's state; a run resumes
with as many processes as it had (symdex.learning.distributed says what is shared).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import logging
import math
import os
import re
import signal
import sys
import time
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .algorithms import ALGOS
from .cli import KernelBuildTimer, Parser, int_argument, kernel_cache, port, positive_int, quiet_warp
from .config import ConfigError, from_dict, read_toml

ALGORITHMS = tuple(ALGOS)


@dataclass(frozen=True)
class ModelConfig:
    hidden_dims: tuple[int, ...] = (256, 256, 256)
    activation: str = "elu"
    # Symmetrised statistics keep the networks exactly equivariant (the release runs without).
    obs_normalization: bool = True
    init_std: float = 1.0  # the Gaussian policy's initial standard deviation (in action units, |a| <= 1)


@dataclass(frozen=True)
class TrainConfig:
    name: str = "box_lift"
    description: str = ""
    task: str = "box_lift"
    algo: Literal[ALGORITHMS] = "symdex"  # see symdex.algorithms
    max_iterations: int = 1500
    log_dir: str = "runs"
    torch_threads: int = 0  # 0: leave torch's default
    model: ModelConfig = field(default_factory=ModelConfig)
    runner: dict[str, Any] = field(default_factory=dict)  # RunnerConfig fields
    task_config: dict[str, Any] = field(default_factory=dict)  # the task's config dataclass fields

    def __post_init__(self) -> None:
        if self.max_iterations < 1:  # a run of none would still evaluate and export over its run's policy
            raise ValueError(f"max_iterations must be positive, got {self.max_iterations}")


def load_train_config(name_or_path: str, settings: list[str] | tuple[str, ...] = ()) -> TrainConfig:
    """A config from configs/ (or a .toml path), with ``settings`` (``--set``) applied on top."""
    path, data = read_toml(name_or_path)
    apply_settings(data, settings)
    for table in ("runner", "task_config"):
        if table in data and not isinstance(data[table], dict):
            raise ConfigError(f"{path}{' with --set' if settings else ''}: [{table}] must be a table")
    return from_dict(TrainConfig, data, str(path))


BARE_WORD = re.compile(r"[A-Za-z_][\w.:/-]*")  # a string --set may give unquoted: cuda:0, runs/x


def apply_settings(data: dict[str, Any], settings: list[str] | tuple[str, ...]) -> None:
    """Write ``dotted.key=value`` settings into a config's tables. A value is read as TOML (``true``,
    ``3e-4``, ``[256, 256]``); a bare word that is not TOML is kept as a string (``device=cuda``).
    Keys and types are checked where the tables become dataclasses, as for the file's own settings."""
    for setting in settings:
        key, equals, text = setting.partition("=")
        names = key.strip().split(".")
        if not equals or not all(names):
            raise ConfigError(f"--set {setting!r}: expected KEY=VALUE, e.g. task_config.rewards.box_rotation=2.0")
        text = text.strip()
        try:
            value = tomllib.loads(f"value = {text}")["value"]
        except tomllib.TOMLDecodeError as error:
            if not BARE_WORD.fullmatch(text):
                raise ConfigError(f"--set {setting!r}: the value is neither TOML nor a bare word ({error})") from error
            value = text
        if isinstance(value, dict):
            raise ConfigError(f"--set {setting!r}: a table would replace all of {key.strip()}; set its keys one by one")
        table = data
        for depth, name in enumerate(names[:-1]):
            table = table.setdefault(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"--set {setting!r}: {'.'.join(names[:depth + 1])} is a value, not a table")
        table[names[-1]] = value


def build(cfg: TrainConfig, num_envs: int | None, device: str | None, seed: int | None, orbit: bool = False,
          launch=None):
    """The task env and the runner a config describes, with the command line's overrides applied;
    the runner drives the env through the algorithm's adapter (``runner.env``, whose streams the
    runner's algorithms are). ``orbit`` pairs the worlds as mirror images (for viewing a policy,
    see EnvConfig.orbit). With a ``preflight.Launch`` (under torch.distributed), this process's
    share of the worlds, from its own seed (``distributed.rank_seed``)."""
    env_class, task_config, runner_config = resolve_configs(cfg, num_envs, device, seed, orbit)
    if launch is not None:
        task_config = rank_task_config(task_config, launch)
    env = env_class(task_config)
    return env, algorithm_runner(cfg.algo, env, cfg.model, runner_config)


def rank_task_config(task_config, launch, origin: str = "task_config.env.num_envs"):
    """The task config of one process of ``launch``: num_envs / world size worlds (num_envs counts
    all processes' worlds, so a config trains alike on any number of them) and the rank's seed.
    ``origin`` names where num_envs came from, for the ``UsageError`` if it does not split."""
    from .learning.distributed import rank_seed
    from .preflight import check_worlds_split

    env = task_config.env
    check_worlds_split(env.num_envs, launch, origin)
    return dataclasses.replace(task_config, env=dataclasses.replace(
        env, num_envs=env.num_envs // launch.world_size, seed=rank_seed(env.seed, launch.rank)))


def resolve_configs(cfg: TrainConfig, num_envs: int | None, device: str | None, seed: int | None,
                    orbit: bool = False):
    """The env class, task config and runner config ``build`` builds from (no simulation yet)."""
    from .learning.runner import RunnerConfig
    from .tasks import task_classes

    env_class, task_config_class = task_classes(cfg.task)
    task_data = json.loads(json.dumps(cfg.task_config))
    env_data = task_data.setdefault("env", {})
    for key, value in (("num_envs", num_envs), ("device", device), ("seed", seed), ("orbit", orbit or None)):
        if value is not None:
            env_data[key] = value
    task_config = from_dict(task_config_class, task_data, f"{cfg.name}.task_config")
    runner_data = dict(cfg.runner)
    if seed is not None:
        runner_data["seed"] = seed
    runner_config = from_dict(RunnerConfig, runner_data, f"{cfg.name}.runner")
    return env_class, task_config, runner_config


def algorithm_runner(name: str, env, model: ModelConfig, runner_config):
    """The runner of algorithm ``name`` (``symdex.algorithms.ALGOS``) on a task env: its adapter
    over the env, its networks, its PPO overrides on top of ``runner_config``'s."""
    from .learning import adapters
    from .learning.ppo import equivariant_actor_critic, mlp_actor_critic
    from .learning.runner import MultiTaskPPORunner

    algo = ALGOS[name]
    if algo.ppo:
        runner_config = dataclasses.replace(
            runner_config, ppo=dataclasses.replace(runner_config.ppo, **algo.ppo),
            subtask_ppo={key: dataclasses.replace(ppo, **algo.ppo) for key, ppo in runner_config.subtask_ppo.items()})
    if algo.networks == "equivariant":
        factory = equivariant_actor_critic(model.hidden_dims, model.activation, model.obs_normalization, model.init_std)
    else:
        factory = mlp_actor_critic(model.hidden_dims, model.activation, model.init_std)
    return MultiTaskPPORunner(getattr(adapters, algo.adapter)(env), factory, runner_config)


def export_policies(runner, out_dir: Path) -> list[Path]:
    """Each stream's deterministic policy (a subtask's, or a baseline's, see symdex.learning.adapters)
    as ONNX (and TorchScript), from its plain network."""
    import torch

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    # The exporter logs, for every export, that torchvision (whose ops it would register) is not
    # installed, and torch.export warns of its own deprecations: noise at the end of a run, about
    # nothing the run can change. Only this export's are silenced; errors still show.
    onnx_logger = logging.getLogger("torch.onnx")
    level = onnx_logger.level
    onnx_logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            for spec in runner.env.subtasks:
                actor = runner.algorithms[spec.name].actor
                plain = actor.to_plain() if hasattr(actor, "to_plain") else copy.deepcopy(actor.mlp)
                plain = plain.cpu().eval()
                example = torch.zeros(2, spec.obs_dim)
                onnx_path = out_dir / f"{spec.name}.onnx"
                torch.onnx.export(plain, (example,), str(onnx_path), input_names=["obs"], output_names=["action"],
                                  dynamic_shapes=({0: torch.export.Dim("batch")},), verbose=False)
                torch.jit.trace(plain, example).save(str(out_dir / f"{spec.name}.pt"))
                written.append(onnx_path)
    finally:
        onnx_logger.setLevel(level)
    return written


class StopRequest:
    """SIGTERM/SIGINT finish the running iteration, then the run saves a checkpoint and exports.

    Time-limited jobs (a GPU lease, a cluster slot) end with SIGTERM: without this the work since
    the last periodic checkpoint would be lost.
    """

    class Stop(Exception):
        pass

    def __init__(self) -> None:
        self.requested = False
        self._previous = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGTERM, signal.SIGINT)}

    def _handle(self, signum, frame) -> None:
        if self.requested:  # a second signal: stop at once
            signal.default_int_handler(signum, frame)
        self.requested = True
        print(f"\nsymdex: {signal.Signals(signum).name} received, stopping after this iteration", flush=True)

    def __call__(self, iteration: int, metrics: dict[str, float]) -> None:
        from .learning.distributed import any_rank

        # Under torch.distributed the processes stop together, after the same iteration, whichever got the signal.
        if any_rank(self.requested):
            raise StopRequest.Stop

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class ProgressPrinter:
    """A progress bar with throughput, reward and success, fed by the runner's callbacks."""

    def __init__(self, total: int, start: int) -> None:
        from tqdm import tqdm

        from .learning.runner import TASK_REWARD

        self.reward_key = TASK_REWARD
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
            text += (f"  eval orig {metrics['eval/success_original']:.3f} "
                     f"mirr {metrics['eval/success_mirrored']:.3f}")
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


def git_commit() -> str:
    """The checkout's commit (with ``+changes`` when the tree differs from it), or "unknown"."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                                text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+changes" if dirty else "")


def config_device(cfg: TrainConfig) -> str | None:
    """The device a config (or --set) names for its env, if any (the env's default is the CPU)."""
    env = cfg.task_config.get("env")
    device = env.get("device") if isinstance(env, dict) else None
    return device if isinstance(device, str) else None


def closing_evaluation(runner, writer, max_iterations: int):
    """The evaluation a run ends with. Logged as ``eval/*`` at the last iteration once the run has
    reached ``max_iterations`` (a config that never evaluates while learning, such as the default,
    then still leaves symdex.compare a point), unless the periodic evaluation already logged that
    iteration. A run stopped early (SIGTERM) prints it but logs nothing: its curve goes on when it
    resumes, and a point at whichever iteration one seed stopped would be a point its other seeds lack."""
    result = runner.evaluate(runner.cfg.eval_steps)
    interval = runner.cfg.eval_interval
    logged_by_learn = bool(interval) and runner.iteration % interval == 0
    if runner.iteration >= max_iterations and not logged_by_learn:
        for tag, value in result.metrics().items():
            if not math.isnan(value):  # as the runner's own logging: NaN means no episode of that kind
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

    from .learning.runner import CheckpointError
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
    if launch is not None:
        try:
            _, task_config, _ = resolve_configs(cfg, args.num_envs, device, args.seed)
            rank_task_config(task_config, launch, "--num-envs" if args.num_envs else "task_config.env.num_envs")
        except (ConfigError, KeyError, ValueError) as error:
            parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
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
    from .learning.runner import CheckpointError, TensorBoardLogWriter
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
        try:
            runner.load(str(run.checkpoint), allow_config_change=args.allow_config_change)
        except CheckpointError as error:
            parser.exit(2, f"error: cannot resume: {error}\n")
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
        progress = ProgressPrinter(cfg.max_iterations, runner.iteration)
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
    print(f"evaluation: success {result.success_rate:.3f} (original {result.success_original:.3f} on "
          f"{result.num_original}, mirrored {result.success_mirrored:.3f} on {result.num_mirrored}; per group "
          f"element {', '.join(f'{rate:.3f}' for rate in result.success_by_element)})")
    for line in progress.summary():
        print(line)
    for path in export_policies(runner, run_dir / "export"):
        print(f"exported {path}")
    policy_path = run_dir / "export" / "policy.pt"
    save_policy(str(policy_path), runner, cfg, {
        "config": cfg.name, "commit": git_commit(), "iterations": runner.iteration,
        "env_steps": runner.iteration * runner.cfg.num_steps_per_env * total_envs,
        "wall_clock_s": round(float(runner.metadata.get("wall_clock_s", 0.0)), 1),
        "device": str(env.sim.device), "num_envs": total_envs, "processes": world_size,
        "stage": runner.curriculum.stage, "success_original": result.success_original,
        "success_mirrored": result.success_mirrored, "success_by_element": list(result.success_by_element),
        "evaluation_episodes": result.num_original + result.num_mirrored})
    print(f"exported {policy_path} (python -m symdex.eval --checkpoint {policy_path})")


if __name__ == "__main__":
    main()
