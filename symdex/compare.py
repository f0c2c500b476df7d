"""Success curves of several runs by algorithm: ``python -m symdex.compare RUN_DIR... --out PNG``.

A RUN_DIR is a ``symdex.train`` run directory, or any folder holding some (found by their
``run.json``, which names the run's task, algorithm and seed). Each run's TensorBoard events give
evaluation success from each group element's starts (``eval/success_<element>``: C2's
``eval/success_original`` and ``eval/success_mirrored``, a larger group's ``eval/success_element_G``;
a run evaluates every ``runner.eval_interval`` updates) against ``perf/env_steps``. A curve shows
the mean over the elements (``--metric mean``) or one element's. Runs of one task and algorithm
(the seeds) are averaged at each evaluation, with a band of one standard deviation over them, one
panel per task, as the paper's Fig. 4; the CSV next to the PNG holds the curves' numbers, with each
element's mean, and ``<name>_table.csv`` one row per task and algorithm: each seed's last
evaluation (final success: mean and std over seeds) and the env-steps at which it first reached
``--threshold`` (default 0.8), per seed and on the mean curve. A run evaluates at the end (the
train CLI logs its closing evaluation at its last iteration), so a config that never evaluates
while learning still gives one point. Needs matplotlib (``pip install -e ".[plot]"``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .algorithms import ALGOS
from .cli import Parser
from .groups import CyclicGroup
from .preflight import UsageError, check_output_file
from .runs import read_scalars

MEAN = "mean"  # the metric that averages a run's rates over its group's elements
NUMBERED_ELEMENT = re.compile(r"eval/success_element_(\d+)")
METRIC = re.compile(r"mean|original|mirrored|element_\d+")  # what --metric may name, in any group


class CompareError(ValueError):
    """What the command line names holds no runs to compare, or a run that does not read."""


def find_runs(paths: list[str]) -> list[Path]:
    """The run directories at or under ``paths`` (those holding a run.json), in order, once each."""
    runs: list[Path] = []
    for path in map(Path, paths):
        found = [path] if (path / "run.json").is_file() else sorted(p.parent for p in path.rglob("run.json"))
        if not found:
            raise CompareError(f"{path} holds no symdex.train run (no run.json at or under it)")
        runs += [run for run in found if run not in runs]
    return runs


def element_names(scalars: dict[str, dict[int, float]]) -> tuple[str, ...]:
    """The group elements a run's evaluations report, by the names their rates are logged under.
    A run of a group larger than C2 logs ``eval/success_element_G`` for G = 0 .. |G| - 1; runs from
    before each element had its own tag logged "original" and "mirrored" (the latter pooled over
    every element but the identity) beside those. A C2 run logs "original" and "mirrored" (and, as
    such a run once did, element_0 and element_1, the same rates)."""
    numbered = [int(match.group(1)) for tag in scalars if (match := NUMBERED_ELEMENT.fullmatch(tag))]
    return CyclicGroup(max(numbered) + 1 if numbered and max(numbered) >= 2 else 2).element_names


Points = list[tuple[float, dict[str, float]]]  # a run's evaluations: (env-steps, rate per element)


def run_curve(run: Path) -> tuple[dict, tuple[str, ...], Points]:
    """A run's run.json, its group's element names and its evaluations as (env-steps, rate per
    element); NaN where an evaluation had no episode from an element."""
    try:
        info = json.loads((run / "run.json").read_bytes().decode("utf-8"))
        info = {"task": str(info["task"]), "algo": str(info["algo"])}
    except (OSError, ValueError, KeyError, TypeError) as error:  # ValueError: not JSON, or not UTF-8
        raise CompareError(f"{run / 'run.json'} does not name the run's task and algo ({error!r})") from None
    scalars = read_scalars(run / "tensorboard")
    names = element_names(scalars)
    steps = scalars.get("perf/env_steps", {})
    rates = {name: scalars.get(f"eval/success_{name}", {}) for name in names}
    evaluated = sorted({i for by_iteration in rates.values() for i in by_iteration})
    points = [(steps[i], {name: rates[name].get(i, np.nan) for name in names}) for i in evaluated if i in steps]
    return info, names, points


def metric_value(rates: dict, metric: str):
    """The curve's value from an evaluation's rates per element (arrays of them, one entry a run,
    or single rates): the mean over the elements, NaN unless each is measured, or one element's."""
    return np.mean(list(rates.values()), axis=0) if metric == MEAN else rates[metric]


