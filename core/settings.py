"""Typed, frozen configuration objects read from TOML.

A schema is a frozen dataclass; each field may carry ``metadata`` with ``range=(lo, hi)``
(inclusive) or ``choices=(...)``. ``from_toml`` walks the table recursively, so nested
dataclasses are sub-tables and ``dict[str, Dataclass]`` fields are tables of tables. Unknown
keys, wrong types and out-of-range values raise :class:`ConfigError` naming file and key.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from headsync.core.errors import InputError

T = TypeVar("T")


class ConfigError(InputError):
    """A configuration file or value is invalid; the message names file, key and rule."""


def field(default: Any = dataclasses.MISSING, *, range: tuple | None = None,
          choices: tuple | None = None, doc: str = "", default_factory: Any = dataclasses.MISSING
          ) -> Any:
    """A dataclass field with validation metadata (``range`` inclusive, or ``choices``)."""
    meta = {"range": range, "choices": choices, "doc": doc}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):  # a dataclass type, never an instance
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        val_tp = args[1]
        return types.MappingProxyType(
            {k: _convert(v, val_tp, f"{where}.{k}") for k, v in value.items()})
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected an array, got {type(value).__name__}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in
                         enumerate(zip(value, args, strict=True)))
        return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {_type_name(tp)}")


def _build(cls: type[T], table: dict, where: str) -> T:
    hints = typing.get_type_hints(cls)
    # cast: T is any dataclass type here, which the TypeVar cannot say without typeshed's
    # private DataclassInstance.
    fields = {f.name: f for f in dataclasses.fields(typing.cast(Any, cls))}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown key {prefix}{unknown[0]} (allowed: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        key = f"{where}.{name}" if where else name
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"missing key {key}")
            continue
        value = _convert(table[name], hints[name], key)
        _check(value, f, key)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where or 'config'}: {exc}") from exc


def _check(value: Any, f: dataclasses.Field, key: str) -> None:
    rng, choices = f.metadata.get("range"), f.metadata.get("choices")
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if rng is not None and isinstance(v, int | float) and not rng[0] <= v <= rng[1]:
            raise ConfigError(f"{key} = {v!r} is out of range [{rng[0]}, {rng[1]}]")
        if choices is not None and v not in choices:
            raise ConfigError(f"{key} = {v!r} is not one of {', '.join(map(repr, choices))}")


def from_dict(cls: type[T], table: dict, source: str = "<dict>") -> T:
    """Build ``cls`` from a plain dict, raising :class:`ConfigError` prefixed with ``source``."""
    try:
        return _build(cls, table, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_toml(path: str | Path) -> dict:
    """Read a TOML file, turning I/O and syntax errors into :class:`ConfigError`."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at "
                          f"offset {exc.start}); TOML files must be UTF-8") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def merge(base: dict, override: dict) -> dict:
    """Deep-merge ``override`` onto ``base`` (tables merge, other values replace)."""
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def to_dict(obj: Any) -> Any:
    """A plain-data view of a config object, for printing and JSON."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict | types.MappingProxyType):
        return {k: to_dict(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return [to_dict(v) for v in obj]
    return obj
