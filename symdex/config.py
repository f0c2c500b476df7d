"""Typed configuration: dataclasses filled from TOML files in configs/, strictly.

An unknown key, a wrong type or a missing file is an error that names the file and the key: a
typo in a config must never silently fall back to a default.

A number's allowed range is declared once, on its field: ``physics_dt: PositiveFloat`` or
``ema_alpha: Annotated[float, Range(0, 1, low_open=True)]`` (on a tuple's elements or a table's
values too: ``tuple[PositiveFloat, PositiveFloat]``, ``dict[str, NonNegativeFloat]``), and a
(low, high) range's order as ``Interval`` (``PositiveInterval``: both ends > 0 as well). ``from_dict``
refuses a value outside it with its key path and the range; a dataclass that derives from
``Checked`` refuses it when made in code as well (its own ``__post_init__``, for checks across
fields, runs after).
"""

from __future__ import annotations

import collections.abc
import dataclasses
import functools
import tomllib
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, TypeVar

CONFIG_ROOT = Path(__file__).resolve().parents[1] / "configs"

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration file or value is malformed."""


@dataclasses.dataclass(frozen=True)
class Range:
    """The numbers a field allows, from ``low`` to ``high`` (None: unbounded), each end included
    unless it is open."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def __contains__(self, value: float) -> bool:
        above_low = self.low is None or (value > self.low if self.low_open else value >= self.low)
        below_high = self.high is None or (value < self.high if self.high_open else value <= self.high)
        return above_low and below_high  # NaN is in no range: both comparisons fail

    def __str__(self) -> str:
        if self.high is None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        if self.low is None:
            return f"{'<' if self.high_open else '<='} {self.high:g}"
        return f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"


def above(low: float) -> Range:
    return Range(low, low_open=True)


def at_least(low: float) -> Range:
    return Range(low)


def below(high: float) -> Range:
    return Range(high=high, high_open=True)


def between(low: float, high: float) -> Range:
    return Range(low, high)


class Ascending:
    """A (low, high) pair whose low end is not above its high end: a randomisation range written the
    wrong way round would otherwise be drawn from as given (the curriculum's clip to [low, high]
    then returns one end for every draw)."""

    def __str__(self) -> str:
        return "(low, high) with low <= high"


PositiveFloat = Annotated[float, above(0)]
NonNegativeFloat = Annotated[float, at_least(0)]
Probability = Annotated[float, between(0, 1)]
Cosine = Annotated[float, between(-1, 1)]
PositiveInt = Annotated[int, at_least(1)]
NonNegativeInt = Annotated[int, at_least(0)]
Interval = Annotated[tuple[float, float], Ascending()]
PositiveInterval = Annotated[tuple[PositiveFloat, PositiveFloat], Ascending()]
NonNegativeInterval = Annotated[tuple[NonNegativeFloat, NonNegativeFloat], Ascending()]


def _range_errors(value: Any, annotation: Any, where: str) -> Iterator[str]:
    """A line for each number in ``value`` outside the range ``annotation`` declares for it."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Annotated:
        # A float field made in code may hold an int (physics_dt=0); bools are ints to Python, not numbers here.
        kinds = {int: (int,), float: (int, float)}.get(args[0], ())
        is_number = isinstance(value, kinds) and not isinstance(value, bool)
        for allowed in args[1:]:
            if isinstance(allowed, Range) and is_number and value not in allowed:
                yield f"{where} must be {allowed}, got {value!r}"
            if isinstance(allowed, Ascending) and isinstance(value, tuple) and not value[0] <= value[1]:
                yield f"{where} must be {allowed}, got {value!r}"
        yield from _range_errors(value, args[0], where)
    elif origin in (typing.Union, types.UnionType):
        for option in args:  # each looks only at values of its own kind
            yield from _range_errors(value, option, where)
    elif origin is tuple and isinstance(value, tuple):
        element_types = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else args
        for i, (element, element_type) in enumerate(zip(value, element_types)):
            yield from _range_errors(element, element_type, f"{where}[{i}]")
    elif origin in (dict, collections.abc.Mapping) and isinstance(value, collections.abc.Mapping):
        for key, element in value.items():
            yield from _range_errors(element, args[1], f"{where}.{key}")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def check_ranges(instance: Any) -> None:
    """Raise ``ValueError`` (one line: class, field, range) if a field of the dataclass ``instance``
    lies outside its declared range."""
    hints = _hints(type(instance))
    for field in dataclasses.fields(instance):
        error = next(_range_errors(getattr(instance, field.name), hints[field.name],
                                   f"{type(instance).__name__}.{field.name}"), None)
        if error is not None:
            raise ValueError(error)


class Checked:
    """Base of the config dataclasses: making one checks the ranges its fields declare, before the
    class's own ``__post_init__`` (if it has one) runs."""

    def __post_init__(self) -> None:
        check_ranges(self)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("__post_init__")
        if own is not None:
            @functools.wraps(own)
            def post_init(self) -> None:
                check_ranges(self)
                own(self)

            cls.__post_init__ = post_init


def _convert(value: Any, annotation: Any, where: str, default: Any = None) -> Any:
    if annotation is Any:  # checked later against the dataclass it is meant for
        return value
    origin = typing.get_origin(annotation)
    if origin is Annotated:  # its range is checked on the converted value
        return _convert(value, typing.get_args(annotation)[0], where, default)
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
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; valid keys are {sorted(fields)}")
    values = {} if base is None else {name: getattr(base, name) for name in fields}
    for name, value in data.items():
        default = getattr(base, name) if base is not None else _field_default(fields[name])
        values[name] = _convert(value, hints[name], f"{where}.{name}", default)
        error = next(_range_errors(values[name], hints[name], f"{where}.{name}"), None)
        if error is not None:
            raise ConfigError(error)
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
