"""Checkpoint files: checksummed and written atomically, the RNG states they restore, and the
one-line reasons a saved network or config does not fit a run.

Every file symdex saves for later (runner checkpoints, policy and student files, distillation
shards) is ``write_checksummed``'s container: a header naming the format and the sha256 of the
torch-saved payload, so a truncated or modified file is refused by ``read_checkpoint`` before
anything is unpickled.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import random
import tempfile
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

MAGIC = b"SYMDEX-CHECKPOINT v1\n"


class CheckpointError(RuntimeError):
    """A checkpoint file is unreadable, corrupt, or does not fit this run."""


class ResumeNote(UserWarning):
    """What a checkpoint's load lets through and says so: a setting changed on request, one added since,
    a config the file does not hold (the train CLI prints these as lines of its log)."""


def write_checksummed(path: str, payload: dict[str, Any]) -> None:
    """Write ``payload`` (torch-saved) behind a header with its sha256, atomically: a temporary
    file in the same folder, then ``os.replace``, so a crash never leaves a half-written file."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n" + data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def read_checkpoint(path: str) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as err:
        raise CheckpointError(f"cannot read checkpoint {path}: {err}") from err
    header_end = len(MAGIC) + 65  # sha256 hex digest and newline
    if not raw.startswith(MAGIC) or len(raw) < header_end:
        raise CheckpointError(f"{path} is not a SYMDEX checkpoint (bad header)")
    digest, data = raw[len(MAGIC) : header_end - 1], raw[header_end:]
    if hashlib.sha256(data).hexdigest().encode() != digest:
        raise CheckpointError(f"{path} is corrupt: checksum mismatch (truncated or modified file)")
    try:
        # CPU first: RNG states must stay CPU tensors; model/optimiser loads move tensors to their devices.
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as err:  # the checksum matched, so this is a foreign or version-incompatible payload
        raise CheckpointError(f"{path}: payload does not unpickle: {err}") from err
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: payload is a {type(state).__name__}, not a checkpoint dict")
    return state


def rng_state() -> dict[str, Any]:
    """The torch, CUDA, NumPy and Python RNG states, as a checkpoint keeps them."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached],
        "python": random.getstate(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    # A checkpoint moved between CPU-only and CUDA machines cannot resume bitwise anyway; keep going.
    if state["cuda"] is not None and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    random.setstate(state["python"])


def network_mismatch(saved: Mapping[str, Any], module: torch.nn.Module) -> str | None:
    """How a saved state dict differs from ``module``'s, in one line (None: the keys and shapes fit);
    torch's own error lists every tensor, dozens of lines for a network of another size."""
    own = module.state_dict()
    missing = [key for key in own if key not in saved]
    unexpected = [key for key in saved if key not in own]
    reshaped = [key for key in own if key in saved and isinstance(saved[key], torch.Tensor)
                and saved[key].shape != own[key].shape]
    parts = []
    if reshaped:
        key = reshaped[0]
        parts.append(f"{len(reshaped)} tensors of other shapes (e.g. {key} saved {list(saved[key].shape)}, "
                     f"here {list(own[key].shape)})")
    if missing:
        parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
    return " and ".join(parts) or None


def check_config(path: str, what: str, saved: dict[str, Any], config: Any, skip: frozenset[str],
                 allow_change: bool, retired: Mapping[str, Any] | None = None) -> None:
    """Warn of settings added since ``saved``; refuse (or, allowed, warn of) other differences.

    ``retired``: dotted settings the code no longer has, each with the value it now fixes. A saved
    config that set one to that value fits; one that set another value is refused by name, whatever
    ``allow_change`` says, as this run cannot honour it.
    """
    saved = _without_retired(path, what, saved, retired or {})
    added = _added_settings(saved, config)
    if added:
        warnings.warn(f"{path} was saved before the {what} settings {added} existed; they take this run's "
                      "values", ResumeNote, stacklevel=3)
    differences = _differences(saved, dataclasses.asdict(config), skip=skip | frozenset(added))
    if differences and not allow_change:
        raise CheckpointError(f"{path}: {what} differs in {differences} (allow_config_change=True accepts)")
    if differences:
        warnings.warn(f"{path}: resuming with this run's {what} {differences}", ResumeNote, stacklevel=3)


def _without_retired(path: str, what: str, saved: dict[str, Any], retired: Mapping[str, Any]) -> dict[str, Any]:
    saved = _copy_tables(saved)
    for dotted, fixed in retired.items():
        *tables, name = dotted.split(".")
        table = saved
        for key in tables:
            table = table.get(key) if isinstance(table, dict) else None
        if not isinstance(table, dict) or name not in table:
            continue
        value = table.pop(name)
        if value != fixed:
            raise CheckpointError(f"{path}: its {what} sets {dotted} = {value!r}, which is no longer a setting "
                                  f"(fixed at {fixed!r}): this code cannot resume it")
    return saved


def _copy_tables(table: dict[str, Any]) -> dict[str, Any]:
    return {key: _copy_tables(value) if isinstance(value, dict) else value for key, value in table.items()}


def _added_settings(saved: dict[str, Any], config: Any, prefix: str = "") -> list[str]:
    """Fields of the ``config`` dataclass (nested ones included) that a saved config lacks: settings
    added to the code since it was saved. Mapping-valued fields hold data, not settings: their keys
    are compared as values."""
    added = []
    for field_ in dataclasses.fields(config):
        name, value = f"{prefix}{field_.name}", getattr(config, field_.name)
        if field_.name not in saved:
            added.append(name)
        elif dataclasses.is_dataclass(value) and isinstance(saved[field_.name], dict):
            added += _added_settings(saved[field_.name], value, f"{name}.")
    return added


def _differences(saved: Any, current: Any, prefix: str = "", skip: frozenset[str] = frozenset()) -> list[str]:
    """Settings that differ, as "path: saved ..., now ..."; paths in ``skip`` are not compared."""
    if prefix[:-1] in skip:
        return []
    if isinstance(saved, dict) and isinstance(current, dict):
        keys = sorted(set(saved) | set(current))
        return [d for key in keys for d in _differences(saved.get(key), current.get(key), f"{prefix}{key}.", skip)]
    return [] if saved == current else [f"{prefix[:-1]}: saved {saved!r}, now {current!r}"]
