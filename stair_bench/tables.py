"""TOML tables into frozen dataclasses, checked: the one place a preset's keys and types are
validated. An unknown key or a value of the wrong type fails in one line that names the file,
the table, the key and what is valid, never a preset that loads and silently trains with a
default (a misspelt `lamda = 4.0` would leave every weight at 1).

A field's TOML key is its name, or `metadata={"key": ...}` where the name cannot be (lambda).
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Literal, TypeVar, get_args, get_origin

from stair_bench.errors import ConfigError

T = TypeVar("T")


def toml_keys(cls: type) -> dict[str, dataclasses.Field]:
    """TOML key -> field, for a dataclass's init fields."""
    return {f.metadata.get("key", f.name): f for f in dataclasses.fields(cls) if f.init}


def _kind(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if get_origin(tp) is tuple:
        return f"a list of {get_args(tp)[0].__name__}"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(tp, str(tp))


def _convert(tp: Any, value: Any) -> tuple[bool, Any]:
    """(ok, value as the field holds it)."""
    origin = get_origin(tp)
    if origin is Literal:
        return value in get_args(tp), value
    if origin is tuple:
        (item,) = get_args(tp)[:1]
        if not isinstance(value, (list, tuple)):
            return False, value
        pairs = [_convert(item, v) for v in value]
        return all(ok for ok, _ in pairs), tuple(v for _, v in pairs)
    if tp is bool:
        return isinstance(value, bool), value
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool), value
    if tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return ok, float(value) if ok else value
    if tp is str:
        return isinstance(value, str), value
    raise ConfigError(f"a config field of type {tp} cannot be read from TOML; use bool, int, float, str or a tuple")


def parse_table(cls: type[T], table: Any, where: str, name: str) -> T:
    """`cls` built from a TOML table (a dict), every key and type checked. `where` is the file
    (or run config) it came from, `name` the table's name in messages."""
    if table is None:
        table = {}
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [{name}] must be a table of keys, got {table!r}")
    fields = toml_keys(cls)
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            valid = ", ".join(sorted(fields)) or "(none)"
            raise ConfigError(f"{where}: unknown key {key!r} in [{name}]; valid keys: {valid}")
        field = fields[key]
        ok, converted = _convert(hints[field.name], value)
        if not ok:
            raise ConfigError(f"{where}: [{name}] {key} must be {_kind(hints[field.name])}, got {value!r}")
        kwargs[field.name] = converted
    required = [k for k, f in fields.items() if f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING and f.name not in kwargs]  # fmt: skip
    if required:
        raise ConfigError(f"{where}: [{name}] lacks {', '.join(repr(k) for k in required)}; add it")
    try:
        return cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def table_dict(obj: Any) -> dict[str, Any]:
    """A dataclass back as the TOML table it came from, every field resolved (for config.json)."""
    out = {}
    for key, field in toml_keys(type(obj)).items():
        value = getattr(obj, field.name)
        out[key] = list(value) if isinstance(value, tuple) else value
    return out
