"""``python -m symdex.dashboard``: serve a symmetric rollout, or replay a recorded one.

    python -m symdex.dashboard --task tabletop            # the bare scene, random mirrored actions
    python -m symdex.dashboard --task four_arm_table      # C4: four rotated copies
    python -m symdex.dashboard --task box_lift --checkpoint policies/box_lift/policy.pt
    python -m symdex.dashboard --replay rollout.npz
"""

from __future__ import annotations

import argparse
import dataclasses

from symdex.groups import C2, C4, CyclicGroup, Representation, mirror_xz, quarter_turn_z

# Bare scenes whose symmetry is not the bimanual xz mirror.
SCENE_GROUPS: dict[str, tuple[CyclicGroup, Representation]] = {"four_arm_table": (C4, quarter_turn_z())}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m symdex.dashboard", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--task", help="a task (box_lift) or a bare scene of usd/scenes (tabletop, four_arm_table)")
    what.add_argument("--replay", metavar="FILE", help="play back a recording saved from the dashboard")
    parser.add_argument("--checkpoint", metavar="PATH",
                        help="policy file or training checkpoint whose policy drives a task")
    parser.add_argument("--config", help="training config (configs/) the task env and networks follow (default: "
                                         "the checkpoint's own, else cpu_default)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8080, help="0 picks a free port")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    from symdex.dashboard.app import Dashboard, serve_forever
    from symdex.dashboard.recording import ReplaySource
    from symdex.dashboard.rollout import RolloutSource, SceneRollout
    from symdex.dashboard.task import NotAnOrbitEnv, TaskRollout, subtask_actor_policy
    from symdex.tasks import TASKS

    source: RolloutSource
    if args.replay:
        source = ReplaySource(args.replay, device=args.device)
    elif args.task in TASKS:
        from symdex.config import ConfigError
        from symdex.learning.runner import CheckpointError
        from symdex.policy import build_for_policy, load_policy
        from symdex.train import build, load_train_config

        # One world per element of the task's group (C2), built and networked as the config trains them.
        try:
            cfg = load_train_config(args.config) if args.config else None
            if args.checkpoint:
                trained = load_policy(args.checkpoint)
                cfg = dataclasses.replace(trained.train_config(cfg), task=args.task)
                env, runner = build_for_policy(trained, C2.order, args.device, args.seed, orbit=True, train_config=cfg)
                policy = subtask_actor_policy(env, {name: alg.actor for name, alg in runner.algorithms.items()})
            else:
                cfg = dataclasses.replace(cfg or load_train_config("cpu_default"), task=args.task)
                env, _ = build(cfg, num_envs=C2.order, device=args.device, seed=args.seed, orbit=True)
                policy = None
        except (CheckpointError, ConfigError, KeyError, ValueError) as error:
            parser.exit(2, f"error: {error.args[0] if isinstance(error, KeyError) else error}\n")
        try:
            source = TaskRollout(env, policy, task=args.task)
        except NotAnOrbitEnv as error:
            parser.exit(2, f"error: {error}\n")
    else:
        if args.checkpoint:
            parser.error(f"--checkpoint needs a task ({', '.join(sorted(TASKS))}); {args.task!r} is a bare scene")
        from symdex.sim.simulation import SimConfig, Simulation
        from symdex.sim.symmetry import derive_symmetry

        group, r3 = SCENE_GROUPS.get(args.task, (C2, mirror_xz()))
        sim = Simulation(SimConfig(scene=args.task, num_worlds=group.order, device=args.device))
        source = SceneRollout(sim, derive_symmetry(sim, group, r3))
    serve_forever(Dashboard(source, host=args.host, port=args.port, seed=args.seed))


if __name__ == "__main__":
    main()
