"""Time the equivariant actor against a plain MLP of the same widths.

Train step = forward + MSE backward + Adam step on one batch; inference = eval-mode forward under
``torch.inference_mode`` (the equivariant layers then use their cached dense weights). Observation
dim 91 and action dim 22 with SYMDEX-like C2 (mirror) and C4 (four agents, quarter turn) reps.

    python tools/bench_networks.py --batch 32768 --device cpu --reps 20
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

import torch
from rsl_rl.modules import MLP  # the plain network symdex-mlp trains
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo is used in place, not installed

from symdex.groups import (  # noqa: E402
    C2,
    C4,
    Representation,
    SignedPerm,
    block_permutation,
    direct_sum,
    mirror_xz,
    quarter_turn_z,
    rotation_rep,
    trivial,
)
from symdex.learning.equivariant import EquivariantGaussianActor  # noqa: E402

HIDDEN = [256, 256, 256]
JOINT_SIGNS = [-1, 1, 1, -1, 1, -1, -1, -1, -1] + [1] * 13


def c2_reps() -> tuple[Representation, Representation]:
    joint = Representation(C2, SignedPerm(tuple(range(22)), tuple(float(s) for s in JOINT_SIGNS)), "joint")
    m = mirror_xz()
    obs = direct_sum([joint, joint, joint, m, rotation_rep(m), m, m, m, trivial(C2, 4)])
    return obs, joint


def c4_reps() -> tuple[Representation, Representation]:
    agents = [1, 2, 3, 0]
    q = quarter_turn_z()
    planar = Representation(C4, SignedPerm((1, 0), (-1.0, 1.0)), "R2_quarter_turn")
    obs = direct_sum([block_permutation(C4, agents, trivial(C4, 19)), q, rotation_rep(q), trivial(C4, 3)])
    action = direct_sum([block_permutation(C4, agents, trivial(C4, 5)), planar])
    return obs, action


def timed_ms(fn: Callable[[], None], device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return 1e3 * (time.perf_counter() - start)


def step_fns(model: nn.Module, x: torch.Tensor, target: torch.Tensor) -> tuple[Callable[[], None], Callable[[], None]]:
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def train_step() -> None:
        loss = (model(x) - target).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def infer() -> None:
        with torch.inference_mode():
            model(x)

    return train_step, infer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32768)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)

    models: list[tuple[str, str, nn.Module, torch.Tensor, torch.Tensor]] = []
    for name, (obs_rep, action_rep) in (("C2", c2_reps()), ("C4", c4_reps())):
        x = torch.randn(args.batch, obs_rep.dim, device=device)
        target = torch.randn(args.batch, action_rep.dim, device=device)
        if not models:
            models.append(("plain MLP", "-", MLP(obs_rep.dim, action_rep.dim, HIDDEN, "elu").to(device), x, target))
        actor = EquivariantGaussianActor(obs_rep, action_rep, HIDDEN).to(device)
        models.append(("equivariant actor", name, actor, x, target))

    fns = [step_fns(model, x, target) for _, _, model, x, target in models]
    times: list[list[list[float]]] = [[[], []] for _ in models]
    # Round-robin over the models so that load from other processes hits all of them alike.
    for phase in (0, 1):
        for _, _, model, _, _ in models:
            model.train(phase == 0)
        for i in range(args.warmup + args.reps):
            for k, pair in enumerate(fns):
                ms = timed_ms(pair[phase], device)
                if i >= args.warmup:
                    times[k][phase].append(ms)
    rows = [(m[0], m[1], statistics.median(t[0]), statistics.median(t[1])) for m, t in zip(models, times)]

    base_train, base_infer = rows[0][2], rows[0][3]
    print(f"batch {args.batch}, device {device}, threads {torch.get_num_threads()}, obs 91, actions 22, "
          f"hidden {HIDDEN}, median of {args.reps} reps")
    print("| model | group | train step ms | x plain | inference ms | x plain |")
    print("|---|---|---|---|---|---|")
    for model, group, train, infer in rows:
        train_ratio, infer_ratio = train / base_train, infer / base_infer
        print(f"| {model} | {group} | {train:.1f} | {train_ratio:.2f} | {infer:.1f} | {infer_ratio:.2f} |")


if __name__ == "__main__":
    main()
