"""``python -m symdex.dashboard``: serve a symmetric rollout, or replay a recorded one.

    python -m symdex.dashboard --task tabletop            # the bare scene, random mirrored actions
    python -m symdex.dashboard --task four_arm_table      # C4: four rotated copies
    python -m symdex.dashboard --task box_lift --checkpoint policies/box_lift/policy.pt
    python -m symdex.dashboard --task handover            # its scripted solution under "Actions"
    python -m symdex.dashboard --replay dashboard/rollout.npz
    python -m symdex.dashboard --run runs/lift --run runs/lift_b   # every logged scalar of two runs
    python -m symdex.dashboard --task box_lift --checkpoint runs/lift/export/policy.pt --run runs/lift
    python -m symdex.dashboard --task box_lift --run runs/lift   # its newest checkpoint, swapped in as it trains

With --task and --run but no --checkpoint, the policy is the newest checkpoints/model_N.pt of the
first --run, looked for every few seconds and swapped in at an episode boundary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from symdex.cli import Parser, int_argument, port, quiet_warp
from symdex.groups import C2, C4, CyclicGroup, Representation, mirror_xz, quarter_turn_z
from symdex.preflight import is_loopback

# Bare scenes whose symmetry is not the bimanual xz mirror.
SCENE_GROUPS: dict[str, tuple[CyclicGroup, Representation]] = {"four_arm_table": (C4, quarter_turn_z())}


def run_config(run: str, task: str):
    """The training config a run was started with (its run.json, which the train CLI writes), for
    following its checkpoints; None where the run has no run.json. Raises UsageError where the run
    trains another task than ``task``."""
    from symdex.config import ConfigError, from_dict
    from symdex.preflight import UsageError
    from symdex.experiment import TrainConfig

    path = Path(run) / "run.json"
    if not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
        cfg = from_dict(TrainConfig, saved["train_config"], str(path))
    except (OSError, ValueError, KeyError, TypeError, ConfigError) as error:
        raise UsageError(f"{path} does not describe a run's config ({error}); name it with --config") from None
    if cfg.task != task:
        raise UsageError(f"--task {task}, but {run} trains {cfg.task}: its checkpoints cannot play {task}")
    return cfg


def main(argv: list[str] | None = None) -> None:
    parser = Parser(prog="python -m symdex.dashboard", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--task", help="a task (box_lift) or a bare scene of usd/scenes (tabletop, four_arm_table)")
    what.add_argument("--replay", metavar="FILE", help="play back a recording saved from the dashboard")
    parser.add_argument("--run", metavar="DIR", action="append", default=[],
                        help="a training run (its directory or its tensorboard/): its logged scalars, re-read while "
                             "it trains; repeat to compare runs")
    parser.add_argument("--checkpoint", metavar="PATH",
                        help="policy file or training checkpoint whose policy drives a task (default with --run: "
                             "the run's newest checkpoint, followed while it trains)")
    parser.add_argument("--config", help="training config (configs/) the task env and networks follow (default: "
                                         "the checkpoint's own, else cpu_default)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="the address to serve on (default: this machine only; any other lets every machine "
                             "that reaches it drive the dashboard)")
    parser.add_argument("--port", type=port, default=8080, help="0 picks a free port")
    parser.add_argument("--output-dir", metavar="DIR",
                        help="where the page's Save recording and Export frames write, and nowhere else (default: "
                             "the first --run's dashboard/, else dashboard/ in the working directory)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int_argument, default=0)
    args = parser.parse_args(argv)
    if not (args.task or args.replay or args.run):
        parser.error("one of the arguments --task --replay --run is required")
    output_dir = Path(args.output_dir or (Path(args.run[0]) / "dashboard" if args.run else "dashboard"))

    # Everything the command line names is checked before the build, which takes seconds (minutes on
    # an empty kernel cache), and in order of what the checks cost: names, files and the address
    # first, before any import of Warp (seconds), torch (for a checkpoint) or Newton (the build's).
    from symdex.config import ConfigError
    from symdex.dashboard.recording import RecordingError, load_recording
    from symdex.dashboard.training import RunError, event_directory
    from symdex.preflight import UsageError, check_device, check_host, check_writable_dir, task_names
    from symdex.sim.assets import scene_names

    tasks = task_names()
    try:
        check_host(args.host)
        check_writable_dir(output_dir, "--output-dir" if args.output_dir else "the dashboard's output folder")
        for run in args.run:
            event_directory(run)
        if args.task and args.task not in tasks:
            if args.task not in scene_names():
                scenes = [name for name in scene_names() if name not in tasks]
                raise UsageError(f"--task {args.task!r} is neither a task {tasks} nor a scene {scenes}")
            if args.checkpoint:
                raise UsageError(f"--checkpoint needs a task ({', '.join(tasks)}); {args.task!r} is a bare scene")
        if args.checkpoint and not Path(args.checkpoint).is_file():
            raise UsageError(f"cannot read checkpoint {args.checkpoint}: no such file")
        if args.task in tasks:
            from symdex.experiment import load_train_config

            cfg = load_train_config(args.config) if args.config else None
        if args.replay:
            recording = load_recording(args.replay)
        quiet_warp()  # before Warp's first use, which prints its banner otherwise
        check_device(args.device, "--device")
        trained = None
        if args.task in tasks:
            if args.checkpoint:
                trained, cfg = checked_policy(args.checkpoint, args.task, cfg, args.config)
            elif args.run and cfg is None:
                cfg = run_config(args.run[0], args.task)
            cfg = dataclasses.replace(cfg or load_train_config("cpu_default"), task=args.task)
    except (ConfigError, RecordingError, RunError, UsageError) as error:
        parser.exit(2, f"error: {error}\n")
    if not is_loopback(args.host):
        drives = (f"the simulation, and what it writes into {output_dir}" if args.task or args.replay else
                  "its controls")
        print(f"warning: serving on {args.host}: every machine that reaches this port can open the page, and every "
              f"page drives {drives}", flush=True)
    if not (args.task or args.replay):
        from symdex.dashboard.training import serve_runs

        serve_runs(args.run, host=args.host, port=args.port)
        return

    from symdex.dashboard.app import Dashboard, serve_forever
    from symdex.dashboard.task import NotAnOrbitEnv

    def build():
        """The rollout to show; called once the page is served, which says what the build is doing."""
        if args.replay:
            from symdex.dashboard.recording import ReplaySource
            from symdex.sim.assets import AssetError

            try:
                return ReplaySource(args.replay, recording, device=args.device)
            except AssetError as error:  # a FileNotFoundError: the one-line refusals catch ValueErrors
                raise UsageError(str(error)) from None
        if args.task in tasks:
            return build_task(args, cfg, trained)
        from symdex.dashboard.rollout import SceneRollout
        from symdex.sim.simulation import SimConfig, Simulation
        from symdex.sim.symmetry import derive_symmetry

        group, r3 = SCENE_GROUPS.get(args.task, (C2, mirror_xz()))
        sim = Simulation(SimConfig(scene=args.task, num_worlds=group.order, device=args.device))
        return SceneRollout(sim, derive_symmetry(sim, group, r3))

    from symdex.learning.checkpoint import CheckpointError

    try:
        dashboard = Dashboard(build, host=args.host, port=args.port, seed=args.seed, output_dir=output_dir,
                              announce=lambda line: print(line, flush=True))
    except (CheckpointError, ConfigError, KeyError, ValueError, NotAnOrbitEnv) as error:
        parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
    if args.run:
        dashboard.watch_runs(args.run)
    serve_forever(dashboard)


def checked_policy(path: str, task: str, cfg, config_name: str | None):
    """The policy file or checkpoint at ``path`` and the config that rebuilds its env (``cfg``, from
    ``--config``, if given), refused in one line where it plays another task or other networks."""
    from symdex.learning.checkpoint import CheckpointError
    from symdex.policy import load_policy
    from symdex.preflight import UsageError, check_networks

    try:
        trained = load_policy(path)
        trained_task = (trained.saved_config or {}).get("task")
        if trained_task is not None and trained_task != task:
            raise UsageError(f"{path} is a {trained_task} policy; use --task {trained_task}")
        if cfg is not None:
            check_networks(trained.saved_config, cfg, path, f"--config {config_name}")
        return trained, trained.train_config(cfg)
    except CheckpointError as error:
        raise UsageError(str(error)) from None


def build_task(args: argparse.Namespace, cfg, trained):
    """A task's rollout, with one world per element of the task's group (C2: two, C4: four), built
    and networked as the config trains them, driven by ``trained``, by the newest checkpoint of the
    first ``--run``, or by the action modes alone (random, zero, the task's scripted solution)."""
    from symdex.dashboard.task import TaskRollout
    from symdex.policy import build_for_policy
    from symdex.tasks import TASKS
    from symdex.experiment import build

    order = TASKS[args.task][0].space.group.order
    follower = None
    if trained is not None:
        env, runner = build_for_policy(trained, order, args.device, args.seed, orbit=True, train_config=cfg)
        policy = runner.env.policy({name: alg.actor for name, alg in runner.algorithms.items()})
    elif args.run:
        from symdex.dashboard.follow import CheckpointFollower

        env, runner = build(cfg, num_envs=order, device=args.device, seed=args.seed, orbit=True)
        actors = {name: alg.actor for name, alg in runner.algorithms.items()}
        policy = runner.env.policy(actors)
        follower = CheckpointFollower(Path(args.run[0]) / "checkpoints", runner.env.subtasks, actors)
    else:
        env, _ = build(cfg, num_envs=order, device=args.device, seed=args.seed, orbit=True)
        policy = None
    return TaskRollout(env, policy, task=args.task, policy_name=args.checkpoint or "", follower=follower)


if __name__ == "__main__":
    main()
