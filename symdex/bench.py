"""Throughput benchmark with a cost breakdown: ``python -m symdex.bench``.

Two states of the env, each measured in env-steps per second (policy steps x worlds):

* **random** (default): uniform random actions from the task's start, hands mostly in the air;
* **policy** (``--policy [FILE]``, default the shipped box-lift policy): the policy acts for
  ``--warm-steps`` steps first, so the hands hold the object, as during most of training.

Each row gives (a) the physics phase of the env step (the decimation substeps), (b) the whole
env step as training calls it (physics, the task's kernels, resets and randomisation, the copies
out to torch and the runner's checks), their ratio, (c) policy inference of every subtask's
actor, the rollout (env steps with sampling, values and storage: what (e) spends collecting),
(d) the PPO update (all subtasks, one rollout's worth of data), (e) end-to-end training
iterations (rollout + update), peak device memory, the contacts (also by the pair of scene parts
they join: which shapes the solver pays for) and constraint rows per world, the share of worlds
that hit a solver limit or capacity, and each phase of the step on its own (a graph each on CUDA).

``--variant NAME:KEY=VALUE,KEY=VALUE`` adds a row with those settings on top of the policy's
config (keys as ``symdex.train --set``), built and measured in the same process after the
policy's own, so rows of one call compare on one card. ``--evaluate`` adds each row's success
from original and mirrored starts (one episode in every world); ``--profile`` each row's GPU time
per kernel of an eager env step on CUDA (Warp's CUDA activity timing), grouped by where the kernel
lives, and the device time of one PPO update as training runs it (its CUDA graphs replayed; torch's
profiler; on the CPU its operators' own time), grouped by kind of kernel, beside the update's wall
time: what the device is busy with, and for how much of it.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from .cli import Parser, non_negative_int, positive_int, quiet_warp

DEFAULT_POLICY = "policies/box_lift/policy.pt"
WARM_STEPS = 40  # policy steps before timing: the hands hold the object by then
RANDOM_TASK, RANDOM_HORIZON = "box_lift", 64  # the random-action rows' task and rollout length (the paper's)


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


def _training_columns(row: dict, runner, num_envs: int, horizon: int, iterations: int, dev,
                      profile: bool = False) -> None:
    """(d) update, rollout and (e) end-to-end training iterations of ``runner``, into ``row``."""
    import torch

    def update() -> None:
        for alg in runner.algorithms.values():
            alg.update()

    runner._rollout()
    update()  # warm-up: records the update's CUDA graphs
    row["rollout_s"] = _timed_once(runner._rollout, dev)  # fills every subtask's storage again
    row["rollout_env_steps_per_s"] = horizon * num_envs / row["rollout_s"]
    # What a rollout step spends beyond the env step: the learners' sampling, storing and checks,
    # host work the GPU waits for where it is not recorded in a graph (BENCHMARKS.md, call 27).
    row["rollout_beyond_env_step_ms"] = 1e3 * row["rollout_s"] / horizon - row["env_step_ms"]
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
        import warp as wp

        row["peak_torch_mem_gib"] = torch.cuda.max_memory_allocated(dev.ordinal) / 2**30
        row["peak_warp_mempool_gib"] = wp.get_mempool_used_mem_high(dev) / 2**30
    if profile:
        runner._rollout()
        row["update_profile"] = update_profile(runner, dev)


def _step_columns(row: dict, env, runner, act, obs, repeats: int, dev, profile: bool):
    """(a) physics, (b) env step and (c) inference columns while ``act`` (observations -> subtask
    actions) drives the env; returns the observations the last step left.

    Steps alternate between the whole step as the runner calls it (b) and the step phase by phase,
    each phase replayed from its own graph ((a) is the physics phase), so that both see the same
    mix of states: timed in two successive loops they did not (the hands close and the solver's
    iterations grow as an episode goes on). Physics alone replayed with the controls held still
    converges in fewer iterations (18.3 against 27.4 ms a step on the H200 with the shipped box-lift
    policy acting) and is no measure of either."""
    import torch

    from .learning.runner import scatter_subtask_actions

    contacts = ContactStats(env.sim)
    with torch.inference_mode():
        phases = phase_launches(env)
        totals = dict.fromkeys((name for name, _ in phases), 0.0)
        obs, *_ = runner._env_step(act(obs))  # warm-up: records the whole step's graph
        step_s = host_s = 0.0
        for _ in range(repeats):
            env._actions_t.copy_(scatter_subtask_actions(act(obs), env.subtask_agent, env.num_agents))
            for name, phase in phases:
                totals[name] += 1e3 * _timed_once(phase, dev) / repeats
            obs = env.get_observations()
            actions = act(obs)
            _sync(dev)
            start = time.perf_counter()
            obs, *_ = runner._env_step(actions)
            host_s += time.perf_counter() - start
            _sync(dev)
            step_s += time.perf_counter() - start
            contacts.record()
        row["phases_ms"] = totals
        row["physics_step_ms"] = totals["physics"]
        row["a_physics_env_steps_per_s"] = row["num_envs"] / (row["physics_step_ms"] / 1e3)
        row["env_step_ms"] = 1e3 * step_s / repeats
        # Until the call returns: far below env_step_ms unless the host waits on the device inside it.
        row["env_step_host_ms"] = 1e3 * host_s / repeats
        row["env_step_graph"] = env._graph is not None
        row["b_env_env_steps_per_s"] = row["num_envs"] / (row["env_step_ms"] / 1e3)
        row["b_over_a"] = row["physics_step_ms"] / row["env_step_ms"]
        row.update(contacts.summary())
        actors = runner.algorithms.items()
        row["inference_ms"] = 1e3 * _timed(lambda: [alg.act_inference(obs[key]) for key, alg in actors], repeats, dev)
        row["c_inference_env_steps_per_s"] = row["num_envs"] / (row["inference_ms"] / 1e3)
        if profile and dev.is_cuda:
            row["profile"] = kernel_profile(env, runner, act, obs, steps=3)
    runner._obs = runner.env.get_observations()
    return obs


def measure_random(task: str, num_envs: int, device: str, repeats: int, horizon: int, iterations: int,
                   profile: bool = False, hidden_dims: tuple[int, ...] = (256, 256, 256), ppo=None) -> dict:
    """The random-action row: the task's default config, fresh uniform actions every step, hands
    mostly off the objects; the networks and PPO settings (``ppo``: a PPOConfig) the paper's unless
    given."""
    import torch

    from .learning.models import equivariant_actor_critic
    from .learning.ppo import PPOConfig, ppo_learners
    from .learning.runner import Runner, RunnerConfig
    from .tasks import task_classes

    env_class, config_class = task_classes(task)
    cfg = config_class()
    cfg.env.num_envs, cfg.env.device = num_envs, device
    start = time.perf_counter()
    env = env_class(cfg)
    row: dict = {"state": "random", "variant": "random actions", "task": task, "num_envs": num_envs,
                 "device": str(env.wp_device), "build_s": time.perf_counter() - start}
    runner_cfg = RunnerConfig(num_steps_per_env=horizon, eval_interval=0, save_interval=0, ppo=ppo or PPOConfig())
    runner = Runner(env, ppo_learners(equivariant_actor_critic(hidden_dims, obs_normalization=True)), runner_cfg)
    generator = torch.Generator(device=env.device).manual_seed(0)

    def act(obs):
        return [torch.rand(num_envs, spec.action_dim, device=env.device, generator=generator) * 2 - 1
                for spec in env.subtasks]

    _step_columns(row, env, runner, act, env.reset(), repeats, env.wp_device, profile)
    _training_columns(row, runner, num_envs, horizon, iterations, env.wp_device, profile)
    return row


def policy_train_config(policy, settings: list[str]):
    """The policy's training config with ``settings`` (``--set`` syntax) on top, and a runner that
    neither evaluates nor saves while it is timed."""
    from .config import from_dict
    from .experiment import TrainConfig, apply_settings

    data = dataclasses.asdict(policy.train_config())
    apply_settings(data, ["runner.eval_interval=0", "runner.save_interval=0", *settings])
    return from_dict(TrainConfig, data, f"{policy.path} with the bench's settings")


def measure_policy(policy, name: str, settings: list[str], num_envs: int, device: str, repeats: int,
                   warm_steps: int, iterations: int, stage: int | None, evaluate: bool, profile: bool) -> dict:
    """One row in the state ``policy`` drives the env into, with ``settings`` on its config."""
    import torch

    from .policy import build_for_policy

    cfg = policy_train_config(policy, settings)
    start = time.perf_counter()
    env, runner = build_for_policy(policy, num_envs, device, seed=7, stage=stage, train_config=cfg)
    dev = env.wp_device
    row: dict = {"state": "policy", "variant": name, "settings": settings, "task": cfg.task, "num_envs": num_envs,
                 "device": str(dev), "stage": env.curriculum_stage, "build_s": time.perf_counter() - start,
                 "solver": dataclasses.asdict(env.sim.config.solver), "matmul_precision": runner.cfg.matmul_precision}
    learners = runner.algorithms

    def act(obs):
        return [alg.act_inference(obs[key]) for key, alg in learners.items()]

    with torch.inference_mode():
        obs = env.reset()
        for _ in range(warm_steps):
            obs, *_ = runner._env_step(act(obs))
    _step_columns(row, env, runner, act, obs, repeats, dev, profile)
    _training_columns(row, runner, num_envs, runner.cfg.num_steps_per_env, iterations, dev, profile)
    if evaluate:
        result = runner.evaluate(env.max_episode_length)
        row.update({f"success_{name}": rate for name, rate in result.success.items()})
        row["eval_starts"] = list(result.episodes.values())
    return row


def phase_launches(env) -> list[tuple[str, object]]:
    """The env step's phases by name, each as a callable that replays it from its own graph (when
    the env captures its step), loaded and warmed up."""
    import warp as wp

    phases = list(env.step_phases())
    for _, phase in phases:  # the first launches load (on a CPU, compile) the kernels
        phase()
    if not env.cfg.cuda_graph:
        return phases
    graphs = []
    for name, phase in phases:
        with wp.ScopedCapture(device=env.wp_device) as capture:
            phase()
        graphs.append((name, lambda graph=capture.graph: wp.capture_launch(graph)))
    return graphs


def scene_parts(sim) -> list[str]:
    """The part of the scene each MuJoCo geom belongs to, from its shape's path: a robot's "palm",
    "arm", "fingertip" or "finger link", else the object or fixture it belongs to ("table", "box")."""
    robots = {robot.name for robot in sim.robots}
    labels = sim.model.shape_label
    parts = []
    for shape in sim.solver.mjc_geom_to_newton_shape.numpy()[0]:
        path = str(labels[shape]).strip("/").split("/")  # World / prim / [body /] shape
        if len(path) < 3 or path[1] not in robots:
            parts.append(path[1] if len(path) > 1 else path[0])
            continue
        body = path[2].split("_", 1)[-1] if path[2].startswith(("left_", "right_")) else path[2]
        if body == "palm_link":
            parts.append("palm")
        elif body.startswith("link"):
            parts.append("arm")
        else:
            parts.append("fingertip" if path[-1] == "tip" else "finger link")
    return parts


class ContactStats:
    """Contacts and constraint rows per world after each recorded step, the solver's overflows, and
    the contacts by the pair of scene parts they join (which shapes the solver pays for)."""

    def __init__(self, sim) -> None:
        import numpy as np

        self.sim = sim
        self.contacts: list = []
        self.rows: list = []
        self.overflow = 0
        parts = scene_parts(sim)
        self.part_names = sorted(set(parts))
        self.geom_part = np.array([self.part_names.index(part) for part in parts])
        # Contacts counted per unordered pair of parts, coded low * len(part_names) + high.
        self.pair_counts = np.zeros(len(self.part_names) ** 2, dtype=np.int64)

    def record(self) -> None:
        import numpy as np

        data = self.sim.solver.mjw_data
        total = min(int(data.nacon.numpy()[0]), data.contact.worldid.shape[0])
        worlds = data.contact.worldid.numpy()[:total]
        self.contacts.append(np.bincount(worlds, minlength=self.sim.num_worlds))
        pair_parts = np.sort(self.geom_part[data.contact.geom.numpy()[:total]], axis=1)
        self.pair_counts += np.bincount(pair_parts[:, 0] * len(self.part_names) + pair_parts[:, 1],
                                        minlength=self.pair_counts.size)
        self.rows.append(data.nefc.numpy().copy())
        self.overflow += int((self.sim.step_overflow.numpy() != 0).sum())

    def summary(self) -> dict:
        import numpy as np

        contacts, rows = np.concatenate(self.contacts), np.concatenate(self.rows)
        solver = self.sim.config.solver
        n = len(self.part_names)
        by_pair = {f"{self.part_names[code // n]} / {self.part_names[code % n]}": float(self.pair_counts[code] / contacts.size)
                   for code in np.argsort(-self.pair_counts, kind="stable") if self.pair_counts[code]}
        return {"contacts_mean": float(contacts.mean()), "contacts_max": int(contacts.max()), "contacts_by_pair": by_pair,
                "rows_mean": float(rows.mean()), "rows_p999": float(np.quantile(rows, 0.999)),
                "rows_max": int(rows.max()), "nconmax": solver.nconmax, "njmax": solver.njmax,
                "overflow_share": self.overflow / contacts.size}


# Where a kernel lives, by the Python module that defines it: the stages of a physics substep.
_STAGES = (("mujoco_warp._src.collision", "collision"), ("mujoco_warp._src.solver", "solver"),
           ("mujoco_warp._src.constraint", "constraint rows"), ("mujoco_warp._src.smooth", "rigid-body dynamics"),
           ("mujoco_warp._src.passive", "rigid-body dynamics"), ("mujoco_warp._src.forward", "rigid-body dynamics"),
           ("mujoco_warp", "mujoco_warp, other"), ("newton._src.solvers", "Newton around MuJoCo-Warp"),
           ("newton", "Newton, other"), ("symdex", "symdex (task and env kernels)"))


def _kernel_modules() -> dict[str, str]:
    """Every loaded Warp kernel's key -> the Python module of its function."""
    import warp as wp

    keys = {}
    for module in wp._src.context.user_modules.values():
        for kernel in module.kernels.values():
            keys[kernel.key] = getattr(kernel.func, "__module__", module.name)
    return keys


