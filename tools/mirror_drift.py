"""How far a policy's symmetric worlds drift apart, and how much of that is round-off amplified by
contact (docs/dashboard.md's table).

The dashboard's rollout (two worlds, s0 and g.s0, of one orbit env) and ``--copies`` more of it,
built alike: in each copy, after each reset, world s0's joints are nudged by ``--delta`` rad each
(random signs, other ones for each copy; its g.s0 by the mirror image). The policy drives them all.
Per episode it prints the largest mirror error (the rollout's g.s0 against g applied to its s0),
the smallest and largest over the copies of the largest copy error (a nudged s0 against the
rollout's), the steps where each first exceeds 1e-5 m, and how the worlds ended; up to the first
world's end (the env restarts a world at random then). A nudge of float32 rounding's size (1e-7
rad) shows how far contact amplifies a difference that small: a mirror error within the copies'
is round-off, one far beyond them would be an asymmetry of the model.

    python tools/mirror_drift.py --checkpoint policies/box_lift/policy.pt --episodes 7 --copies 4
    python tools/mirror_drift.py --checkpoint policies/box_lift/policy.pt --cone elliptic
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from symdex.dashboard.rollout import MirrorMeter  # noqa: E402
from symdex.policy import build_for_policy, load_policy  # noqa: E402
from symdex.cli import quiet_warp  # noqa: E402

ONSET = 1e-5  # m: an error this large is past round-off (float32 FK of a mirrored pose: ~1e-6)


def nudge(env, seed: int, delta: float):
    """Nudge world s0's joints by ``delta`` (random signs from ``seed``), g.s0's by the mirror image."""
    sim = env.sim
    q = sim.robot_q().copy()
    q[0] += delta * np.random.default_rng(seed).choice([-1.0, 1.0], q.shape[1])
    q[1] = env.symmetry.joints(1).apply(q[0])
    sim.reset(np.ones(2, bool), q)
    return env.get_observations()


def episode(rollout, copies, meter, seed: int, delta: float) -> dict:
    """One episode from the orbit of ``seed`` in the rollout and its copies, up to the first world's end."""
    (env, policy) = rollout
    obs = env.reset_orbit(seed)
    copy_obs = []
    for k, (copy_env, _) in enumerate(copies):
        copy_obs.append(copy_env.reset_orbit(seed))
        if delta:
            copy_obs[k] = nudge(copy_env, 1000 * seed + k, delta)
    mirror, copy = 0.0, np.zeros(len(copies))
    onset = {"mirror": None, "copy": None}
    for step in range(1, env.max_episode_length + 1):
        with torch.inference_mode():
            obs, _, dones, extras = env.step(policy(obs))
            copy_dones = []
            for k, (copy_env, copy_policy) in enumerate(copies):
                copy_obs[k], _, done, _ = copy_env.step(copy_policy(copy_obs[k]))
                copy_dones.append(bool(done[0]))
        body_q = env.sim.body_poses()
        if dones.any() or any(copy_dones):
            success = extras["success"].cpu().numpy()
            ended = ", ".join(f"{label} {'success' if success[n] else 'time out'}"
                              for n, label in enumerate(("s0", "g·s0")) if dones[n]) or "a copy's s0"
            return {"mirror": mirror, "copy": copy, "onset": onset, "end": step, "ended": ended}
        error = meter(env.sim.robot_q(), body_q).bodies
        gaps = np.array([np.abs(copy_env.sim.body_poses()[0, :, :3].astype(np.float64) - body_q[0, :, :3]).max()
                         for copy_env, _ in copies])
        mirror, copy = max(mirror, error), np.maximum(copy, gaps)
        if onset["mirror"] is None and error > ONSET:
            onset["mirror"] = step
        if onset["copy"] is None and (gaps > ONSET).any():
            onset["copy"] = step
    return {"mirror": mirror, "copy": copy, "onset": onset, "end": env.max_episode_length, "ended": "none"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default="policies/box_lift/policy.pt")
    parser.add_argument("--episodes", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0, help="episode e starts from the orbit of seed + e")
    parser.add_argument("--delta", type=float, default=1e-7, help="rad added to each of a copy's joints")
    parser.add_argument("--copies", type=int, default=4, help="nudged copies of the rollout")
    parser.add_argument("--cone", choices=("pyramidal", "elliptic"), default=None,
                        help="MuJoCo's friction cone (default: the policy's config's)")
    args = parser.parse_args()
    quiet_warp()
    trained = load_policy(args.checkpoint)
    cfg = trained.train_config()
    if args.cone:
        cfg = dataclasses.replace(cfg, task_config=json_replace(cfg.task_config, ("env", "sim", "solver", "cone"),
                                                                args.cone))
    rollouts = []
    for _ in range(1 + args.copies):
        env, runner = build_for_policy(trained, 2, "cpu", args.seed, orbit=True, train_config=cfg)
        rollouts.append((env, runner.env.policy({name: alg.actor for name, alg in runner.algorithms.items()})))
    env = rollouts[0][0]
    print(f"{args.checkpoint} at stage {env.curriculum_stage}, cone {env.sim.config.solver.cone}, "
          f"{args.copies} copies nudged by {args.delta:g} rad")
    print("| episode | mirror error, max | copy error, max (smallest - largest of the copies) | "
          "first step mirror > 1e-5 m | any copy > 1e-5 m | first end |")
    print("|---|---|---|---|---|---|")
    meter = MirrorMeter(env.sim, env.symmetry)
    for e in range(args.episodes):
        result = episode(rollouts[0], rollouts[1:], meter, args.seed + e, args.delta)
        copy = result["copy"]
        print(f"| {args.seed + e} | {result['mirror']:.1e} m | {copy.min():.1e} - {copy.max():.1e} m | "
              f"{result['onset']['mirror']} | {result['onset']['copy']} | step {result['end']}: {result['ended']} |",
              flush=True)


def json_replace(data: dict, keys: tuple[str, ...], value) -> dict:
    """``data`` (nested dicts) with ``data[keys[0]][keys[1]]...`` set to ``value``, the rest shared."""
    head, *rest = keys
    return {**data, head: json_replace(data.get(head, {}), tuple(rest), value) if rest else value}


if __name__ == "__main__":
    main()
