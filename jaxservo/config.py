"""Study configurations: frozen dataclasses loaded from YAML with checked fields.

One schema serves the command line and the Python API: ``load(Config, path)``
or ``from_dict(Config, dict)``. A bad value raises :class:`ConfigError` naming
the field and what was expected; unknown fields are errors, not ignored.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml


class ConfigError(ValueError):
    """A configuration value is missing, unknown or of the wrong type or range."""

    def __init__(self, field: str, expected: str, got: Any):
        self.field, self.expected, self.got = field, expected, got
        super().__init__(f"config field '{field}': expected {expected}, got {got!r}")


def _coerce(value: Any, tp: Any, field: str) -> Any:
    origin = get_origin(tp)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(field, "a number", value)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(field, "an integer", value)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(field, "true or false", value)
        return value
    if tp is str:
        if isinstance(value, bool):
            raise ConfigError(field, "a string (YAML reads true/false/yes/no as booleans: quote it)", value)
        if not isinstance(value, str):
            raise ConfigError(field, "a string", value)
        return value
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(field, "one of " + ", ".join(map(repr, get_args(tp))), value)
        return value
    if origin in (types.UnionType, typing.Union):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, field)
            except ConfigError as e:
                errors.append(e.expected)
        raise ConfigError(field, " or ".join(errors + (["null"] if type(None) in args else [])), value)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(field, "a list", value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{field}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(field, f"a list of {len(args)} values", value)
        return tuple(_coerce(v, a, f"{field}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, prefix=field + ".")
    raise TypeError(f"unsupported config type {tp!r} for {field}")


def from_dict(cls, data: dict | None, *, prefix: str = ""):
    """Build the frozen dataclass ``cls`` from a mapping, checking every field.

    Missing fields take their defaults. Then ``cls.check()`` (if defined) checks
    ranges and raises :class:`ConfigError`.
    """
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(prefix.rstrip(".") or "<root>", "a mapping", data)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise ConfigError(
                prefix + str(key), "one of the fields " + ", ".join(sorted(names)), "unknown field"
            )
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    cfg = cls(**kwargs)
    if hasattr(cfg, "check"):
        cfg.check(prefix)
    return cfg


def load(cls, path: str | Path):
    """Load ``cls`` from a YAML file (see :func:`from_dict`)."""
    with open(path) as f:
        return from_dict(cls, yaml.safe_load(f))


def to_dict(cfg) -> dict:
    """The resolved configuration as plain YAML/JSON-able data."""

    def plain(v):
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if dataclasses.is_dataclass(v):
            return {k: plain(x) for k, x in dataclasses.asdict(v).items()}
        return v

    return plain(cfg)


def require(cond: bool, field: str, expected: str, got: Any) -> None:
    """Raise :class:`ConfigError` unless ``cond``."""
    if not cond:
        raise ConfigError(field, expected, got)
