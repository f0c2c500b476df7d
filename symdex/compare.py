"""Success curves of several runs by algorithm: ``python -m symdex.compare RUN_DIR... --out PNG``.

A RUN_DIR is a ``symdex.train`` run directory, or any folder holding some (found by their
``run.json``, which names the run's task, algorithm and seed). Each run's TensorBoard events give
evaluation success on original and mirrored starts (``eval/success_original``,
``eval/success_mirrored``; a run evaluates every ``runner.eval_interval`` iterations) against
``perf/env_steps``. Runs of one task and algorithm (the seeds) are averaged at each evaluation, with
a band of one standard deviation over them, one panel per task, as the paper's Fig. 4; the CSV next
to the PNG holds the curves' numbers, and ``<name>_table.csv`` one row per task and algorithm: each
seed's last evaluation (final success: mean and std over seeds) and the env-steps at which it first
reached ``--threshold`` (default 0.8), per seed and on the mean curve. A run evaluates at the end
(the train CLI logs its closing evaluation at its last iteration), so a config that never evaluates
while learning still gives one point. Needs matplotlib (``pip install -e ".[plot]"``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from .algorithms import ALGOS
from .cli import Parser
from .preflight import UsageError, check_output_file

METRICS = {  # what a curve shows, from a run's two evaluation rates
    "mean": "success (mean of original and mirrored starts)",
    "original": "success on original starts",
    "mirrored": "success on mirrored starts",
}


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


def read_scalars(folder: Path) -> dict[str, dict[int, float]]:
    """Every scalar of the event files in ``folder`` by tag and iteration; a later file (a resumed
    call) replaces an earlier one's iterations."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars: dict[str, dict[int, float]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*"), key=event_file_time):
        events = EventAccumulator(str(path), size_guidance={"scalars": 0})
        events.Reload()
        for tag in events.Tags()["scalars"]:
            scalars.setdefault(tag, {}).update({e.step: e.value for e in events.Scalars(tag)})
    return scalars


def event_file_time(path: Path) -> tuple[float, str]:
    """When an event file was created: the time its name carries (``events.out.tfevents.<unix
    time>.<host>...``), which copying between machines keeps, where a file's mtime may not."""
    stamp = path.name.removeprefix("events.out.tfevents.").split(".", 1)[0]
    return (float(stamp) if stamp.isdigit() else path.stat().st_mtime), path.name


def run_curve(run: Path) -> tuple[dict, list[tuple[float, float, float]]]:
    """A run's run.json and its evaluations as (env-steps, original, mirrored); NaN where an
    evaluation had no episode of that kind."""
    try:
        info = json.loads((run / "run.json").read_bytes().decode("utf-8"))
        info = {"task": str(info["task"]), "algo": str(info["algo"])}
    except (OSError, ValueError, KeyError, TypeError) as error:  # ValueError: not JSON, or not UTF-8
        raise CompareError(f"{run / 'run.json'} does not name the run's task and algo ({error!r})") from None
    scalars = read_scalars(run / "tensorboard")
    steps, original, mirrored = (scalars.get(tag, {}) for tag in
                                 ("perf/env_steps", "eval/success_original", "eval/success_mirrored"))
    points = [(steps[i], original.get(i, np.nan), mirrored.get(i, np.nan))
              for i in sorted(set(original) | set(mirrored)) if i in steps]
    return info, points


def metric_value(original, mirrored, metric: str):
    """The curve's value from an evaluation's two rates ("mean" is NaN unless both are measured)."""
    return {"mean": (original + mirrored) / 2, "original": original, "mirrored": mirrored}[metric]


def read_curves(runs: list[Path]) -> dict[tuple[str, str], list[list[tuple[float, float, float]]]]:
    """Each run's evaluations (``run_curve``), by (task, algorithm), in the registry's order."""
    curves: dict[tuple[str, str], list] = defaultdict(list)
    unevaluated = []
    for run in runs:
        info, points = run_curve(run)
        if points:
            curves[info["task"], info["algo"]].append(points)
        else:
            unevaluated.append(str(run))
    if unevaluated:
        print(f"left out, not evaluated yet: {', '.join(unevaluated)}")
    return dict(sorted(curves.items(), key=lambda kv: (kv[0][0], _algo_order(kv[0][1]))))


def aggregate(curves: dict[tuple[str, str], list], metric: str) -> list[dict]:
    """One row per (task, algorithm, env-steps): the metric's mean, std, min and max over the runs
    evaluated there, and the means of the two rates."""
    rows = []
    for (task, algo), runs in curves.items():
        by_steps: dict[float, list[tuple[float, float]]] = defaultdict(list)
        for points in runs:
            for env_steps, original, mirrored in points:
                by_steps[env_steps].append((original, mirrored))
        for env_steps, rates in sorted(by_steps.items()):
            original, mirrored = np.asarray(rates).T
            value = metric_value(original, mirrored, metric)
            value = value[~np.isnan(value)]  # "mean" needs both kinds of start in an evaluation
            if value.size:
                rows.append({"task": task, "algo": algo, "env_steps": int(env_steps), "seeds": int(value.size),
                             "success_mean": float(value.mean()), "success_std": float(value.std()),
                             "success_min": float(value.min()), "success_max": float(value.max()),
                             "original_mean": _finite_mean(original), "mirrored_mean": _finite_mean(mirrored)})
    return rows


def summarise(curves: dict[tuple[str, str], list], curve_rows: list[dict], metric: str,
              threshold: float) -> list[dict]:
    """One row per (task, algorithm): each seed's last evaluation (the final success, mean and std
    over seeds, and where the seeds' last evaluations lie), how many seeds reached ``threshold`` and
    the env-steps of their first evaluation at or above it (mean over those seeds, and each seed's,
    blank where one never did), and the env-steps at which the mean curve first reached it."""
    table = []
    for (task, algo), runs in curves.items():
        finals, final_steps, reached = [], [], []
        for points in runs:
            measured = [(steps, metric_value(o, m, metric)) for steps, o, m in points]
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
    axes[0][0].set_ylabel(f"{METRICS[metric]}\nmean ± std over seeds")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def main(argv: list[str] | None = None) -> None:
    parser = Parser(prog="python -m symdex.compare", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", default="compare.png", help="the PNG to write (the CSVs go beside it)")
    parser.add_argument("--metric", choices=METRICS, default="mean")
    parser.add_argument("--threshold", type=float, default=0.8, help="the success the table's env-steps are to")
    args = parser.parse_args(argv)
    out = Path(args.out)
    table_path = out.with_name(f"{out.stem}_table.csv")
    try:
        if out.suffix != ".png":
            raise UsageError(f"--out names the PNG to write (the CSVs go beside it), got {args.out!r}")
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
        curves = read_curves(find_runs(args.runs))
    except CompareError as error:
        parser.exit(2, f"error: {error}\n")
    rows = aggregate(curves, args.metric)
    if not rows:
        parser.exit(2, "error: no evaluations in these runs (a run logs one at every runner.eval_interval "
                       "iterations and at its last)\n")
    table = summarise(curves, rows, args.metric, args.threshold)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_csv(out.with_suffix(".csv"), rows)
    write_csv(table_path, table)
    plot(rows, args.metric, args.threshold, out)
    print(f"{METRICS[args.metric]}: final (each seed's last evaluation), mean ± std over seeds; "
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
