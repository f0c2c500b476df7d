"""The paper's Fig. 4 grid, filled across GPU calls: ``python -m symdex.grid [--list] ...``.

Tasks x algorithms x seeds, every run trained at curriculum stage 0 (the paper's initial training;
its curriculum is a fine-tuning phase afterwards) with its task's config (``configs/<task>.toml``,
the paper's PPO settings) for one budget of env-steps, which each config turns into iterations
(num_envs x num_steps_per_env env-steps an iteration). Each run is a ``symdex.train`` run folder,
``ROOT/<task>/<algo>/seed<k>/``; its state is read from its folder alone:

- missing: nothing there yet;
- unfinished: it resumes from its newest checkpoint (from scratch if it has none);
- finished: its events hold an evaluation at the budget's iteration or later (the train CLI logs its
  closing evaluation at the last iteration; one stopped early logs none).

``--list`` prints that table and what is left. Without it, the runs not finished are trained one
process a device (``--devices``; one card: one run at a time), unfinished ones first, then the
missing by task, seed and algorithm, so that every algorithm gets a seed before any gets a
second, until ``--time-budget`` seconds have passed: ``--stop-margin`` seconds before the end each
run gets SIGTERM (none starts with less than ``--min-start`` seconds to go before then), on which it
finishes its iteration, saves a checkpoint, evaluates, exports and ends (SIGKILL at the end if it
has not: its checkpoint is written first). The grid
takes SIGTERM/SIGINT the same way. Each run's output goes to its ``train.log`` (without MuJoCo-Warp's
overflow prints); its progress lines are echoed.

Across GPU calls (docs/baselines.md): the call carries ROOT in and ``--pack DIR`` leaves one tar a
run it touched under DIR (its run.json, train.log, the event files written in this call, and, unless
finished, its newest checkpoint: a finished run needs only its events, and ROOT must stay small
enough to carry); ``--unpack DIR`` files such tars back into ROOT, keeping one checkpoint an
unfinished run and none of a finished one, and the kernel cache beside them where
``tools/gpu_call.sh`` keeps it. ``--publish DIR`` writes the runs' run.json and the few scalars the
figure needs, small enough to commit, for ``python -m symdex.compare DIR``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from .algorithms import ALGOS
from .config import ConfigError
from .runs import newest_checkpoint
from .experiment import load_train_config, resolve_configs

FIG4_TASKS = ("box_lift", "handover")
FIG4_ALGOS = ("symdex", "symdex-aug", "e-ppo", "ippo", "e-ippo", "sm-c")  # SYMDEX and the paper's five baselines
# 2x SYMDEX's own time to a plateau at stage 0: the shipped box-lift run (docs/results.md) was
# evaluated at 0.000 / 0.000 at iteration 60 and 1.000 / 1.000 (original / mirrored) at 80 and
# 100, 21 M env-steps; 160 iterations of configs/box_lift.toml (4096 worlds x 64 steps) give the
# baselines twice that.
DEFAULT_ENV_STEPS = 160 * 4096 * 64  # 41,943,040
STAGE_0 = ("runner.curriculum.enabled=false",)
THROUGHPUT = 100_000  # env-steps/s of one box-lift run on an H100 or H200 in the contact state (docs/results.md)
# What MuJoCo-Warp prints for every contact or constraint overflow (the env logs the share of
# worlds hit as sim/overflow/*): thousands of lines a run once the hands grasp.
NOISE = ("overflow - please increase", "To disable the print warning")
ECHOED = ("symdex:", "resumed from", "no checkpoint in", "stopped at", "evaluation:", "error", "Traceback")
CHECKPOINT = re.compile(r"model_(\d+)\.pt")
# The scalars --publish keeps: the figure's axes and rates, and the training's own success and reward
# (~180 bytes an iteration, where the full events take ~3.7 kB).
PUBLISHED = frozenset({"perf/env_steps", "eval/success", "eval/success_original", "eval/success_mirrored",
                       "eval/overflowed_worlds", "episode/success", "reward/all_subtasks"})


@dataclass(frozen=True)
class Run:
    task: str
    algo: str
    seed: int
    folder: Path
    target: int  # iterations
    env_steps_per_iteration: int

    @property
    def name(self) -> str:
        return f"{self.task}/{self.algo}/seed{self.seed}"


@dataclass(frozen=True)
class Status:
    run: Run
    state: str  # missing, unfinished, finished
    checkpoint: int | None  # the newest checkpoint's iteration
    logged: int  # the last iteration in the events
    success: tuple[float, float] | None  # the last evaluation's (original, mirrored)

    @property
    def remaining_env_steps(self) -> int:
        if self.state == "finished":
            return 0
        return (self.run.target - (self.checkpoint or 0)) * self.run.env_steps_per_iteration


def parse_env_steps(text: str) -> int:
    """``41943040``, ``4.2e7`` or ``42M`` (k, M, G)."""
    scale = {"k": 1e3, "m": 1e6, "g": 1e9}.get(text[-1:].lower(), 1)
    try:
        value = float(text[:-1] if scale != 1 else text) * scale
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of env-steps (41943040, 4.2e7, 42M), got {text!r}")
    if not value >= 1:
        raise argparse.ArgumentTypeError(f"the budget must be at least one env-step, got {text!r}")
    return int(value)


def plan(root: Path, tasks, algos, seeds, env_steps: int, config: str | None, settings) -> list[Run]:
    """The grid's runs, each with the iterations its config needs for ``env_steps``."""
    runs = []
    for task in tasks:
        cfg = dataclasses.replace(load_train_config(config or task, [*STAGE_0, *settings]), task=task)
        _, task_config, runner_config = resolve_configs(cfg, None, None, None)
        per_iteration = task_config.env.num_envs * runner_config.num_steps_per_env
        target = math.ceil(env_steps / per_iteration)
        runs += [Run(task, algo, seed, root / task / algo / f"seed{seed}", target, per_iteration)
                 for seed, algo in itertools.product(seeds, algos)]
    return runs


