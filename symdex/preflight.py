"""Checks the CLIs run before they build a simulation.

A build takes seconds (minutes on an empty kernel cache); a wrong device, an unusable run
directory or a checkpoint of other networks found after it costs that time and ends in a
traceback. These checks read only the command line, the file system and a checkpoint's payload,
and raise ``UsageError`` with one line that says what to change; ``announce_kernel_builds`` says
when the build ahead will be slow.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class UsageError(ValueError):
    """The command line asks for something that cannot work; the message says what instead."""


def task_names() -> list[str]:
    """The tasks' names: the task packages under symdex/tasks/, found without importing them (which
    loads Newton, Warp and torch: seconds), so that a misspelt task is refused at once."""
    import importlib.util

    folder = Path(importlib.util.find_spec("symdex.tasks").submodule_search_locations[0])
    return sorted(path.name for path in folder.iterdir() if (path / "__init__.py").is_file())


def check_device(device: str, origin: str) -> None:
    """``device`` is one Warp can run on; ``origin`` says where it came from (``--device``, a config)."""
    import warp as wp

    if device.startswith("cuda") and not wp.is_cuda_available():
        raise UsageError(f"{origin} {device!r}, but Warp finds no CUDA device on this machine; use --device cpu")
    try:
        wp.get_device(device)
    except ValueError as error:
        devices = [str(d) for d in wp.get_devices()]
        raise UsageError(f"{origin} {device!r}: {error}; this machine has {devices}") from error


TORCHRUN_VARIABLES = ("RANK", "LOCAL_RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


@dataclass(frozen=True)
class Launch:
    """This process's place among torchrun's: rank ``rank`` of ``world_size``, GPU ``local_rank`` of its host."""

    rank: int
    local_rank: int
    world_size: int


def check_launch(distributed: bool, environ: Mapping[str, str], program: str = "symdex.train") -> Launch | None:
    """The launch ``--distributed`` asks for, from torchrun's variables in ``environ``; None for one
    process. ``program`` names a CLI without ``--distributed`` in the message for a torchrun launch."""
    world = environ.get("WORLD_SIZE", "1")
    if not distributed:
        if world != "1":
            fix = "add --distributed" if program == "symdex.train" else f"{program} runs in one process"
            raise UsageError(f"started as one of WORLD_SIZE={world} processes (torchrun?) without --distributed: "
                             f"each would run alone into the same run directory; {fix}")
        return None
    missing = [name for name in TORCHRUN_VARIABLES if name not in environ]
    if missing:
        raise UsageError(f"--distributed needs the variables torchrun sets for each process ({', '.join(missing)} "
                         f"unset): launch it as torchrun --nproc-per-node N -m {program} --distributed ...")
    try:
        return Launch(int(environ["RANK"]), int(environ["LOCAL_RANK"]), int(environ["WORLD_SIZE"]))
    except ValueError:
        values = ", ".join(f"{name}={environ[name]!r}" for name in TORCHRUN_VARIABLES[:3])
        raise UsageError(f"--distributed: RANK, LOCAL_RANK and WORLD_SIZE must be integers, got {values}") from None


def launch_device(device: str | None, origin: str, launch: Launch) -> str:
    """The device of this process of a distributed launch: the CPU, or the GPU of its LOCAL_RANK."""
    if device is None or device == "cpu":
        return "cpu"
    if device != "cuda":
        raise UsageError(f"{origin} {device!r}: with --distributed each process takes the GPU of its LOCAL_RANK; "
                         "give cuda (or cpu)")
    import torch.distributed
    import warp as wp

    if not wp.is_cuda_available():
        raise UsageError(f"{origin} {device!r}, but Warp finds no CUDA device on this machine; use --device cpu")
    count = wp.get_cuda_device_count()
    if launch.local_rank >= count:
        raise UsageError(f"LOCAL_RANK {launch.local_rank} has no GPU of its own: this machine has {count} CUDA "
                         f"devices, so torchrun --nproc-per-node {count} at most")
    if not torch.distributed.is_nccl_available():
        raise UsageError("--distributed on CUDA needs NCCL, which this torch was built without; on the CPU it uses "
                         "gloo")
    return f"cuda:{launch.local_rank}"


def check_worlds_split(num_envs: int, launch: Launch, origin: str) -> None:
    """The run's worlds (``num_envs`` in all) split evenly over the launch's processes."""
    if num_envs % launch.world_size:
        raise UsageError(f"{num_envs} worlds ({origin}) do not split evenly over {launch.world_size} processes: "
                         "with --distributed num_envs counts the worlds of all of them; give a multiple of "
                         f"{launch.world_size}")


def check_checkpoint_world_size(state: Mapping[str, Any], launch: Launch | None, path: str) -> None:
    """A checkpoint resumes only in as many processes as saved it: each resumes its own worlds and RNG streams."""
    saved, here = int(state.get("world_size", 1)), 1 if launch is None else launch.world_size
    if saved != here:
        how = "one process (no --distributed)" if saved == 1 else f"torchrun --nproc-per-node {saved} ... --distributed"
        raise UsageError(f"{path} was saved by {saved} process{'es' if saved > 1 else ''}, this run has {here}: "
                         f"each process resumes its own worlds and RNG streams; resume it with {how}")


def check_writable_dir(path: Path, flag: str) -> None:
    """``path`` exists as a writable folder or can be made one (its first existing ancestor is)."""
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"{flag} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: {existing} is not writable")


def check_output_file(path: Path, flag: str) -> None:
    """A file can be written at ``path``: it is no folder, and its folder is or can be made one."""
    if path.is_dir():
        raise UsageError(f"{flag} {path} is a folder; name the file to write")
    check_writable_dir(path.parent, flag)


def check_host(host: str) -> None:
    """This machine can serve on ``host`` (a name or address of one of its interfaces)."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)[0]
        with socket.socket(family, kind, proto) as probe:
            probe.bind(address)
    except OSError as error:  # socket.gaierror too: a name that does not resolve
        raise UsageError(f"--host {host!r}: this machine cannot serve there ({error.strerror or error}); give one "
                         "of its addresses, 127.0.0.1 for itself alone or 0.0.0.0 for every interface") from None


