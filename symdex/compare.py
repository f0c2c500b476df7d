"""Success curves of several runs by algorithm: ``python -m symdex.compare RUN_DIR... --out PNG``.

A RUN_DIR is a ``symdex.train`` run directory, or any folder holding some (found by their
``run.json``, which names the run's task, algorithm and seed). Each run's TensorBoard events give
evaluation success from each group element's starts (``eval/success_<element>``: C2's
``eval/success_original`` and ``eval/success_mirrored``, a larger group's ``eval/success_element_G``;
a run evaluates every ``runner.eval_interval`` updates) against ``perf/env_steps``. A curve shows
the mean over the elements (``--metric mean``) or one element's. Runs of one task and algorithm
(the seeds) are averaged at each evaluation, with a band of one standard deviation over them, one
panel per task, as the paper's Fig. 4; the CSV next to the PNG holds the numbers, with each
element's mean. Needs matplotlib (``pip install -e ".[plot]"``).
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from .algorithms import ALGOS
from .groups import CyclicGroup

MEAN = "mean"  # the metric that averages a run's rates over its group's elements
NUMBERED_ELEMENT = re.compile(r"eval/success_element_(\d+)")


def find_runs(paths: list[str]) -> list[Path]:
    """The run directories at or under ``paths`` (those holding a run.json), in order, once each."""
    runs: list[Path] = []
    for path in map(Path, paths):
        found = [path] if (path / "run.json").is_file() else sorted(p.parent for p in path.rglob("run.json"))
        if not found:
            raise SystemExit(f"error: {path} holds no symdex.train run (no run.json at or under it)")
        runs += [run for run in found if run not in runs]
    return runs


def read_scalars(folder: Path) -> dict[str, dict[int, float]]:
    """Every scalar of the event files in ``folder`` by tag and iteration; a later file (a resumed
    call) replaces an earlier one's iterations."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars: dict[str, dict[int, float]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*"), key=lambda p: p.stat().st_mtime):
        events = EventAccumulator(str(path), size_guidance={"scalars": 0})
        events.Reload()
        for tag in events.Tags()["scalars"]:
            scalars.setdefault(tag, {}).update({e.step: e.value for e in events.Scalars(tag)})
    return scalars


def element_names(scalars: dict[str, dict[int, float]]) -> tuple[str, ...]:
    """The group elements a run's evaluations report, by the names their rates are logged under.
    A run of a group larger than C2 logs ``eval/success_element_G`` for G = 0 .. |G| - 1; runs from
    before each element had its own tag logged "original" and "mirrored" (the latter pooled over
    every element but the identity) beside those. A C2 run logs "original" and "mirrored" (and, as
    such a run once did, element_0 and element_1, the same rates)."""
    numbered = [int(match.group(1)) for tag in scalars if (match := NUMBERED_ELEMENT.fullmatch(tag))]
    return CyclicGroup(max(numbered) + 1 if numbered and max(numbered) >= 2 else 2).element_names


def run_curve(run: Path) -> tuple[dict, tuple[str, ...], list[tuple[float, dict[str, float]]]]:
    """A run's run.json, its group's element names and its evaluations as (env-steps, rate per
    element); NaN where an evaluation had no episode from an element."""
    try:
        info = json.loads((run / "run.json").read_text())
        info = {"task": str(info["task"]), "algo": str(info["algo"])}
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise SystemExit(f"error: {run / 'run.json'} does not name the run's task and algo ({error!r})") from None
    scalars = read_scalars(run / "tensorboard")
    names = element_names(scalars)
    steps = scalars.get("perf/env_steps", {})
    rates = {name: scalars.get(f"eval/success_{name}", {}) for name in names}
    evaluated = sorted({i for by_iteration in rates.values() for i in by_iteration})
    points = [(steps[i], {name: rates[name].get(i, np.nan) for name in names}) for i in evaluated if i in steps]
    return info, names, points