def read_status(run: Run) -> Status:
    """A run's state from its folder (see the module docstring)."""
    from .runs import read_scalars

    info_path = run.folder / "run.json"
    if info_path.is_file():
        try:
            info = json.loads(info_path.read_text())
            saved = (info["task"], info["algo"])
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise SystemExit(f"error: {info_path} does not name its run's task and algo ({error!r})") from None
        if saved != (run.task, run.algo):
            raise SystemExit(f"error: {run.folder} holds a run of {saved[0]} with {saved[1]}, not {run.name}: "
                             "move it out of the grid's folder")
    newest = newest_checkpoint(run.folder / "checkpoints")
    checkpoint = int(CHECKPOINT.fullmatch(newest.name).group(1)) if newest else None
    scalars = read_scalars(run.folder / "tensorboard") if (run.folder / "tensorboard").is_dir() else {}
    logged = max(scalars.get("perf/env_steps", {0: 0.0}))
    rates = {kind: scalars.get(f"eval/success_{kind}", {}) for kind in ("original", "mirrored")}
    evaluated = sorted(set(scalars.get("eval/success", {})).union(*rates.values()))
    success = None
    if evaluated:
        success = tuple(rate.get(evaluated[-1], math.nan) for rate in rates.values())
    if evaluated and evaluated[-1] >= run.target:
        state = "finished"
    elif info_path.is_file() or checkpoint is not None or logged:
        state = "unfinished"
    else:
        state = "missing"
    return Status(run, state, checkpoint, logged, success)


def print_table(statuses: list[Status], root: Path) -> None:
    print(f"{'run':28s} {'state':10s} {'iterations':>12s} {'checkpoint':>10s} {'env-steps':>13s}  last evaluation")
    for status in statuses:
        run = status.run
        done = run.target if status.state == "finished" else (status.checkpoint or 0)
        evaluation = "" if status.success is None else "original {:.3f}, mirrored {:.3f}".format(*status.success)
        print(f"{run.name:28s} {status.state:10s} {f'{done}/{run.target}':>12s} "
              f"{'' if status.checkpoint is None else status.checkpoint:>10} "
              f"{done * run.env_steps_per_iteration:>13,}  {evaluation}")
    counts = {state: sum(s.state == state for s in statuses) for state in ("finished", "unfinished", "missing")}
    remaining = sum(s.remaining_env_steps for s in statuses)
    size = sum(path.stat().st_size for path in root.rglob("*") if path.is_file()) if root.is_dir() else 0
    print(f"{counts['finished']} finished, {counts['unfinished']} unfinished, {counts['missing']} missing; "
          f"{remaining / 1e6:,.1f} M env-steps left, {remaining / THROUGHPUT / 3600:.2f} h of training at "
          f"{THROUGHPUT // 1000}k env-steps/s; {root} holds {size / 2**20:.1f} MiB (what a GPU call carries in)")