@dataclass
class Curves:
    """The runs of one task and algorithm: their group's element names and each run's evaluations."""

    elements: tuple[str, ...]
    runs: list[Points] = field(default_factory=list)


def read_curves(runs: list[Path], metric: str) -> tuple[dict[tuple[str, str], Curves], list[str]]:
    """Each run's evaluations (``run_curve``), by (task, algorithm), in the registry's order, and the
    runs that have none yet. Raises ``CompareError`` for a run whose group has no element ``metric``."""
    curves: dict[tuple[str, str], Curves] = {}
    unevaluated = []
    for run in runs:
        info, names, points = run_curve(run)
        if metric != MEAN and metric not in names:
            raise CompareError(f"--metric {metric}: {run} reports the elements {', '.join(names)} (or {MEAN})")
        if points:
            curves.setdefault((info["task"], info["algo"]), Curves(names)).runs.append(points)
        else:
            unevaluated.append(str(run))
    return dict(sorted(curves.items(), key=lambda kv: (kv[0][0], _algo_order(kv[0][1])))), unevaluated


def aggregate(curves: dict[tuple[str, str], Curves], metric: str) -> list[dict]:
    """One row per (task, algorithm, env-steps): the metric's mean, std, min and max over the runs
    evaluated there, and the mean of each element's rate."""
    rows = []
    for (task, algo), group in curves.items():
        by_steps: dict[float, list[dict[str, float]]] = defaultdict(list)
        for points in group.runs:
            for env_steps, rates in points:
                by_steps[env_steps].append(rates)
        for env_steps, evaluations in sorted(by_steps.items()):
            rates = {name: np.asarray([e.get(name, np.nan) for e in evaluations]) for name in group.elements}
            value = metric_value(rates, metric)
            value = value[~np.isnan(value)]  # the mean needs every element's starts in an evaluation
            if value.size:
                rows.append({"task": task, "algo": algo, "env_steps": int(env_steps), "seeds": int(value.size),
                             "success_mean": float(value.mean()), "success_std": float(value.std()),
                             "success_min": float(value.min()), "success_max": float(value.max()),
                             **{f"{name}_mean": _finite_mean(rate) for name, rate in rates.items()}})
    return rows


def metric_label(metric: str) -> str:
    return "success (mean over the group elements' starts)" if metric == MEAN else f"success on {metric} starts"


def summarise(curves: dict[tuple[str, str], Curves], curve_rows: list[dict], metric: str,
              threshold: float) -> list[dict]:
    """One row per (task, algorithm): each seed's last evaluation (the final success, mean and std
    over seeds, and where the seeds' last evaluations lie), how many seeds reached ``threshold`` and
    the env-steps of their first evaluation at or above it (mean over those seeds, and each seed's,
    blank where one never did), and the env-steps at which the mean curve first reached it."""
    table = []
    for (task, algo), group in curves.items():
        finals, final_steps, reached = [], [], []
        for points in group.runs:
            measured = [(steps, float(metric_value(rates, metric))) for steps, rates in points]
            measured = [(steps, value) for steps, value in measured if not math.isnan(value)]
            if not measured:
                continue
            final_steps.append(measured[-1][0])
            finals.append(measured[-1][1])
            reached.append(next((steps for steps, value in measured if value >= threshold), None))
        if not finals:
            continue
        crossed = [steps for steps in reached if steps is not None]
        mean_curve = [row for row in curve_rows if row["task"] == task and row["algo"] == algo]
        table.append({
            "task": task, "algo": algo, "seeds": len(finals),
            "final_env_steps_min": int(min(final_steps)), "final_env_steps_max": int(max(final_steps)),
            "final_success_mean": float(np.mean(finals)), "final_success_std": float(np.std(finals)),
            "seeds_reaching_threshold": len(crossed),
            "env_steps_to_threshold_mean": float(np.mean(crossed)) if crossed else "",
            "env_steps_to_threshold_per_seed": ";".join("" if steps is None else str(int(steps)) for steps in reached),
            "mean_curve_env_steps_to_threshold": next(
                (row["env_steps"] for row in mean_curve if row["success_mean"] >= threshold), ""),
        })
    return table


