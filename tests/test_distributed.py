"""Data-parallel training (symdex.learning.distributed) with two gloo processes on the CPU.

Each rank holds half of the worlds of one single-process batch; the recorded rollouts of both
ranks, laid end to end, are given to a single-process runner with the ranks' minibatches, and its
update must equal the ranks' (which must equal each other's) to float rounding.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from rsl_rl.utils.log_writer import LogWriter
from tensordict import TensorDict

from symdex.learning import adapters
from symdex.learning.curriculum import CurriculumConfig
from symdex.learning.distributed import rank_seed
from symdex.learning.checkpoint import CheckpointError, read_checkpoint
from symdex.learning.models import equivariant_actor_critic
from symdex.learning.ppo import NonFiniteError, PPOConfig, ppo_learners
from symdex.learning.runner import Runner, RunnerConfig
from tests.toy_envs import ToyReachEnv
from tiny_train import write_tiny_config

WORLD_SIZE = 2
# The baselines' streams that differ from SYMDEX's in what ranks share: SM-c's two policies train
# one critic, E-IPPO's one stream holds both arms of every world as rows.
BASELINE_ADAPTERS = ("CentralCritic", "SharedArmStream")
# Gloo otherwise talks over the interface of the host's name, which a container may not route.
LOOPBACK = "lo"
TOY_WORLDS = 16  # in all, 8 a rank
# Float rounding only: the ranks sum their halves of every mean apart. Far below what one missing
# synchronisation gives (ranks normalising their advantages alone end one update 1e-2 apart).
TOLERANCE = 1e-5

TOY_RUNNER = RunnerConfig(
    num_steps_per_env=8,
    ppo=PPOConfig(num_learning_epochs=2, num_mini_batches=4, schedule="adaptive"),
    # Threshold -1 advances whenever the window is full: at iteration 2 only if the episodes of
    # both ranks count (each rank finishes fewer than 28 in two iterations, see the test).
    curriculum=CurriculumConfig(update_freq=2, threshold=-1.0, window=28),
    eval_interval=3,
    eval_steps=10,
    save_interval=2,
    seed=7,
)


def toy_factory():
    return equivariant_actor_critic((32, 32), obs_normalization=True)


def toy_env(num_envs: int, seed: int) -> ToyReachEnv:
    return ToyReachEnv(num_envs=num_envs, max_episode_length=6, seed=seed)


class ListWriter(LogWriter):
    def __init__(self) -> None:
        self.scalars: list[tuple[str, float, int]] = []

    def add_scalar(self, tag: str, scalar_value: float, global_step: int) -> None:
        self.scalars.append((tag, scalar_value, global_step))


def run_ranks(worker, tmp_path: Path, *args, timeout: float = 120.0) -> list[dict]:
    """Run ``worker(rank, tmp_path, *args)`` in WORLD_SIZE processes of one gloo group; what each
    saved under ``tmp_path / rank{r}.pt``. A failing rank's traceback fails the test; a hang
    ends at ``timeout`` with every rank killed."""
    context = mp.start_processes(_join_group, args=(worker, str(tmp_path), *args), nprocs=WORLD_SIZE, join=False,
                                 start_method="spawn")
    deadline = time.monotonic() + timeout
    try:
        while not context.join(timeout=1.0):
            if time.monotonic() > deadline:
                pytest.fail(f"the {WORLD_SIZE} ranks did not finish within {timeout} s")
    finally:
        for process in context.processes:
            if process.is_alive():
                process.kill()
    return [torch.load(tmp_path / f"rank{rank}.pt", weights_only=False) for rank in range(WORLD_SIZE)]


def _join_group(rank: int, worker, folder: str, *args) -> None:
    torch.set_num_threads(1)  # two ranks on a shared 2-core machine; also reproducible
    os.environ.setdefault("GLOO_SOCKET_IFNAME", LOOPBACK)
    dist.init_process_group("gloo", init_method=f"file://{folder}/rendezvous", rank=rank, world_size=WORLD_SIZE,
                            timeout=datetime.timedelta(seconds=60))
    try:
        torch.save(worker(rank, Path(folder), *args), Path(folder) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def record_updates(runner: Runner) -> list[dict]:
    """From now on, each subtask update appends what it was given (rollout, minibatches, state)
    and what it left (state) to the returned list."""
    records: list[dict] = []
    for name, alg in runner.algorithms.items():
        update, sample = alg.update, alg.storage.minibatch_indices

        def recorded_sample(*args, _sample=sample):
            batches = list(_sample(*args))
            records[-1]["batches"] = batches
            return iter(batches)

        def recorded_update(_update=update, _alg=alg, _name=name):
            st = _alg.storage
            mu, sigma = st.distribution_params
            rollout = {"policy": st.observations["policy"], "critic": st.observations["critic"],
                       "actions": st.actions, "rewards": st.rewards, "dones": st.dones, "values": st.values,
                       "actions_log_prob": st.actions_log_prob, "mu": mu, "sigma": sigma, "returns": st.returns,
                       "advantages": st.advantages}
            records.append({"name": _name, "before": copy.deepcopy(_alg.state_dict()),
                            "rollout": {key: value.clone() for key, value in rollout.items()}})
            losses = _update()
            records[-1]["after"] = copy.deepcopy(_alg.state_dict())
            return losses

        alg.update = recorded_update
        alg.storage.minibatch_indices = recorded_sample
    return records


def record_episodes(env) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each step's (done, success) flags of ``env``'s worlds."""
    steps = []
    step = env.step

    def recorded_step(actions):
        obs, rewards, dones, extras = step(actions)
        steps.append((dones.clone(), (extras["success"] & dones).clone()))
        return obs, rewards, dones, extras

    env.step = recorded_step
    return steps


