"""Typed configuration: dataclasses filled from TOML files in configs/, strictly.

An unknown key, a wrong type or a missing file is an error that names the file and the key: a
typo in a config must never silently fall back to a default.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

CONFIG_ROOT = Path(__file__).resolve().parents[1] / "configs"

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration file or value is malformed."""


def _convert(value: Any, annotation: Any, where: str, default: Any = None) -> Any:
    if annotation is Any:  # checked later against the dataclass it is meant for
        return value
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return from_dict(annotation, value, where, default if isinstance(default, annotation) else None)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(annotation)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(value, option, where)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError("; ".join(errors))
    if origin is typing.Literal:
        choices = typing.get_args(annotation)
        if value not in choices:
            raise ConfigError(f"{where}: expected one of {list(choices)}, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (dict, collections.abc.Mapping):
        key_type, value_type = typing.get_args(annotation)
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return {_convert(k, key_type, where): _convert(v, value_type, f"{where}.{k}") for k, v in value.items()}
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation in (int, str, bool):
        if type(value) is not annotation:
            raise ConfigError(f"{where}: expected {annotation.__name__}, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {annotation!r}")


def _field_default(field: dataclasses.Field) -> Any:
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None if field.default is dataclasses.MISSING else field.default


def from_dict(cls: type[T], data: dict[str, Any], where: str = "config", base: T | None = None) -> T:
    """``cls`` from a table: keys it leaves out keep ``base``'s values, or else the field defaults. A
    nested table starts from its field's default, so a task whose config defaults its ``env``
    differently (the four-arm task's friction cone) keeps those defaults under a partial [env] table."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; valid keys are {sorted(fields)}")
    values = {} if base is None else {name: getattr(base, name) for name in fields}
    for name, value in data.items():
        default = getattr(base, name) if base is not None else _field_default(fields[name])
        values[name] = _convert(value, hints[name], f"{where}.{name}", default)
    try:
        return cls(**values)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{where}: {error}") from error


def read_toml(name_or_path: str | Path) -> tuple[Path, dict[str, Any]]:
    """The file ``name_or_path`` names (a path, or a name under configs/ without the .toml) and its
    tables."""
    file = Path(name_or_path)
    if not file.suffix:
        file = CONFIG_ROOT / f"{name_or_path}.toml"
    if not file.is_file():
        available = sorted(p.stem for p in CONFIG_ROOT.glob("*.toml"))
        raise ConfigError(f"config {str(name_or_path)!r} not found at {file}; available in configs/: {available}")
    try:
        text = file.read_bytes().decode("utf-8")
    except OSError as error:
        raise ConfigError(f"{file}: cannot be read: {error.strerror}") from error
    except UnicodeDecodeError as error:
        raise ConfigError(f"{file}: not UTF-8 text (byte {error.start} is {error.object[error.start]:#04x}); "
                          "TOML files are UTF-8") from error
    try:
        return file, tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{file}: not valid TOML: {error}") from error


def load(cls: type[T], name_or_path: str | Path) -> T:
    """Read a config file (see ``read_toml``) into ``cls``."""
    file, data = read_toml(name_or_path)
    return from_dict(cls, data, str(file))
