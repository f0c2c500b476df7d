"""Train a grid of runs (tasks x algorithms x seeds), then draw their comparison.

    python tools/run_grid.py --out runs/grid --tasks box_lift table_clean --algos symdex e-ppo \\
        --seeds 0 1 [--parallel 2] [-- TRAIN ARGS]

Each run is ``python -m symdex.train --task T --algo A --seed S --log-dir OUT/T/A/seed_S --resume
auto`` followed by TRAIN ARGS (e.g. ``--config box_lift --max-iterations 200``; they run in this
checkout's root, so paths in them are relative to it), its output in the run directory's
``train.log``: a grid stopped part-way continues where it was when started again.
At most ``--parallel`` runs go at once (several share one GPU; on a CPU, mind the cores each run's
``torch_threads`` takes). SIGTERM (a lease's end) is passed on to the runs, which save a checkpoint
and stop, and starts no more. Last, ``python -m symdex.compare OUT`` writes OUT/compare.png and .csv.
"""

from __future__ import annotations

import argparse
import itertools
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from symdex.algorithms import ALGOS  # noqa: E402  (light: no torch)


def main() -> None:
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=lambda path: Path(path).resolve(), help="the grid's folder")
    parser.add_argument("--tasks", nargs="+", default=["box_lift"])
    parser.add_argument("--algos", nargs="+", default=["symdex", "symdex-aug", "e-ppo"], choices=list(ALGOS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--parallel", type=int, default=1, help="runs at once")
    args = parser.parse_args(argv[:split])
    if args.parallel < 1:
        parser.error(f"--parallel must be at least 1, got {args.parallel}")
    from symdex.tasks import TASKS

    unknown = [task for task in args.tasks if task not in TASKS]
    if unknown:
        parser.error(f"unknown tasks {unknown}; available tasks: {sorted(TASKS)}")
    train_args = argv[split + 1:]

    queue = [(task, algo, seed, args.out / task / algo / f"seed_{seed}")
             for task, algo, seed in itertools.product(args.tasks, args.algos, args.seeds)]
    running: list[tuple[str, subprocess.Popen]] = []
    failed = []
    start = time.perf_counter()

    def stop(signum, frame) -> None:
        queue.clear()
        for _, process in running:
            process.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGTERM, stop)
    while queue or running:
        while queue and len(running) < args.parallel:
            task, algo, seed, run_dir = queue.pop(0)
            run_dir.mkdir(parents=True, exist_ok=True)
            command = [sys.executable, "-m", "symdex.train", "--task", task, "--algo", algo, "--seed", str(seed),
                       "--log-dir", str(run_dir), "--resume", "auto", *train_args]
            log = open(run_dir / "train.log", "a")
            running.append((str(run_dir), subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)))
            log.close()  # the child holds its own handle
            print(f"started {task} {algo} seed {seed} -> {run_dir}", flush=True)
        time.sleep(1.0)
        for entry in [entry for entry in running if entry[1].poll() is not None]:
            running.remove(entry)
            name, process = entry
            if process.returncode:
                failed.append(name)
            print(f"{'FAILED' if process.returncode else 'finished'} {name} "
                  f"({time.perf_counter() - start:.0f} s since the grid started)", flush=True)
    compared = subprocess.run([sys.executable, "-m", "symdex.compare", str(args.out),
                               "--out", str(args.out / "compare.png")], cwd=ROOT)
    if failed:
        sys.exit(f"{len(failed)} runs failed (see their train.log): {failed}")
    sys.exit(compared.returncode)


if __name__ == "__main__":
    main()
