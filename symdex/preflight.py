"""Checks the CLIs run before they build a simulation.

A build takes seconds (minutes on an empty kernel cache); a wrong device, an unusable run
directory or a checkpoint of other networks found after it costs that time and ends in a
traceback. These checks read only the command line, the file system and a checkpoint's payload,
and raise ``UsageError`` with one line that says what to change; ``announce_kernel_builds`` says
when the build ahead will be slow.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any


class UsageError(ValueError):
    """The command line asks for something that cannot work; the message says what instead."""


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


def check_writable_dir(path: Path, flag: str) -> None:
    """``path`` exists as a writable folder or can be made one (its first existing ancestor is)."""
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"{flag} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: {existing} is not writable")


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