def snapshot(runner: Runner) -> dict:
    return {"algorithms": {name: copy.deepcopy(alg.state_dict()) for name, alg in runner.algorithms.items()},
            "env": runner.env.state_dict(), "stage": runner.curriculum.stage, "rng": torch.rand(3)}


def toy_worker(rank: int, folder: Path) -> dict:
    seed = rank_seed(3, rank)
    runner = Runner(toy_env(TOY_WORLDS // WORLD_SIZE, seed), ppo_learners(toy_factory()), TOY_RUNNER)
    updates, episodes = record_updates(runner), record_episodes(runner.env)
    writer, metrics, windows = ListWriter(), [], []
    runner.log_writers.append(writer)
    runner.callbacks.append(lambda iteration, m: (metrics.append(m), windows.append(runner.curriculum.state_dict())))
    runner.learn(2, checkpoint_dir=str(folder / "checkpoints"))  # saves model_2.pt
    resumed = Runner(toy_env(TOY_WORLDS // WORLD_SIZE, seed + 99), ppo_learners(toy_factory()), TOY_RUNNER)
    resumed.load(str(folder / "checkpoints" / "model_2.pt"))
    resumed.learn(1)
    resumed_state = snapshot(resumed)
    straight = Runner(toy_env(TOY_WORLDS // WORLD_SIZE, seed), ppo_learners(toy_factory()), TOY_RUNNER)
    straight.learn(3)
    straight_state = snapshot(straight)
    baselines = {}
    for adapter in BASELINE_ADAPTERS:
        baseline = Runner(getattr(adapters, adapter)(toy_env(TOY_WORLDS // WORLD_SIZE, seed)),
                                      ppo_learners(toy_factory()), TOY_RUNNER)
        baselines[adapter] = record_updates(baseline)
        baseline.learn(1)
    return {"updates": updates, "episodes": episodes, "written": writer.scalars, "metrics": metrics,
            "windows": windows, "resumed": resumed_state, "straight": straight_state, "baselines": baselines,
            "error": non_finite_error(rank, seed)}


def non_finite_error(rank: int, seed: int) -> str:
    """What each rank raises when rank 1's world 3 reports a NaN reward."""
    runner = Runner(toy_env(TOY_WORLDS // WORLD_SIZE, seed), ppo_learners(toy_factory()), TOY_RUNNER)
    step = runner.env.step

    def poisoned_step(actions):
        obs, rewards, dones, extras = step(actions)
        if rank == 1:
            rewards[3, 0] = float("nan")
        return obs, rewards, dones, extras

    runner.env.step = poisoned_step
    with pytest.raises(NonFiniteError) as raised:
        runner.learn(1)
    return str(raised.value)


def difference(a, b, where: str = "") -> float:
    """The largest absolute difference between two nested states' float tensors; everything else must be equal."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        return max((difference(a[k], b[k], f"{where}.{k}") for k in a), default=0.0)
    if isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        return max((difference(x, y, f"{where}[{i}]") for i, (x, y) in enumerate(zip(a, b))), default=0.0)
    if isinstance(a, torch.Tensor) and a.is_floating_point():
        assert a.shape == b.shape, where
        return float((a - b).abs().max()) if a.numel() else 0.0
    if isinstance(a, float):
        return abs(a - b)
    assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b, (where, a, b)
    return 0.0


def to_global(index: torch.Tensor, rank: int, local_worlds: int, worlds: int) -> torch.Tensor:
    """A rank's sample index (t * local_worlds + n) as the index of the same sample in one
    process holding every rank's worlds end to end."""
    return index // local_worlds * worlds + rank * local_worlds + index % local_worlds


def replay_updates(reference: Runner, ranks: list[list[dict]]) -> list[float]:
    """Run the reference's updates on the ranks' rollouts laid end to end, with the union of their
    minibatches, each from where its previous one left it; the largest difference from the ranks'
    result after each."""
    differences = []
    local_worlds, worlds = reference.env.num_envs // WORLD_SIZE, reference.env.num_envs
    for i, records in enumerate(zip(*ranks, strict=True)):
        name = records[0]["name"]
        alg = reference.algorithms[name]
        if i < len(reference.algorithms):  # seeded alike, and rank 0's networks broadcast: the same start
            assert difference(alg.state_dict(), records[0]["before"]) == 0.0, name
            assert difference(records[1]["before"], records[0]["before"]) == 0.0, name
        st = alg.storage
        data = {key: torch.cat([r["rollout"][key] for r in records], dim=1) for key in records[0]["rollout"]}
        st.observations = TensorDict({"policy": data["policy"], "critic": data["critic"]},
                                     batch_size=data["policy"].shape[:2])
        st.actions, st.rewards, st.dones, st.values = data["actions"], data["rewards"], data["dones"], data["values"]
        st.actions_log_prob, st.returns, st.advantages = data["actions_log_prob"], data["returns"], data["advantages"]
        st.distribution_params = (data["mu"], data["sigma"])
        batches = [torch.cat([to_global(r["batches"][i], rank, local_worlds, worlds) for rank, r in enumerate(records)])
                   for i in range(len(records[0]["batches"]))]
        st.minibatch_indices = lambda *args, _batches=batches: iter(_batches)
        alg.update()
        differences.append(difference(alg.state_dict(), records[0]["after"]))
        # The ranks' optimiser steps were the same: so are their networks, to the bit.
        assert difference(records[0]["after"], records[1]["after"]) == 0.0, name
    return differences


def test_two_gloo_ranks_update_as_one_process_on_their_worlds_and_resume(tmp_path):
    ranks = run_ranks(toy_worker, tmp_path)
    reference = Runner(toy_env(TOY_WORLDS, 3), ppo_learners(toy_factory()), TOY_RUNNER)
    differences = replay_updates(reference, [r["updates"] for r in ranks])
    assert len(differences) == 2 * len(reference.algorithms)  # two iterations of both subtasks
    assert max(differences) < TOLERANCE, differences
    for adapter in BASELINE_ADAPTERS:
        baseline = Runner(getattr(adapters, adapter)(toy_env(TOY_WORLDS, 3)), ppo_learners(toy_factory()), TOY_RUNNER)
        assert max(replay_updates(baseline, [r["baselines"][adapter] for r in ranks])) < TOLERANCE, adapter
    # Each subtask's networks moved (a non-update would also "agree").
    for records in ranks[0]["updates"]:
        before, after = records["before"]["actor"], records["after"]["actor"]
        assert max(float((after[k] - before[k]).abs().max()) for k in before if before[k].is_floating_point()) > 1e-4

    # The curriculum's window holds both ranks' episodes in the order one process would have seen
    # them (step by step, rank 0's worlds first); both ranks decide alike, on them.
    done = torch.cat([torch.stack([d for d, _ in r["episodes"]]) for r in ranks], dim=1)
    success = torch.cat([torch.stack([s for _, s in r["episodes"]]) for r in ranks], dim=1)
    steps = TOY_RUNNER.num_steps_per_env
    first = success[:steps][done[:steps]].float()
    window = TOY_RUNNER.curriculum.window
    for r in ranks:
        assert torch.equal(r["windows"][0]["successes"], first[-window:])
        assert r["metrics"][0]["episode/count"] == float(done[:steps].sum())
        assert r["metrics"][1]["curriculum/stage"] == 1.0
    own = [int(torch.stack([d for d, _ in r["episodes"]])[:2 * steps].sum()) for r in ranks]
    assert max(own) < window <= int(done[:2 * steps].sum()), "the stage must depend on both ranks' episodes"
    assert ranks[0]["metrics"][0]["perf/env_steps"] == steps * TOY_WORLDS
    for a, b in zip(ranks[0]["metrics"], ranks[1]["metrics"], strict=True):  # every rank logs the same run
        assert a.keys() == b.keys()
        assert all(a[k] == b[k] or math.isnan(a[k]) and math.isnan(b[k]) for k in a if not k.startswith("perf/"))
    assert ranks[0]["written"] and not ranks[1]["written"]  # rank 0 alone logs

    # Rank 0 evaluated at iteration 3 alone, and a resumed run equals an unbroken one on every rank.
    for r in ranks:
        assert difference(r["resumed"], r["straight"]) == 0.0
    assert ranks[0]["resumed"]["env"]["points"].ne(ranks[1]["resumed"]["env"]["points"]).any()

    # A NaN on one rank stops both, with the same error, naming the world among all ranks' worlds.
    assert [r["error"] for r in ranks] == ["non-finite reward for subtask 'fetch', first in world 11"] * WORLD_SIZE

    # A checkpoint of two ranks is refused by one process, in one line.
    single = Runner(toy_env(TOY_WORLDS // WORLD_SIZE, 3), ppo_learners(toy_factory()), TOY_RUNNER)
    with pytest.raises(CheckpointError, match="saved by 2 processes, this run has 1: .* torchrun --nproc-per-node 2"):
        single.load(str(tmp_path / "checkpoints" / "model_2.pt"))


BOX_LIFT_WORLDS = 4  # in all, 2 a rank
BOX_LIFT_RUNNER = RunnerConfig(num_steps_per_env=6, eval_interval=0, save_interval=0,
                               ppo=PPOConfig(num_mini_batches=2, num_learning_epochs=2, schedule="adaptive"))


def box_lift_runner(num_envs: int, seed: int) -> Runner:
    from symdex.tasks.base import EnvConfig
    from symdex.tasks.box_lift import BoxLiftConfig, BoxLiftEnv

    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=num_envs, seed=seed, episode_length=8)))
    return Runner(env, ppo_learners(equivariant_actor_critic((32, 32), obs_normalization=True)), BOX_LIFT_RUNNER)


def box_lift_worker(rank: int, folder: Path) -> dict:
    runner = box_lift_runner(BOX_LIFT_WORLDS // WORLD_SIZE, rank_seed(3, rank))
    updates = record_updates(runner)
    runner.learn(2)
    return {"updates": updates}


@pytest.mark.slow
def test_two_box_lift_iterations_of_two_gloo_ranks_update_as_one_process(tmp_path):
    ranks = run_ranks(box_lift_worker, tmp_path, timeout=600.0)
    differences = replay_updates(box_lift_runner(BOX_LIFT_WORLDS, 3), [r["updates"] for r in ranks])
    assert len(differences) == 4 and max(differences) < TOLERANCE, differences


TORCHRUN_RANK_1_OF_2 = {"RANK": "1", "LOCAL_RANK": "1", "WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1",
                        "MASTER_PORT": "29500"}


def test_bad_distributed_launches_stop_the_train_cli_in_one_line(tmp_path, capsys, monkeypatch):
    import warp

    from symdex import distill, train
    from symdex.experiment import load_train_config
    from symdex.learning.checkpoint import write_checksummed

    def build_called(*args, **kwargs):
        raise AssertionError("the env was built")

    monkeypatch.setattr(train, "build", build_called)
    monkeypatch.setattr(dist, "init_process_group", build_called)
    config = write_tiny_config(tmp_path, num_envs=4)
    tiny = load_train_config(str(config))
    for world_size in (1, 2):
        write_checksummed(str(tmp_path / f"ranks{world_size}.pt"), {
            "format_version": 1, "metadata": {"train_config": dataclasses.asdict(tiny)}, "world_size": world_size})
    run = ["--config", str(config), "--log-dir", str(tmp_path / "run")]
    torchrun, alone = TORCHRUN_RANK_1_OF_2, {}
    for environ, argv, message in (
            (alone, run + ["--distributed"],
             "--distributed needs the variables torchrun sets for each process (RANK, LOCAL_RANK, WORLD_SIZE, "
             "MASTER_ADDR, MASTER_PORT unset): launch it as torchrun --nproc-per-node N -m symdex.train --distributed"),
            ({"WORLD_SIZE": "2"}, run,
             "started as one of WORLD_SIZE=2 processes (torchrun?) without --distributed: each would run alone into "
             "the same run directory; add --distributed"),
            ({**torchrun, "RANK": "one"}, run + ["--distributed"], "RANK, LOCAL_RANK and WORLD_SIZE must be integers"),
            (torchrun, run + ["--distributed", "--num-envs", "5"],
             "5 worlds (--num-envs) do not split evenly over 2 processes: with --distributed num_envs counts the "
             "worlds of all of them; give a multiple of 2"),
            (torchrun, run + ["--distributed", "--set", "task_config.env.num_envs=3"],
             "3 worlds (task_config.env.num_envs) do not split evenly over 2 processes"),
            (torchrun, run + ["--distributed", "--device", "cuda:1"],
             "--device 'cuda:1': with --distributed each process takes the GPU of its LOCAL_RANK; give cuda (or cpu)"),
            (torchrun, run + ["--distributed", "--device", "cuda"],
             "--device 'cuda', but Warp finds no CUDA device on this machine; use --device cpu"),
            (alone, run + ["--resume", str(tmp_path / "ranks2.pt")],
             "ranks2.pt was saved by 2 processes, this run has 1: each process resumes its own worlds and RNG "
             "streams; resume it with torchrun --nproc-per-node 2 ... --distributed"),
            (torchrun, run + ["--distributed", "--resume", str(tmp_path / "ranks1.pt")],
             "ranks1.pt was saved by 1 process, this run has 2: each process resumes its own worlds and RNG streams; "
             "resume it with one process (no --distributed)")):
        for name in (*TORCHRUN_RANK_1_OF_2, "RANK"):
            monkeypatch.delenv(name, raising=False)
        for name, value in environ.items():
            monkeypatch.setenv(name, value)
        monkeypatch.setattr(warp, "is_cuda_available", lambda: False)
        with pytest.raises(SystemExit) as stop:
            train.main(argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, (argv, err)

    # One GPU a process: rank 1 of a host with one GPU has none.
    monkeypatch.setattr(warp, "is_cuda_available", lambda: True)
    monkeypatch.setattr(warp, "get_cuda_device_count", lambda: 1)
    with pytest.raises(SystemExit):
        train.main(run + ["--distributed", "--device", "cuda"])
    assert "LOCAL_RANK 1 has no GPU of its own: this machine has 1 CUDA devices, so torchrun --nproc-per-node 1 at " \
           "most" in capsys.readouterr().err
    # Distillation runs in one process: under torchrun each would write the same dataset.
    with pytest.raises(SystemExit):
        teacher = Path(__file__).parents[1] / "policies" / "box_lift" / "policy.pt"
        distill.main(["--teacher", str(teacher), "--log-dir", str(tmp_path / "distill")])
    assert "WORLD_SIZE=2 processes (torchrun?) without --distributed: each would run alone into the same run " \
           "directory; symdex.distill runs in one process" in capsys.readouterr().err


def torchrun(*args: str) -> subprocess.Popen:
    """The train CLI in two CPU processes, on a free port."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={WORLD_SIZE}",
               "-m", "symdex.train", "--distributed", "--device", "cpu", *args]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={"GLOO_SOCKET_IFNAME": LOOPBACK, **os.environ})


@pytest.mark.slow
def test_the_train_cli_runs_resumes_and_stops_under_torchrun(tmp_path):
    config = write_tiny_config(tmp_path, max_iterations=2, num_envs=4)
    run = tmp_path / "run"
    out, _ = torchrun("--config", str(config), "--log-dir", str(run)).communicate(timeout=600)
    assert out.count("symdex: tiny (box_lift, symdex)") == 1, out  # rank 0 alone prints
    assert "built 2 worlds on each of 2 processes (cpu)" in out and out.count("evaluation: success") == 1, out
    assert json.loads((run / "run.json").read_text())["num_envs"] == BOX_LIFT_WORLDS
    assert len(list((run / "tensorboard").iterdir())) == 1
    saved = read_checkpoint(str(run / "checkpoints" / "model_2.pt"))
    assert saved["world_size"] == WORLD_SIZE and len(saved["other_ranks"]) == WORLD_SIZE - 1
    assert not torch.equal(saved["env"]["joint_q"], saved["other_ranks"][0]["env"]["joint_q"])  # their own worlds

    out, _ = torchrun("--config", str(config), "--log-dir", str(run), "--resume", "auto",
                      "--max-iterations", "3").communicate(timeout=600)
    assert f"resumed from {run / 'checkpoints' / 'model_2.pt'} at iteration 2" in out, out
    assert (run / "checkpoints" / "model_3.pt").is_file()

    # SIGTERM to torchrun reaches both processes, which stop after the same iteration and save.
    process = torchrun("--config", str(config), "--log-dir", str(run), "--resume", "auto", "--max-iterations", "10000")
    lines = []
    deadline = time.time() + 300
    for line in process.stdout:
        lines.append(line)
        if line.startswith("iter ") or time.time() > deadline:
            break
    os.kill(process.pid, signal.SIGTERM)
    out = "".join(lines) + process.communicate(timeout=300)[0]
    stopped = re.search(r"stopped at iteration (\d+); saved (\S+)", out)
    assert stopped, out
    assert read_checkpoint(stopped.group(2))["iteration"] == int(stopped.group(1)) > 3