def _stage_of(activity: str, modules: dict[str, str]) -> tuple[str, str]:
    """(stage, module) of a CUDA activity. A Warp kernel's CUDA name is its key, a hash and a
    suffix; anything else is a copy, a set or a library's kernel (torch's, cuBLAS's)."""
    if activity.lower().startswith(("memcpy", "memset")):
        return "memory copies and sets", "memory"
    name = activity.removeprefix("forward kernel ").removesuffix("_cuda_kernel_forward")
    while name and name not in modules:
        name = name.rpartition("_")[0]
    module = modules.get(name)
    if module is None:
        return "torch and other libraries", activity.split("(")[0][:60]
    stage = next((stage for prefix, stage in _STAGES if module.startswith(prefix)), "other Warp kernels")
    return stage, module


def kernel_profile(env, runner, act, obs, steps: int) -> dict:
    """GPU time per activity of ``steps`` eager env steps (the step graph set aside meanwhile)."""
    import warp as wp

    graph, failed = env._graph, env._graph_failed
    env._graph, env._graph_failed = None, True
    actions = act(obs)
    runner._env_step(actions)  # loads every kernel, so each is in the module map
    modules = _kernel_modules()
    totals, counts = collections.Counter(), collections.Counter()
    for _ in range(steps):
        with wp.ScopedTimer("step", cuda_filter=wp.TIMING_ALL, synchronize=True, print=False) as timer:
            runner._env_step(actions)
        for result in timer.timing_results:
            totals[result.name] += result.elapsed / steps
            counts[result.name] += 1 / steps
    env._graph, env._graph_failed = graph, failed
    stages, per_module = collections.Counter(), collections.Counter()
    for name, ms in totals.items():
        stage, module = _stage_of(name, modules)
        stages[stage] += ms
        per_module[module] += ms
    total = sum(totals.values())
    return {"gpu_ms": total, "activities": sum(counts.values()),
            "stages": {k: v for k, v in stages.most_common()},
            "modules": {k: v for k, v in per_module.most_common(20)},
            "kernels": [[name, ms, counts[name], _stage_of(name, modules)[1]] for name, ms in totals.most_common()]}