def order(statuses: list[Status]) -> list[Status]:
    """What is left, unfinished runs first (their checkpoints are what the call carried in), then
    the missing ones in the grid's order (task, seed, algorithm)."""
    return ([s for s in statuses if s.state == "unfinished"] + [s for s in statuses if s.state == "missing"])


def train_command(run: Run, config: str | None, settings, device: str | None) -> list[str]:
    command = [sys.executable, "-m", "symdex.train", "--config", config or run.task, "--task", run.task,
               "--algo", run.algo, "--seed", str(run.seed), "--max-iterations", str(run.target),
               "--log-dir", str(run.folder), "--resume", "auto"]
    for setting in (*STAGE_0, *settings):
        command += ["--set", setting]
    return command + (["--device", device] if device else [])


class Process:
    """One run's training process, its output filtered into the run's train.log."""

    def __init__(self, run: Run, command: list[str], cwd: Path) -> None:
        self.run = run
        run.folder.mkdir(parents=True, exist_ok=True)
        self.log = open(run.folder / "train.log", "a")
        # Its own process group: a Ctrl-C at the terminal reaches the grid alone, which passes one
        # SIGTERM on (a second signal would stop the run without its checkpoint). The same session,
        # so that whatever ends the grid's session ends it too.
        self.popen = subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                      errors="replace", bufsize=1, process_group=0,
                                      env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.started = time.monotonic()
        self.signalled = self.killed = False
        self.reader = threading.Thread(target=self._copy_output, daemon=True)
        self.reader.start()

    def _copy_output(self) -> None:
        for line in self.popen.stdout:
            if any(noise in line for noise in NOISE):
                continue
            self.log.write(line)
            self.log.flush()
            if line.startswith(ECHOED) or "eval orig" in line:
                print(f"  {self.run.name}: {line.rstrip()}", flush=True)

    def terminate(self) -> None:
        if not self.signalled:
            self.popen.send_signal(signal.SIGTERM)
            self.signalled = True

    def kill(self) -> None:
        self.popen.kill()
        self.killed = True

    def finish(self) -> int:
        self.reader.join()
        self.log.close()
        return self.popen.wait()


def run_grid(pending: list[Status], devices: list[str | None], budget_s: float, min_start_s: float,
             stop_margin_s: float, command_for, cwd: Path) -> tuple[list[Run], list[Run]]:
    """Train ``pending`` in order, one process a device, within ``budget_s``; the runs started and
    those whose process failed (one killed at the end, still running after its SIGTERM, has not)."""
    start = time.monotonic()
    deadline = start + budget_s
    queue = list(pending)
    slots: dict[str | None, Process | None] = dict.fromkeys(devices)
    started, failed = [], []
    stop = threading.Event()

    def request_stop(signum, frame) -> None:
        print(f"symdex.grid: {signal.Signals(signum).name} received: the runs stop and save, no more start",
              flush=True)
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        while True:
            now = time.monotonic()
            for device, process in slots.items():
                if process is not None and process.popen.poll() is not None:
                    code = process.finish()
                    slots[device] = None
                    # Killed at the end, it has its checkpoint of the SIGTERM unless its iteration outlasted the margin.
                    outcome = ("killed at the budget's end" if process.killed else
                               "FAILED (see its train.log)" if code else "ended")
                    print(f"{process.run.name} {outcome} after {now - process.started:.0f} s "
                          f"({now - start:.0f} s into the call)", flush=True)
                    if code and not process.killed:
                        failed.append(process.run)
            for device in [device for device, process in slots.items() if process is None]:
                if queue and not stop.is_set() and deadline - stop_margin_s - now >= min_start_s:
                    status = queue.pop(0)
                    print(f"start {status.run.name} ({status.state}, from iteration {status.checkpoint or 0} to "
                          f"{status.run.target}){'' if device is None else ' on ' + device}", flush=True)
                    slots[device] = Process(status.run, command_for(status.run, device), cwd)
                    started.append(status.run)
            running = [process for process in slots.values() if process is not None]
            if not running:
                break
            for process in running:
                if stop.is_set() or now >= deadline - stop_margin_s:
                    process.terminate()
                if now >= deadline and not process.killed:
                    process.kill()
            time.sleep(0.2)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if queue:
        print(f"{len(queue)} runs not started in this call: {', '.join(s.run.name for s in queue)}", flush=True)
    return started, failed


