"""The composition root: a training config, and the task env and runner it describes.

``TrainConfig`` (a TOML file of configs/, with ``--set`` overrides) names the task, the algorithm
(``symdex.algorithms.ALGOS``: an env adapter, networks and learners) and their settings; ``build``
makes the task env and the algorithm's runner from it. Every entry point builds through here:
the CLIs (``symdex.train``, ``eval``, ``distill``, ``bench``, ``dashboard``) parse their arguments
and call it, and policy and student files (``symdex.policy``, ``symdex.student``) rebuild their
env and networks with it.

The package's heavy modules (torch, Warp, the tasks) are imported where a function needs them:
a CLI reads and refuses its arguments in a fraction of a second, before they load.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import json
import logging
import re
import signal
import subprocess
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .algorithms import ALGOS
from .config import Checked, ConfigError, NonNegativeInt, PositiveFloat, PositiveInt, from_dict, read_toml

ALGORITHMS = tuple(ALGOS)


@dataclass(frozen=True)
class ModelConfig(Checked):
    hidden_dims: tuple[PositiveInt, ...] = (256, 256, 256)
    activation: str = "elu"
    # Symmetrised statistics keep the networks exactly equivariant (the release runs without).
    obs_normalization: bool = True
    init_std: PositiveFloat = 1.0  # the Gaussian policy's initial standard deviation (in action units, |a| <= 1)


@dataclass(frozen=True)
class TrainConfig(Checked):
    name: str = "box_lift"
    description: str = ""
    task: str = "box_lift"
    algo: Literal[ALGORITHMS] = "symdex"  # see symdex.algorithms
    # A run of none would still evaluate and export over its run's policy.
    max_iterations: PositiveInt = 1500
    log_dir: str = "runs"
    torch_threads: NonNegativeInt = 0  # 0: leave torch's default
    model: ModelConfig = field(default_factory=ModelConfig)
    runner: dict[str, Any] = field(default_factory=dict)  # RunnerConfig fields
    task_config: dict[str, Any] = field(default_factory=dict)  # the task's config dataclass fields


def load_train_config(name_or_path: str, settings: list[str] | tuple[str, ...] = ()) -> TrainConfig:
    """A config from configs/ (or a .toml path), with ``settings`` (``--set``) applied on top."""
    path, data = read_toml(name_or_path)
    apply_settings(data, settings)
    for table in ("runner", "task_config"):
        if table in data and not isinstance(data[table], dict):
            raise ConfigError(f"{path}{' with --set' if settings else ''}: [{table}] must be a table")
    return from_dict(TrainConfig, data, str(path))


BARE_WORD = re.compile(r"[A-Za-z_][\w.:/-]*")  # a string --set may give unquoted: cuda:0, runs/x


def apply_settings(data: dict[str, Any], settings: list[str] | tuple[str, ...]) -> None:
    """Write ``dotted.key=value`` settings into a config's tables. A value is read as TOML (``true``,
    ``3e-4``, ``[256, 256]``); a bare word that is not TOML is kept as a string (``device=cuda``).
    Keys and types are checked where the tables become dataclasses, as for the file's own settings."""
    for setting in settings:
        key, equals, text = setting.partition("=")
        names = key.strip().split(".")
        if not equals or not all(names):
            raise ConfigError(f"--set {setting!r}: expected KEY=VALUE, e.g. task_config.rewards.box_rotation=2.0")
        text = text.strip()
        try:
            value = tomllib.loads(f"value = {text}")["value"]
        except tomllib.TOMLDecodeError as error:
            if not BARE_WORD.fullmatch(text):
                raise ConfigError(f"--set {setting!r}: the value is neither TOML nor a bare word ({error})") from error
            value = text
        if isinstance(value, dict):
            raise ConfigError(f"--set {setting!r}: a table would replace all of {key.strip()}; set its keys one by one")
        table = data
        for depth, name in enumerate(names[:-1]):
            table = table.setdefault(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"--set {setting!r}: {'.'.join(names[:depth + 1])} is a value, not a table")
        table[names[-1]] = value


def build(cfg: TrainConfig, num_envs: int | None, device: str | None, seed: int | None, orbit: bool = False,
          launch=None):
    """The task env and the runner a config describes, with the command line's overrides applied;
    the runner drives the env through the algorithm's adapter (``runner.env``, whose streams the
    runner's learners train). ``orbit`` pairs the worlds as mirror images (for viewing a policy,
    see EnvConfig.orbit). With a ``preflight.Launch`` (under torch.distributed), this process's
    share of the worlds, from its own seed (``distributed.rank_seed``)."""
    env_class, task_config, runner_config = resolve_configs(cfg, num_envs, device, seed, orbit)
    if launch is not None:
        task_config = rank_task_config(task_config, launch)
    env = env_class(task_config)
    return env, algorithm_runner(cfg.algo, env, cfg.model, runner_config)


