"""Throughput benchmark with a cost breakdown: ``python -m symdex.bench``.

For each world count it measures, in env-steps per second (policy steps x worlds):
(a) raw Newton physics on the task's scene (the decimation substeps only),
(b) the full env step (physics + observation/reward/reset/randomisation kernels),
(c) policy inference of every subtask's actor,
the rollout (env steps with sampling, values and storage: what (e) spends collecting),
(d) the PPO update (all subtasks, one rollout's worth of data),
(e) end-to-end training iterations (rollout + update),
plus peak device memory. Prints a table and writes JSON. Runs on CPU with small counts too.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path


def _sync(device) -> None:
    import torch
    import warp as wp

    wp.synchronize_device(device)
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def _timed_once(fn, device) -> float:
    """Seconds for one call (for calls that consume their input, e.g. a rollout fills the storage)."""
    _sync(device)
    start = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - start


def _timed(fn, repeats: int, device) -> float:
    """Seconds per call, after one warm-up call (which also records CUDA graphs)."""
    fn()

    def calls() -> None:
        for _ in range(repeats):
            fn()

    return _timed_once(calls, device) / repeats


def measure(task: str, num_envs: int, device: str, repeats: int, horizon: int, iterations: int) -> dict:
    import torch
    import warp as wp

    from .learning.ppo import equivariant_actor_critic
    from .learning.runner import MultiTaskPPORunner, RunnerConfig
    from .tasks import task_classes

    env_class, config_class = task_classes(task)
    cfg = config_class()
    cfg.env.num_envs, cfg.env.device = num_envs, device
    start = time.perf_counter()
    env = env_class(cfg)
    build_s = time.perf_counter() - start
    sim, dev = env.sim, env.wp_device
    row: dict = {"task": task, "num_envs": num_envs, "device": str(dev), "build_s": build_s}

    if dev.is_cuda:
        with wp.ScopedCapture(device=dev) as capture:
            sim.simulate()
        physics = lambda: wp.capture_launch(capture.graph)  # noqa: E731
    else:
        physics = sim.simulate
    row["physics_step_ms"] = 1e3 * _timed(physics, repeats, dev)
    row["a_physics_env_steps_per_s"] = num_envs / (row["physics_step_ms"] / 1e3)

    generator = torch.Generator(device=env.device).manual_seed(0)
    actions = torch.rand(num_envs, env.num_actions, device=env.device, generator=generator) * 2 - 1
    env.reset()
    row["env_step_ms"] = 1e3 * _timed(lambda: env.step(actions), repeats, dev)
    row["env_step_cuda_graph"] = env._graph is not None
    row["b_env_env_steps_per_s"] = num_envs / (row["env_step_ms"] / 1e3)
    row["b_over_a"] = row["b_env_env_steps_per_s"] / row["a_physics_env_steps_per_s"]

    runner_cfg = RunnerConfig(num_steps_per_env=horizon, eval_interval=0, save_interval=0)
    runner = MultiTaskPPORunner(env, equivariant_actor_critic(obs_normalization=True), runner_cfg)
    obs = env.get_observations()

    def infer() -> None:
        with torch.inference_mode():
            for name, alg in runner.algorithms.items():
                alg.act_inference(obs[name])

    row["inference_ms"] = 1e3 * _timed(infer, repeats, dev)
    row["c_inference_env_steps_per_s"] = num_envs / (row["inference_ms"] / 1e3)

    def update() -> None:
        for alg in runner.algorithms.values():
            alg.update()

    runner._rollout()
    update()  # warm-up: records the update's CUDA graphs
    row["rollout_s"] = _timed_once(runner._rollout, dev)  # fills every subtask's storage again
    row["rollout_env_steps_per_s"] = horizon * num_envs / row["rollout_s"]
    row["update_s"] = _timed_once(update, dev)
    row["d_update_env_steps_per_s"] = horizon * num_envs / row["update_s"]

    runner.learn(1)
    _sync(dev)
    start = time.perf_counter()
    runner.learn(iterations)
    _sync(dev)
    row["iteration_s"] = (time.perf_counter() - start) / iterations
    row["e_train_env_steps_per_s"] = horizon * num_envs / row["iteration_s"]
    if dev.is_cuda:
        row["peak_torch_mem_gib"] = torch.cuda.max_memory_allocated(dev.ordinal) / 2**30
        row["peak_warp_mempool_gib"] = wp.get_mempool_used_mem_high(dev) / 2**30
    return row


COLUMNS = (("num_envs", "worlds", "{:d}"), ("a_physics_env_steps_per_s", "(a) physics", "{:,.0f}"),
           ("b_env_env_steps_per_s", "(b) env step", "{:,.0f}"), ("b_over_a", "b/a", "{:.2f}"),
           ("c_inference_env_steps_per_s", "(c) inference", "{:,.0f}"),
           ("rollout_env_steps_per_s", "rollout", "{:,.0f}"),
           ("d_update_env_steps_per_s", "(d) PPO update", "{:,.0f}"),
           ("e_train_env_steps_per_s", "(e) training", "{:,.0f}"),
           ("peak_torch_mem_gib", "torch GiB", "{:.2f}"), ("peak_warp_mempool_gib", "warp GiB", "{:.2f}"))


def table(rows: list[dict]) -> str:
    header = "| " + " | ".join(title for _, title, _ in COLUMNS) + " |"
    lines = [header, "|" + "---|" * len(COLUMNS)]
    for row in rows:
        cells = [fmt.format(row[key]) if key in row else "-" for key, _, fmt in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m symdex.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="box_lift")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096, 8192])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per measurement")
    parser.add_argument("--horizon", type=int, default=64, help="rollout length of the PPO measurements")
    parser.add_argument("--iterations", type=int, default=3, help="timed training iterations")
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    rows = []
    for n in args.num_envs:
        row = measure(args.task, n, args.device, args.repeats, args.horizon, args.iterations)
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    meta = {"date": time.strftime("%Y-%m-%d"), "commit": _commit(), "host": platform.node(),
            "device_name": _device_name(args.device)}
    print(f"\n{meta['device_name']}, {meta['date']}, commit {meta['commit']}\n{table(rows)}")
    if args.json:
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))


def _device_name(device: str) -> str:
    import torch

    if device.startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


if __name__ == "__main__":
    main()