def is_loopback(host: str) -> bool:
    """Whether only this machine reaches a server on ``host``."""
    try:
        addresses = {info[4][0] for info in socket.getaddrinfo(host, 0)}
    except OSError:
        return False
    return all(ipaddress.ip_address(address.split("%")[0]).is_loopback for address in addresses)


# Settings that make a checkpoint's networks other networks: another algorithm or architecture does
# not load (or, for the activation, loads and computes something else). init_std only starts a run.
NETWORK_SETTINGS = ("hidden_dims", "activation", "obs_normalization")


def check_networks(saved_config: dict[str, Any] | None, cfg, path: str, this: str = "this run") -> None:
    """Refuse a checkpoint whose saved TrainConfig (``metadata["train_config"]`` or a policy file's)
    names other networks than ``cfg``; ``this`` names ``cfg`` in the message. Without a saved
    config there is nothing to compare: the load itself says that the networks differ."""
    if not saved_config:
        return
    differences = []
    if saved_config.get("algo", cfg.algo) != cfg.algo:
        differences.append(f"--algo {saved_config['algo']}, {this} is {cfg.algo}")
    saved_model, model = saved_config.get("model") or {}, _plain(dataclasses.asdict(cfg.model))
    for key in NETWORK_SETTINGS:
        if key in saved_model and _plain(saved_model[key]) != model[key]:
            differences.append(f"model.{key} {_plain(saved_model[key])}, {this} has {model[key]}")
    if differences:
        raise UsageError(f"{path} was trained with {'; '.join(differences)}")


def _plain(value: Any) -> Any:
    return json.loads(json.dumps(value))  # tuples as lists, as in a config file


def announce_kernel_builds() -> None:
    """Warp compiles a module's kernels when first used and caches them per Warp version: on an empty
    cache a first start is silent for a minute or more, which reads as a hang."""
    import warp as wp

    wp.init()
    cache = Path(wp.config.kernel_cache_dir)
    if not any(cache.glob("wp_symdex.*")):
        print(f"symdex: Warp {wp.config.version} has none of symdex's kernels cached ({cache}): compiling them, "
              "once, adds a minute or two on the CPU to the build and the first steps", flush=True)
