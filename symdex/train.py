"""Main entry point: ``python -m symdex.train``.

Until the box-lift task and the multi-critic runner are wired in, this builds the bimanual scene,
checks its mirror symmetry and steps it with zero actions, reporting the step rate. It says so.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m symdex.train", description=__doc__)
    parser.add_argument("--scene", default="tabletop")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--steps", type=int, default=100, help="policy steps to run")
    args = parser.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    from .groups import C2, mirror_xz
    from .sim.simulation import SimConfig, Simulation, describe
    from .sim.symmetry import derive_symmetry

    print("symdex: no task is wired in yet; building the scene and stepping it with zero actions.")
    sim = Simulation(SimConfig(scene=args.scene, num_worlds=args.num_envs, device=args.device))
    print(describe(sim))
    symmetry = derive_symmetry(sim, C2, mirror_xz())
    print(f"mirror symmetry derived from the model: joint signs {symmetry.joints(1).sign[:22]}")
    zeros = np.zeros((sim.num_worlds, sim.robot_dofs), dtype=np.float32)
    sim.step(zeros)
    start = time.perf_counter()
    for _ in range(args.steps):
        sim.step(zeros)
    wp.synchronize_device(sim.device)
    elapsed = time.perf_counter() - start
    drift = np.abs(sim.robot_q() - np.clip(sim.default_q, *sim.joint_limits())).max()
    print(f"{args.steps} policy steps in {elapsed:.2f} s: {args.steps * sim.num_worlds / elapsed:.0f} env-steps/s; "
          f"max joint drift from the default pose {drift:.2e} rad")


if __name__ == "__main__":
    main()