def _algo_order(algo: str) -> tuple[int, str]:
    """The registry's order (the paper's method first); algorithms it no longer has after them."""
    names = list(ALGOS)
    return (names.index(algo), "") if algo in names else (len(names), algo)


def _finite_mean(values: np.ndarray) -> float | str:
    finite = values[~np.isnan(values)]
    return float(finite.mean()) if finite.size else ""


def plot(rows: list[dict], metric: str, threshold: float, out: Path) -> None:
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
        ax.axhline(threshold, color="grey", linestyle=":", linewidth=1)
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


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        # Rows of different groups have different elements' columns (original_mean, element_2_mean).
        writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(key for row in rows for key in row)))
        writer.writeheader()
        writer.writerows(rows)


def main(argv: list[str] | None = None) -> None:
    parser = Parser(prog="python -m symdex.compare", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", default="compare.png", help="the PNG to write (the CSVs go beside it)")
    parser.add_argument("--metric", default=MEAN, help="mean (over the group's elements; the default) or an "
                                                         "element's name: original or mirrored (C2), element_G")
    parser.add_argument("--threshold", type=float, default=0.8, help="the success the table's env-steps are to")
    args = parser.parse_args(argv)
    out = Path(args.out)
    table_path = out.with_name(f"{out.stem}_table.csv")
    try:
        if out.suffix != ".png":
            raise UsageError(f"--out names the PNG to write (the CSVs go beside it), got {args.out!r}")
        if not METRIC.fullmatch(args.metric):
            raise UsageError(f"--metric {args.metric!r}: expected mean, original, mirrored or element_G")
        if not 0.0 < args.threshold <= 1.0:
            raise UsageError(f"--threshold is a success rate in (0, 1], got {args.threshold}")
        for path in (out, out.with_suffix(".csv"), table_path):
            check_output_file(path, "--out")
        import matplotlib  # noqa: F401  (before the runs are read: it draws their curves at the end)
    except UsageError as error:
        parser.exit(2, f"error: {error}\n")
    except ImportError:
        parser.exit(2, "error: symdex.compare draws with matplotlib, which is not installed: "
                       'pip install -e ".[plot]"\n')
    try:
        curves, unevaluated = read_curves(find_runs(args.runs), args.metric)
    except CompareError as error:
        parser.exit(2, f"error: {error}\n")
    rows = aggregate(curves, args.metric)
    if not rows:
        parser.exit(2, "error: no evaluations in these runs (a run logs one at every runner.eval_interval "
                       "iterations and at its last)\n")
    if unevaluated:
        print(f"left out, not evaluated yet: {', '.join(unevaluated)}")
    table = summarise(curves, rows, args.metric, args.threshold)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_csv(out.with_suffix(".csv"), rows)
    write_csv(table_path, table)
    plot(rows, args.metric, args.threshold, out)
    print(f"{metric_label(args.metric)}: final (each seed's last evaluation), mean ± std over seeds; "
          f"env-steps to {args.threshold:g}")
    for row in table:
        ends = (f"{row['final_env_steps_min']:,}" if row["final_env_steps_min"] == row["final_env_steps_max"]
                else f"{row['final_env_steps_min']:,}-{row['final_env_steps_max']:,} (the seeds end apart)")
        to = (f"{row['env_steps_to_threshold_mean']:,.0f} (mean of {row['seeds_reaching_threshold']})"
              if row["seeds_reaching_threshold"] else "never")
        print(f"{row['task']:12s} {row['algo']:11s} {row['final_success_mean']:.3f} ± {row['final_success_std']:.3f} "
              f"over {row['seeds']} seeds at {ends} env-steps; {row['seeds_reaching_threshold']}/{row['seeds']} seeds "
              f"reached {args.threshold:g}, at {to}")
    print(f"wrote {out}, {out.with_suffix('.csv')} and {table_path}")


if __name__ == "__main__":
    main()
