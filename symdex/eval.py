"""Evaluate a trained policy: ``python -m symdex.eval --checkpoint PATH [--num-envs N] [--device cpu]``.

Rolls the policy's deterministic actions out for one episode in every world, from fresh resets
spread over the task's group elements (C2: about half start mirrored), and prints the success of
those first episodes from each element's starts (C2: original and mirrored). PATH is a policy
file (``policies/``, a run's ``export/policy.pt``), a training checkpoint, or a distilled student
(a ``symdex.distill`` run's ``export/student.pt``, acting on the global observation); the env
follows the config the policy (the student's teacher) was trained with, at the policy's
curriculum stage unless ``--stage`` says otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time

from .cli import Parser, int_argument, non_negative_int, positive_int, quiet_warp


def main(argv: list[str] | None = None) -> None:
    parser = Parser(prog="python -m symdex.eval", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, metavar="PATH",
                        help="policy file, training checkpoint or student file")
    parser.add_argument("--num-envs", type=positive_int, default=64, help="worlds, one episode each (default 64)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default cpu)")
    parser.add_argument("--seed", type=int_argument, default=0)
    parser.add_argument("--stage", type=non_negative_int,
                        help="curriculum stage to evaluate at (default: the policy's)")
    parser.add_argument("--config", help="training config, for a checkpoint saved without one (configs/ name or path)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="settings",
                        help="with --config: override one of its settings, as in symdex.train")
    args = parser.parse_args(argv)

    from .config import ConfigError
    from .experiment import load_train_config
    from .preflight import UsageError, announce_kernel_builds, check_device, check_networks

    try:
        train_config = load_train_config(args.config, args.settings) if args.config else None
    except ConfigError as error:
        parser.exit(2, f"error: {error}\n")
    if args.settings and not args.config:
        parser.exit(2, "error: --set needs --config (a policy file's own config is used as saved)\n")
    quiet_warp()
    try:
        check_device(args.device, "--device")
    except UsageError as error:
        parser.exit(2, f"error: {error}\n")
    from .learning.checkpoint import CheckpointError
    from .policy import build_for_policy, policy_from_state, read_policy_file
    from .student import STUDENT_FORMAT

    start = time.perf_counter()
    try:
        state = read_policy_file(args.checkpoint)
    except CheckpointError as error:
        parser.exit(2, f"error: {error}\n")
    if state.get("format") == STUDENT_FORMAT:
        if args.config:
            parser.exit(2, "error: --config is for checkpoints saved without one; a student file rebuilds its "
                           "teacher's env\n")
        evaluate_student(args, parser, start, state)
        return
    try:
        policy = policy_from_state(state, args.checkpoint)
        if train_config is not None:
            check_networks(policy.saved_config, train_config, args.checkpoint, f"--config {args.config}")
        cfg = policy.train_config(train_config)
    except (CheckpointError, UsageError) as error:
        parser.exit(2, f"error: {error}\n")
    announce_kernel_builds()
    try:
        env, runner = build_for_policy(policy, args.num_envs, args.device, args.seed, stage=args.stage,
                                       train_config=train_config)
    except (CheckpointError, ConfigError, KeyError, ValueError) as error:
        parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
    print(f"symdex.eval: {args.checkpoint} ({cfg.task}, {cfg.algo}, trained config {cfg.name!r}); "
          f"{env.num_envs} worlds on {env.sim.device}, stage {env.curriculum_stage}, "
          f"{env.max_episode_length}-step episodes")
    print_success(runner.evaluate(env.max_episode_length), start)
    sys.stdout.flush()


def print_success(result, start: float) -> None:
    print(f"{result.describe()} ({time.perf_counter() - start:.0f} s)")


def evaluate_student(args, parser, start: float, state: dict) -> None:
    from .config import ConfigError
    from .learning.checkpoint import CheckpointError
    from .preflight import announce_kernel_builds
    from .student import build_for_student

    announce_kernel_builds()
    try:
        env, runner, what = build_for_student(args.checkpoint, args.num_envs, args.device, args.seed, args.stage,
                                              state)
    except (CheckpointError, ConfigError, KeyError, ValueError) as error:
        parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
    print(f"symdex.eval: {args.checkpoint} ({what}); {env.num_envs} worlds on {env.sim.device}, "
          f"stage {env.curriculum_stage}, {env.max_episode_length}-step episodes")
    print_success(runner.evaluate(env.max_episode_length), start)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