def aggregate(runs: list[Path], metric: str) -> list[dict]:
    """One row per (task, algorithm, env-steps): the metric's mean, std, min and max over the runs
    evaluated there, and the mean of each element's rate."""
    curves: dict[tuple[str, str], dict[float, list[dict[str, float]]]] = defaultdict(lambda: defaultdict(list))
    elements: dict[tuple[str, str], tuple[str, ...]] = {}
    for run in runs:
        info, names, points = run_curve(run)
        if metric != MEAN and metric not in names:
            raise SystemExit(f"error: --metric {metric}: {run} reports the elements {', '.join(names)} (or {MEAN})")
        key = info["task"], info["algo"]
        elements.setdefault(key, names)
        for env_steps, rates in points:
            curves[key][env_steps].append(rates)
    rows = []
    for (task, algo), by_steps in sorted(curves.items(), key=lambda kv: (kv[0][0], _algo_order(kv[0][1]))):
        names = elements[task, algo]
        for env_steps, evaluations in sorted(by_steps.items()):
            rates = {name: np.asarray([e.get(name, np.nan) for e in evaluations]) for name in names}
            value = np.mean(list(rates.values()), axis=0) if metric == MEAN else rates[metric]
            value = value[~np.isnan(value)]  # the mean needs every element's starts in an evaluation
            if value.size:
                rows.append({"task": task, "algo": algo, "env_steps": int(env_steps), "seeds": int(value.size),
                             "success_mean": float(value.mean()), "success_std": float(value.std()),
                             "success_min": float(value.min()), "success_max": float(value.max()),
                             **{f"{name}_mean": _finite_mean(rate) for name, rate in rates.items()}})
    return rows


def metric_label(metric: str) -> str:
    return "success (mean over the group elements' starts)" if metric == MEAN else f"success on {metric} starts"


def _algo_order(algo: str) -> tuple[int, str]:
    """The registry's order (the paper's method first); algorithms it no longer has after them."""
    names = list(ALGOS)
    return (names.index(algo), "") if algo in names else (len(names), algo)


def _finite_mean(values: np.ndarray) -> float | str:
    finite = values[~np.isnan(values)]
    return float(finite.mean()) if finite.size else ""


def plot(rows: list[dict], metric: str, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    tasks = sorted({row["task"] for row in rows})
    algos = sorted({row["algo"] for row in rows}, key=_algo_order)
    colours = dict(zip(algos, plt.get_cmap("tab10").colors))
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False, sharey=True)
    for ax, task in zip(axes[0], tasks):
        for algo in algos:
            curve = [row for row in rows if row["task"] == task and row["algo"] == algo]
            if not curve:
                continue
            x = np.array([row["env_steps"] for row in curve])
            mean = np.array([row["success_mean"] for row in curve])
            std = np.array([row["success_std"] for row in curve])
            seeds = max(row["seeds"] for row in curve)
            ax.plot(x, mean, "-o", markersize=3, color=colours[algo],
                    label=f"{algo} ({seeds} seed{'s' if seeds > 1 else ''})")
            ax.fill_between(x, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), color=colours[algo], alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("env-steps")
        ax.xaxis.set_major_formatter(EngFormatter())  # 2 k on a CPU smoke run, 500 M on the paper's scale
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel(f"{metric_label(metric)}\nmean ± std over seeds")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m symdex.compare", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", default="compare.png", help="the PNG to write (the CSV goes beside it)")
    parser.add_argument("--metric", default=MEAN, help="mean (over the group's elements; the default) or an "
                                                         "element's name: original or mirrored (C2), element_G")
    args = parser.parse_args(argv)
    if not args.out.endswith(".png"):
        parser.error(f"--out names the PNG to write (the CSV goes beside it), got {args.out!r}")
    rows = aggregate(find_runs(args.runs), args.metric)
    if not rows:
        parser.exit(2, "error: no evaluations in these runs (they evaluate every runner.eval_interval iterations)\n")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(key for row in rows for key in row)))
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, args.metric, out)
    for task, algo in dict.fromkeys((row["task"], row["algo"]) for row in rows):
        last = [row for row in rows if row["task"] == task and row["algo"] == algo][-1]
        print(f"{task:12s} {algo:11s} {metric_label(args.metric)} {last['success_mean']:.3f} ± "
              f"{last['success_std']:.3f} over {last['seeds']} seeds at {last['env_steps']:,} env-steps")
    print(f"wrote {out} and {out.with_suffix('.csv')}")


if __name__ == "__main__":
    main()