def pack(runs: list[Run], root: Path, out: Path, since: float) -> list[Path]:
    """One tar a run under ``out`` (see the module docstring); ``since``: the call's start (time.time())."""
    out.mkdir(parents=True, exist_ok=True)
    if len(runs) > 7:
        print(f"warning: {len(runs)} tars, and a GPU call brings back 8 files (the kernel cache one of them)",
              flush=True)
    written = []
    for run in runs:
        status = read_status(run)
        members = [run.folder / name for name in ("run.json", "train.log") if (run.folder / name).is_file()]
        members += [path for path in sorted((run.folder / "tensorboard").glob("events.out.tfevents.*"))
                    if path.stat().st_mtime >= since]
        newest = newest_checkpoint(run.folder / "checkpoints")
        if newest is not None and status.state != "finished":
            members.append(newest)
        path = out / f"{run.task}-{run.algo}-seed{run.seed}.tar"
        with tarfile.open(path, "w") as tar:
            for member in members:
                tar.add(member, arcname=str(member.relative_to(root)))
        written.append(path)
        print(f"packed {path} ({path.stat().st_size / 2**20:.1f} MiB, {status.state})", flush=True)
    return written


def unpack(source: Path, root: Path, runs: list[Run]) -> None:
    """File the tars of ``pack`` (and a kernel cache) from ``source`` into the grid at ``root``."""
    tars = sorted(source.glob("*.tar"))
    if not tars:
        raise SystemExit(f"error: {source} holds no tar of symdex.grid --pack")
    by_folder = {run.folder: run for run in runs}
    for path in tars:
        with tarfile.open(path) as tar:
            names = tar.getnames()
            folders = {root.joinpath(*Path(name).parts[:3]) for name in names}
            if len(folders) != 1 or next(iter(folders)) not in by_folder:
                raise SystemExit(f"error: {path} does not hold one run of this grid (its files: {names[:3]}...)")
            tar.extractall(root, filter="data")
        run = by_folder[next(iter(folders))]
        status = read_status(run)
        checkpoints = sorted((run.folder / "checkpoints").glob("model_*.pt"),
                             key=lambda p: int(CHECKPOINT.fullmatch(p.name).group(1)))
        for stale in checkpoints if status.state == "finished" else checkpoints[:-1]:
            stale.unlink()
        print(f"unpacked {path.name} -> {run.folder} ({status.state})")
    cache = source / "kernel-cache.tar.xz"
    if cache.is_file():
        target = Path("runs/gpu/kernel-cache.tar.xz")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(cache, target)
        print(f"kernel cache -> {target}")