# Kinds of kernel in a PPO update, by the first of these fragments its name holds (CUDA kernels;
# on the CPU, operators); the rest are elementwise kernels (activations, losses, distributions).
UPDATE_KINDS = (("matrix products", ("gemm", "cutlass", "cublas", "sm90_", "sm80_", "aten::mm", "aten::addmm")),
                ("indexing and sorting", ("index", "gather", "scatter", "sort", "radix")),
                ("optimiser", ("multi_tensor", "adam", "foreach", "lerp", "addcdiv", "addcmul")),
                ("reductions", ("reduce", "aten::sum", "aten::mean", "aten::norm", "aten::var", "aten::max")),
                ("memory copies and sets", ("memcpy", "memset", "aten::copy_", "aten::fill_", "aten::zero_")))


def update_kind(name: str) -> str:
    lowered = name.lower()
    return next((kind for kind, fragments in UPDATE_KINDS if any(f in lowered for f in fragments)),
                "elementwise and other")


def update_profile(runner, dev) -> dict:
    """Device time of one PPO update of every subtask, on the rollout in their storage, by kind of
    kernel (on the CPU: of operator, self time), the busiest kernels, and the update's wall time
    under the profiler: device time far below the wall time means the host or launches hold it up."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    on_device = dev.is_cuda
    device_type = DeviceType.CUDA if on_device else DeviceType.CPU
    with profile(activities=[ProfilerActivity.CUDA if on_device else ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        for alg in runner.algorithms.values():
            alg.update()
        _sync(dev)
        wall_s = time.perf_counter() - start
    times, counts = collections.Counter(), collections.Counter()
    for event in prof.key_averages():
        if event.device_type != device_type:
            continue
        us = event.self_device_time_total if on_device else event.self_cpu_time_total
        if us > 0:
            times[event.key] += us / 1e3
            counts[event.key] += event.count
    kinds = collections.Counter()
    for name, ms in times.items():
        kinds[update_kind(name)] += ms
    return {"device_ms": sum(times.values()), "wall_ms": 1e3 * wall_s, "launches": sum(counts.values()),
            "kinds": dict(kinds.most_common()),
            "kernels": [[name[:100], ms, counts[name], update_kind(name)] for name, ms in times.most_common(12)]}


COLUMNS = (("variant", "state", "{}"), ("num_envs", "worlds", "{:d}"),
           ("a_physics_env_steps_per_s", "(a) physics", "{:,.0f}"),
           ("b_env_env_steps_per_s", "(b) env step", "{:,.0f}"), ("b_over_a", "b/a", "{:.2f}"),
           ("c_inference_env_steps_per_s", "(c) inference", "{:,.0f}"),
           ("rollout_env_steps_per_s", "rollout", "{:,.0f}"),
           ("rollout_beyond_env_step_ms", "rollout - (b), ms a step", "{:.2f}"),
           ("d_update_env_steps_per_s", "(d) PPO update", "{:,.0f}"),
           ("e_train_env_steps_per_s", "(e) training", "{:,.0f}"),
           ("contacts_mean", "contacts/world", "{:.1f}"), ("rows_p999", "rows p99.9", "{:.0f}"),
           ("rows_max", "rows max", "{:d}"), ("overflow_share", "overflow", "{:.4f}"),
           ("success_original", "success orig.", "{:.3f}"), ("success_mirrored", "success mirr.", "{:.3f}"),
           ("peak_torch_mem_gib", "torch GiB", "{:.2f}"), ("peak_warp_mempool_gib", "warp GiB", "{:.2f}"))


def table(rows: list[dict]) -> str:
    header = "| " + " | ".join(title for _, title, _ in COLUMNS) + " |"
    lines = [header, "|" + "---|" * len(COLUMNS)]
    for row in rows:
        cells = [fmt.format(row[key]) if row.get(key) is not None else "-" for key, _, fmt in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _shares_table(rows: list[dict], key: str, parts: str, total: str, title: str, footer: str, footer_cell: str,
                  ms_format: str) -> str:
    """Milliseconds and share of ``row[key][total]`` of each of ``row[key][parts]``, one column per
    row that has ``key``, and a footer line of ``footer_cell`` filled from ``row[key]``."""
    profiled = [row for row in rows if key in row]
    if not profiled:
        return ""
    names = list(dict.fromkeys(name for row in profiled for name in row[key][parts]))
    lines = [f"| {title} | " + " | ".join(row["variant"] for row in profiled) + " |",
             "|" + "---|" * (len(profiled) + 1)]
    for name in names:
        cells = []
        for row in profiled:
            ms = row[key][parts].get(name, 0.0)
            share = f"{100 * ms / row[key][total]:.0f} %" if row[key][total] else "-"  # a profiler that saw nothing
            cells.append(f"{ms_format.format(ms)} ms ({share})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append(f"| {footer} | " + " | ".join(footer_cell.format(**row[key]) for row in profiled) + " |")
    return "\n".join(lines)


def profile_table(rows: list[dict]) -> str:
    """GPU ms per env step by stage, one column per profiled row."""
    return _shares_table(rows, "profile", "stages", "gpu_ms", "stage", "total GPU time / activities",
                         "{gpu_ms:.2f} ms / {activities:.0f}", "{:.2f}")


def update_profile_table(rows: list[dict]) -> str:
    """Milliseconds of device time per PPO update by kind of kernel, one column per profiled row."""
    return _shares_table(rows, "update_profile", "kinds", "device_ms", "kind", "device time / wall time / launches",
                         "{device_ms:.1f} ms / {wall_ms:.1f} ms / {launches:.0f}", "{:.1f}")


def pair_table(rows: list[dict], top: int = 8) -> str:
    """Contacts a world by the pair of scene parts they join: each row's largest ``top`` pairs."""
    counted = [row for row in rows if row.get("contacts_by_pair")]
    if not counted:
        return ""
    pairs = list(dict.fromkeys(pair for row in counted for pair in list(row["contacts_by_pair"])[:top]))
    lines = ["| parts in contact | " + " | ".join(row["variant"] for row in counted) + " |",
             "|" + "---|" * (len(counted) + 1)]
    for pair in pairs:
        lines.append(f"| {pair} | " + " | ".join(f"{row['contacts_by_pair'].get(pair, 0.0):.1f}" for row in counted)
                     + " |")
    lines.append("| all | " + " | ".join(f"{row['contacts_mean']:.1f}" for row in counted) + " |")
    return "\n".join(lines)


