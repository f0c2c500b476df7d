"""Draw a run's success curves from its TensorBoard event files, against env-steps and wall-clock.

    python tools/plot_results.py --out docs/box_lift_success.png EVENTS [EVENTS ...]

EVENTS are the run's event files in the order they were written (one per training call; a later
file's iterations replace an earlier one's). Wall-clock is the sum of the iterations' own times
(``perf/steps_per_s``), so it counts training only: not the builds or the time between calls.
Prints the iterations, env-steps and wall-clock at which evaluation success on both original and
mirrored starts first reached 0.5 and 0.8. Needs matplotlib (``pip install matplotlib``).
"""

from __future__ import annotations

import argparse

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

CURVES = (("eval/success_original", "evaluation, original starts", "-o"),
          ("eval/success_mirrored", "evaluation, mirrored starts", "--s"),
          ("episode/success", "training episodes (stochastic policy)", ":"),
          ("curriculum/stage", "curriculum stage / 10", "-"))
SCALE = {"curriculum/stage": 0.1}  # drawn on the success axis


def read_scalars(files: list[str]) -> dict[str, dict[int, float]]:
    scalars: dict[str, dict[int, float]] = {}
    for path in files:
        events = EventAccumulator(path, size_guidance={"scalars": 0})
        events.Reload()
        for tag in events.Tags()["scalars"]:
            scalars.setdefault(tag, {}).update({e.step: e.value for e in events.Scalars(tag)})
    return scalars


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("events", nargs="+")
    parser.add_argument("--out", required=True)
    parser.add_argument("--steps-per-iteration", type=int, default=64 * 4096, help="env-steps an iteration collects")
    parser.add_argument("--title", default="box-lift")
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scalars = read_scalars(args.events)
    rate = scalars["perf/steps_per_s"]
    iterations = np.array(sorted(rate))
    seconds = np.cumsum([args.steps_per_iteration / rate[i] for i in iterations])
    clock = dict(zip(iterations.tolist(), seconds.tolist()))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for tag, label, style in CURVES:
        points = sorted(scalars.get(tag, {}).items())
        x = np.array([i for i, _ in points])
        y = np.array([v for _, v in points]) * SCALE.get(tag, 1.0)
        axes[0].plot(x * args.steps_per_iteration / 1e6, y, style, label=label)
        axes[1].plot([clock[i] / 60 for i in x], y, style, label=label)
    axes[0].set_xlabel("env-steps (millions)")
    axes[1].set_xlabel("training wall-clock (minutes)")
    axes[0].set_ylabel("success")
    for ax in axes:
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="center right")
    fig.suptitle(args.title)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    both = {i: min(scalars["eval/success_original"][i], scalars["eval/success_mirrored"].get(i, 0.0))
            for i in scalars.get("eval/success_original", {})}
    for level in (0.5, 0.8):
        reached = sorted(i for i, v in both.items() if v >= level)
        if reached:
            i = reached[0]
            print(f"evaluation success >= {level} on both starts first at iteration {i}: "
                  f"{i * args.steps_per_iteration / 1e6:.1f} M env-steps, {clock[i] / 60:.1f} min")
        else:
            print(f"evaluation success >= {level} on both starts: not reached")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
