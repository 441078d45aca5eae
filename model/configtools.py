"""Frozen-dataclass configs loaded from TOML, with errors that name the file, section and key.

Every config field declares its documentation in ``field(metadata={"doc": "..."})``: one line
giving the unit and the default. ``from_mapping`` checks types and unknown keys; nothing here
reads the environment or any global.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value is missing, unknown, of the wrong type or out of range; says where."""


def doc(text: str) -> dict:
    """Field metadata holding the one-line doc (unit and default)."""
    return {"doc": text}


def load_toml(path: str | Path) -> dict:
    """Read a TOML file into a dict; ConfigError naming the file on a syntax error."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        return value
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
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(args, value)))
    if origin is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], where)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return from_mapping(tp, value, where)
    raise ConfigError(f"{where}: unsupported config type {tp!r}")


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str = "config") -> T:
    """Build the frozen dataclass ``cls`` from ``data``; unknown keys and bad types raise ConfigError.

    ``where`` names the place for error messages, e.g. ``"run.toml [model]"``. A dataclass may
    define ``validate(self) -> None`` raising ConfigError for range checks; it is called here.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], f"{where}.{f.name}")
    try:  # a dataclass that checks itself on construction (__post_init__) gets the place too
        obj = cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    check = getattr(obj, "validate", None)
    if callable(check):
        try:
            check()
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return obj


def to_mapping(obj: Any) -> dict:
    """The inverse of from_mapping: a plain dict (tuples as lists) suitable for TOML/JSON."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            v = to_mapping(v)
        elif isinstance(v, tuple):
            v = list(v)
        if v is not None:
            out[f.name] = v
    return out


def dumps_toml(data: Mapping[str, Any]) -> str:
    """Write a nested dict of scalars/lists/tables as TOML (enough for our configs)."""
    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        raise TypeError(f"cannot write {v!r} as TOML")

    lines: list[str] = []
    tables: list[tuple[str, Mapping]] = []
    for k, v in data.items():
        if isinstance(v, Mapping):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {scalar(v)}")

    def emit(prefix: str, table: Mapping) -> None:
        lines.append(f"\n[{prefix}]")
        sub = []
        for k, v in table.items():
            if isinstance(v, Mapping):
                sub.append((f"{prefix}.{k}", v))
            else:
                lines.append(f"{k} = {scalar(v)}")
        for p, t in sub:
            emit(p, t)

    for k, v in tables:
        emit(k, v)
    return "\n".join(lines).lstrip("\n") + "\n"


def describe(cls: type) -> list[tuple[str, str]]:
    """(field name, doc line) for every field of a config dataclass, for `--help` and docs."""
    return [(f.name, f.metadata.get("doc", "")) for f in dataclasses.fields(cls)]