def phase_table(rows: list[dict]) -> str:
    """Milliseconds per step of each phase of the env step, one column per row that has them."""
    phased = [row for row in rows if "phases_ms" in row]
    if not phased:
        return ""
    lines = ["| phase | " + " | ".join(row["variant"] for row in phased) + " |", "|" + "---|" * (len(phased) + 1)]
    for phase in phased[0]["phases_ms"]:
        lines.append(f"| {phase} | " + " | ".join(f"{row['phases_ms'].get(phase, 0.0):.2f}" for row in phased) + " |")
    lines.append("| sum / whole step | " + " | ".join(
        f"{sum(row['phases_ms'].values()):.2f} / {row['env_step_ms']:.2f}" for row in phased) + " |")
    return "\n".join(lines)


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _variant(text: str) -> tuple[str, list[str]]:
    name, colon, settings = text.partition(":")
    listed = [s for s in settings.split(",") if s.strip()]
    if not colon or not name.strip() or not listed:  # no settings: a second row of the policy's own config
        raise argparse.ArgumentTypeError(f"expected NAME:KEY=VALUE[,KEY=VALUE...], got {text!r}")
    return name.strip(), listed


def _dropped_flags(args: argparse.Namespace) -> str:
    """Why some given flags would shape no row of this call ("" if each shapes one): a benchmark
    that drops a flag unsaid measures something other than what was asked for."""
    if args.policy is None:
        given = {"--set": args.settings, "--variant": args.variant, "--random": args.random,
                 "--stage": args.stage is not None, "--warm-steps": args.warm_steps is not None,
                 "--evaluate": args.evaluate}
        rows = "the policy's rows: add --policy (alone, the shipped box-lift policy)"
    else:
        given = {"--task": args.task is not None and not args.random,
                 "--horizon": args.horizon is not None and not args.random}
        rows = "the random-action rows, which --policy leaves out unless --random asks for them too"
    flags = [flag for flag, value in given.items() if value]
    if not flags:
        return ""
    return f"{', '.join(flags)} only shape{'s' if len(flags) == 1 else ''} {rows}"