def rank_task_config(task_config, launch, origin: str = "task_config.env.num_envs"):
    """The task config of one process of ``launch``: num_envs / world size worlds (num_envs counts
    all processes' worlds, so a config trains alike on any number of them) and the rank's seed.
    ``origin`` names where num_envs came from, for the ``UsageError`` if it does not split."""
    from .learning.distributed import rank_seed
    from .preflight import check_worlds_split

    env = task_config.env
    check_worlds_split(env.num_envs, launch, origin)
    return dataclasses.replace(task_config, env=dataclasses.replace(
        env, num_envs=env.num_envs // launch.world_size, seed=rank_seed(env.seed, launch.rank)))


def resolve_configs(cfg: TrainConfig, num_envs: int | None, device: str | None, seed: int | None,
                    orbit: bool = False):
    """The env class, task config and runner config ``build`` builds from (no simulation yet)."""
    from .learning.runner import RunnerConfig
    from .tasks import task_classes

    env_class, task_config_class = task_classes(cfg.task)
    task_data = json.loads(json.dumps(cfg.task_config))
    env_data = task_data.setdefault("env", {})
    for key, value in (("num_envs", num_envs), ("device", device), ("seed", seed), ("orbit", orbit or None)):
        if value is not None:
            env_data[key] = value
    task_config = from_dict(task_config_class, task_data, f"{cfg.name}.task_config")
    runner_data = dict(cfg.runner)
    if seed is not None:
        runner_data["seed"] = seed
    runner_config = from_dict(RunnerConfig, runner_data, f"{cfg.name}.runner")
    return env_class, task_config, runner_config


def algorithm_runner(name: str, env, model: ModelConfig, runner_config):
    """The runner of algorithm ``name`` (``symdex.algorithms.ALGOS``) on a task env: its adapter
    over the env, its learners on its networks, its PPO overrides on top of ``runner_config``'s."""
    from .learning import adapters
    from .learning.models import equivariant_actor_critic, mlp_actor_critic
    from .learning.runner import Runner

    algo = ALGOS[name]
    if algo.ppo:
        runner_config = dataclasses.replace(
            runner_config, ppo=dataclasses.replace(runner_config.ppo, **algo.ppo),
            subtask_ppo={key: dataclasses.replace(ppo, **algo.ppo) for key, ppo in runner_config.subtask_ppo.items()})
    if algo.networks == "equivariant":
        networks = equivariant_actor_critic(model.hidden_dims, model.activation, model.obs_normalization,
                                            model.init_std)
    else:
        networks = mlp_actor_critic(model.hidden_dims, model.activation, model.init_std)
    module, _, function = algo.learners.partition(":")
    learners = getattr(importlib.import_module(module), function)(networks)
    return Runner(getattr(adapters, algo.adapter)(env), learners, runner_config)


def export_policies(runner, out_dir: Path) -> list[Path]:
    """Each stream's deterministic policy (a subtask's, or a baseline's, see symdex.learning.adapters)
    as ONNX (and TorchScript), from its plain network."""
    import torch

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    # The exporter logs, for every export, that torchvision (whose ops it would register) is not
    # installed, and torch.export warns of its own deprecations: noise at the end of a run, about
    # nothing the run can change. Only this export's are silenced; errors still show.
    onnx_logger = logging.getLogger("torch.onnx")
    level = onnx_logger.level
    onnx_logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            for spec in runner.env.subtasks:
                actor = runner.algorithms[spec.name].actor
                plain = actor.to_plain() if hasattr(actor, "to_plain") else copy.deepcopy(actor.mlp)
                plain = plain.cpu().eval()
                example = torch.zeros(2, spec.obs_dim)
                onnx_path = out_dir / f"{spec.name}.onnx"
                torch.onnx.export(plain, (example,), str(onnx_path), input_names=["obs"], output_names=["action"],
                                  dynamic_shapes=({0: torch.export.Dim("batch")},), verbose=False)
                torch.jit.trace(plain, example).save(str(out_dir / f"{spec.name}.pt"))
                written.append(onnx_path)
    finally:
        onnx_logger.setLevel(level)
    return written


class StopRequest:
    """SIGTERM/SIGINT finish the running iteration, then the run saves a checkpoint and exports.

    Time-limited jobs (a GPU lease, a cluster slot) end with SIGTERM: without this the work since
    the last periodic checkpoint would be lost. A runner callback: it raises ``Stop`` after the
    iteration in which a signal came.
    """

    class Stop(Exception):
        pass

    def __init__(self) -> None:
        self.requested = False
        self._previous = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGTERM, signal.SIGINT)}

    def _handle(self, signum, frame) -> None:
        if self.requested:  # a second signal: stop at once
            signal.default_int_handler(signum, frame)
        self.requested = True
        print(f"\nsymdex: {signal.Signals(signum).name} received, stopping after this iteration", flush=True)

    def __call__(self, iteration: int, metrics: dict[str, float]) -> None:
        from .learning.distributed import any_rank

        # Under torch.distributed the processes stop together, after the same iteration, whichever got the signal.
        if any_rank(self.requested):
            raise StopRequest.Stop

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def git_commit() -> str:
    """The checkout's commit (with ``+changes`` when the tree differs from it), or "unknown"."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                                text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+changes" if dirty else "")


def config_device(cfg: TrainConfig) -> str | None:
    """The device a config (or --set) names for its env, if any (the env's default is the CPU)."""
    env = cfg.task_config.get("env")
    device = env.get("device") if isinstance(env, dict) else None
    return device if isinstance(device, str) else None