def publish(runs: list[Run], root: Path, dest: Path) -> None:
    """Each run's run.json and the scalars of ``PUBLISHED`` (merged over its event files, a later
    call's replacing an earlier one's iterations) as one event file under ``dest``, in the grid's
    layout: what symdex.compare draws the figure from, ~30 kB a run of 160 iterations where its full
    events are ~0.6 MB."""
    from .runs import read_scalars
    from .learning.runner import TensorBoardLogWriter

    for run in runs:
        if not (run.folder / "run.json").is_file():
            continue
        target = dest / run.folder.relative_to(root)
        (target / "tensorboard").mkdir(parents=True, exist_ok=True)
        for stale in (target / "tensorboard").glob("events.out.tfevents.*"):
            stale.unlink()
        shutil.copyfile(run.folder / "run.json", target / "run.json")
        scalars = read_scalars(run.folder / "tensorboard")
        writer = TensorBoardLogWriter(str(target / "tensorboard"))
        for tag, values in scalars.items():
            if tag in PUBLISHED:
                for iteration, value in sorted(values.items()):
                    writer.add_scalar(tag, value, iteration)
        writer.stop()
        print(f"published {run.name} -> {target}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m symdex.grid", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("runs/fig4"), help="the grid's folder (default runs/fig4)")
    parser.add_argument("--tasks", nargs="+", default=list(FIG4_TASKS))
    parser.add_argument("--algos", nargs="+", default=list(FIG4_ALGOS), choices=list(ALGOS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--env-steps", type=parse_env_steps, default=DEFAULT_ENV_STEPS,
                        help=f"every run's budget (default {DEFAULT_ENV_STEPS:,}: 160 iterations of 4096 worlds x 64 "
                             "steps, twice SYMDEX's time to its plateau on box-lift)")
    parser.add_argument("--config", help="one config for every task (default: each task's configs/<task>.toml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="settings",
                        help="a config setting for every run (as symdex.train's; repeatable)")
    parser.add_argument("--list", action="store_true", help="print the runs' states and train nothing")
    parser.add_argument("--time-budget", type=float, help="seconds of training in all (required to train)")
    parser.add_argument("--devices", nargs="+", help="one process on each (cuda:0 cuda:1 ...; default the config's)")
    parser.add_argument("--min-start", type=float, default=150.0,
                        help="start no run with fewer seconds to go before the stop (its build and first "
                             "iterations; default 150)")
    parser.add_argument("--stop-margin", type=float, default=45.0,
                        help="SIGTERM the runs this many seconds before the budget ends (to finish the iteration, "
                             "save, evaluate and export; default 45)")
    parser.add_argument("--pack", type=Path, metavar="DIR", help="after training, one tar a touched run under DIR")
    parser.add_argument("--unpack", type=Path, metavar="DIR", help="file the tars of --pack in DIR into the grid")
    parser.add_argument("--publish", type=Path, metavar="DIR",
                        help="write each run's run.json and the scalars symdex.compare needs, small enough to "
                             "commit, under DIR (e.g. docs/fig4), and train nothing")
    args = parser.parse_args(argv)
    seeds_given = len(set(args.seeds))
    if seeds_given != len(args.seeds) or min(args.seeds) < 0:
        parser.error(f"--seeds must be distinct and not negative, got {args.seeds}")
    from .tasks import TASKS

    unknown = [task for task in args.tasks if task not in TASKS]
    if unknown:
        parser.error(f"unknown tasks {unknown}; available tasks: {sorted(TASKS)}")
    if not (args.list or args.unpack or args.publish) and args.time_budget is None:
        parser.error("--time-budget SECONDS is needed to train (--list prints the states alone)")
    if args.time_budget is not None and args.time_budget <= args.stop_margin:
        parser.error(f"--time-budget ({args.time_budget:g} s) must exceed --stop-margin ({args.stop_margin:g} s)")
    if args.devices and len(set(args.devices)) != len(args.devices):
        parser.error(f"--devices must be distinct, got {args.devices}")
    root = args.root.resolve()
    try:
        runs = plan(root, args.tasks, args.algos, args.seeds, args.env_steps, args.config, args.settings)
    except (ConfigError, KeyError, ValueError) as error:
        parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
    if args.unpack:
        unpack(args.unpack, root, runs)
    statuses = [read_status(run) for run in runs]
    print(f"grid {root}: {len(args.tasks)} tasks x {len(args.algos)} algorithms x {seeds_given} seeds at stage 0, "
          f"{args.env_steps:,} env-steps a run (" + ", ".join(
              f"{task}: {run.target} iterations" for task, run in {r.task: r for r in runs}.items()) + ")")
    print_table(statuses, root)
    if args.publish:
        publish(runs, root, args.publish.resolve())
    if args.list or args.unpack or args.publish:
        return
    since = time.time()
    started, failed = run_grid(order(statuses), args.devices or [None], args.time_budget, args.min_start,
                               args.stop_margin,
                               lambda run, device: train_command(run, args.config, args.settings, device),
                               Path.cwd())
    if args.pack:
        pack(started, root, args.pack, since)
    print_table([read_status(run) for run in runs], root)
    if failed:
        sys.exit(f"{len(failed)} runs failed (see their train.log): {', '.join(run.name for run in failed)}")


if __name__ == "__main__":
    main()