def main(argv: list[str] | None = None) -> None:
    parser = Parser(prog="python -m symdex.bench", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", help=f"the random-action rows' task (default {RANDOM_TASK})")
    parser.add_argument("--num-envs", type=positive_int, nargs="+", default=[1024, 4096, 8192])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--repeats", type=positive_int, default=50, help="timed calls per measurement")
    parser.add_argument("--horizon", type=positive_int,
                        help=f"rollout length of the random rows' PPO (default {RANDOM_HORIZON})")
    parser.add_argument("--iterations", type=positive_int, default=3, help="timed training iterations")
    parser.add_argument("--policy", nargs="?", const=DEFAULT_POLICY, metavar="FILE",
                        help=f"measure in the state this policy drives the env into (default {DEFAULT_POLICY})")
    parser.add_argument("--random", action="store_true", help="with --policy: the random-action rows too")
    parser.add_argument("--stage", type=non_negative_int,
                        help="with --policy: the curriculum stage (default the policy's)")
    parser.add_argument("--warm-steps", type=non_negative_int,
                        help=f"with --policy: policy steps before timing (default {WARM_STEPS})")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="settings",
                        help="with --policy: a setting of every row, as in symdex.train")
    parser.add_argument("--variant", action="append", default=[], type=_variant, metavar="NAME:KEY=VALUE,...",
                        help="with --policy: another row, with these settings on top")
    parser.add_argument("--evaluate", action="store_true", help="with --policy: each row's success per start")
    parser.add_argument("--profile", action="store_true",
                        help="each row's PPO update by kind of kernel (of operator on the CPU), and on CUDA "
                             "its env step's GPU time per kernel")
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args(argv)

    from .config import ConfigError
    from .experiment import resolve_configs
    from .kernels.randomization import MAX_STAGE
    from .learning.checkpoint import CheckpointError
    from .preflight import UsageError, check_device, check_output_file
    from .tasks import TASKS

    # Checked before measuring, which takes minutes: a typo must not cost them, nor a --json that cannot be written.
    quiet_warp()
    policy = None
    try:
        dropped = _dropped_flags(args)
        if dropped:
            raise UsageError(dropped)
        if args.task is not None and args.task not in TASKS:
            raise UsageError(f"--task {args.task!r} is not a task; choose from {sorted(TASKS)}")
        check_device(args.device, "--device")
        if args.json is not None:
            check_output_file(args.json, "--json")
        if args.policy is not None:
            from .policy import load_policy

            policy = load_policy(args.policy)
            for _, settings in [("policy's config", []), *args.variant]:
                resolve_configs(policy_train_config(policy, [*args.settings, *settings]), None, args.device, None)
            if args.stage is not None and args.stage > MAX_STAGE:
                raise UsageError(f"--stage {args.stage}: the curriculum's stages are 0..{MAX_STAGE}")
    except (UsageError, ConfigError) as error:
        parser.exit(2, f"error: {error}\n")
    except KeyError as error:  # an unknown task in a --set
        parser.exit(2, f"error: {error.args[0]}\n")
    except CheckpointError as error:
        parser.exit(2, f"error: --policy: {error}\n")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    meta = {"date": time.strftime("%Y-%m-%d"), "commit": _commit(), "host": platform.node(),
            "device_name": _device_name(args.device)}

    def report(row: dict) -> None:
        rows.append(row)
        if args.json:  # after every row: a call cut short keeps what it measured
            args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
        brief = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()
                 if k not in ("profile", "update_profile", "contacts_by_pair")}
        print(json.dumps(brief), flush=True)
        if "profile" in row:
            print(json.dumps({"variant": row["variant"], "stages": row["profile"]["stages"],
                              "top_kernels": row["profile"]["kernels"][:8]}), flush=True)
        if "update_profile" in row:
            print(json.dumps({"variant": row["variant"], "update_kinds": row["update_profile"]["kinds"],
                              "top_update_kernels": row["update_profile"]["kernels"][:8]}), flush=True)

    failures: list[str] = []

    def measure(name: str, num_envs: int, measurement: Callable[[], dict]) -> None:
        """One row; a row that fails is one line, and the rows after it are still measured: GPU time
        is scarce, and one variant's failure (a capture that cannot record, say) says nothing of the others'."""
        try:
            report(measurement())
        except Exception as error:  # whatever fails, the row is reported and the next one measured
            first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
            failures.append(f"{name} at {num_envs} worlds failed: {type(error).__name__}: {first_line}")
            print(f"error: {failures[-1]}", file=sys.stderr, flush=True)

    if args.policy is None or args.random:
        task = args.task or RANDOM_TASK
        for n in args.num_envs:
            measure(f"random actions ({task})", n, lambda n=n: measure_random(
                task, n, args.device, args.repeats, args.horizon or RANDOM_HORIZON, args.iterations, args.profile))
    if policy is not None:
        warm_steps = WARM_STEPS if args.warm_steps is None else args.warm_steps
        variants = [("policy's config", []), *args.variant]
        for n in args.num_envs:
            for name, settings in variants:
                measure(name, n, lambda n=n, name=name, settings=settings: measure_policy(
                    policy, name, [*args.settings, *settings], n, args.device, args.repeats, warm_steps,
                    args.iterations, args.stage, args.evaluate, args.profile))
    print(f"\n{meta['device_name']}, {meta['date']}, commit {meta['commit']}"
          + (f", policy {args.policy}" if args.policy else ""))
    print(table(rows))
    print(f"milliseconds per env step by phase (each phase replayed from its own graph):\n{phase_table(rows)}")
    pairs = pair_table(rows)
    if pairs:
        print(f"contacts a world by the parts they join:\n{pairs}")
    profiles = profile_table(rows)
    if profiles:
        print(f"GPU time per env step (eager, by stage):\n{profiles}")
    updates = update_profile_table(rows)
    if updates:
        print(f"device time of one PPO update (graphed, as in training), by kind of kernel:\n{updates}")
    if failures:
        parser.exit(1, "".join(f"error: {line}\n" for line in failures))


def _device_name(device: str) -> str:
    import torch

    if device.startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


if __name__ == "__main__":
    main()
