"""Study configurations: frozen dataclasses loaded from YAML with checked fields.

One schema serves the command line and the Python API: ``load(Config, path)``
or ``from_dict(Config, dict)``. A bad value raises :class:`ConfigError` naming
the field and what was expected; unknown fields are errors, not ignored.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_origin

import yaml

#: The ``field`` of a :class:`ConfigError` about the file itself (not a field).
FILE = "<file>"


class ConfigError(ValueError):
    """A configuration value is missing, unknown or of the wrong type or range.

    ``field`` is the dotted path of the field (``scenario.gain.l0``), or several
    fields joined by ``", "`` when a derived check involves them; ``source`` is
    the file it came from, once known (set by :func:`load`)."""

    def __init__(self, field: str, expected: str, got: Any, source: str | None = None):
        self.field, self.expected, self.got, self.source = field, expected, got, source
        super().__init__(self._text())

    def _text(self) -> str:
        where = f"{self.source}: " if self.source else ""
        if self.field == FILE:
            return f"{where}expected {self.expected}, got {_short(self.got)}"
        fields = "fields" if ", " in self.field else "field"
        return f"{where}config {fields} '{self.field}': expected {self.expected}, got {_short(self.got)}"

    def __str__(self) -> str:
        return self._text()

    def under(self, prefix: str) -> ConfigError:
        """The same error for a config nested under ``prefix`` (``"scenario."``)."""
        field = ", ".join(prefix + f for f in self.field.split(", "))
        return ConfigError(field, self.expected, self.got, self.source)

    def at(self, source: str | Path) -> ConfigError:
        """The same error, naming the file ``source`` it came from."""
        return ConfigError(self.field, self.expected, self.got, str(source))


def _short(got: Any, limit: int = 80) -> str:
    """``repr(got)`` on one line, cut to ``limit`` characters (strings are shown
    as given; ``"unknown field"`` and similar notes pass as they are)."""
    if isinstance(got, Note):
        return str(got)
    text = repr(got).replace("\n", " ")
    return text if len(text) <= limit else text[: limit - 3] + "..."


class Note(str):
    """A description used in place of a value in an error message (not quoted)."""


@dataclasses.dataclass(frozen=True)
class Bounds:
    """``Annotated[int, Bounds(lo, hi, text)]``: an integer field limited to [lo, hi]."""

    lo: int
    hi: int
    text: str


@dataclasses.dataclass(frozen=True)
class Pattern:
    """``Annotated[str, Pattern(regex, text)]``: a string field that must match ``regex``."""

    regex: str
    text: str


#: A label that also names a results folder (``results/study-NAME``): letters,
#: digits, ``.``, ``_`` and ``-``, starting with a letter or digit, so it can
#: never leave the results folder (no ``/``, no ``..``).
Label = Annotated[
    str,
    Pattern(
        r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}",
        "a name of up to 64 letters, digits, '.', '_' or '-' starting with a letter or digit"
        " (it names the results folder)",
    ),
]

#: A PRNG seed: an integer in [0, 2**32 - 1] (what ``jax.random.key`` takes in
#: either precision).
Seed = Annotated[int, Bounds(0, 2**32 - 1, "a seed: an integer in [0, 4294967295]")]

#: Integers beyond this overflow the 64-bit integers they become.
_INT_LIMIT = 2**62


def _as_float(value: Any) -> float | None:
    """``value`` as a float, if it is a number or a string Python's ``float()``
    reads (``"1e-3"``: YAML 1.1 leaves exponents without a dot as strings)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    return None


def _coerce(value: Any, tp: Any, field: str) -> Any:
    origin = get_origin(tp)
    if origin is Annotated:
        base, *meta = get_args(tp)
        if isinstance(value, int) and not isinstance(value, bool):  # a bound before the size limit
            for m in meta:
                if isinstance(m, Bounds) and not m.lo <= value <= m.hi:
                    raise ConfigError(field, m.text, value)
        out = _coerce(value, base, field)
        for m in meta:
            if isinstance(m, Bounds) and not m.lo <= out <= m.hi:
                raise ConfigError(field, m.text, value)
            if isinstance(m, Pattern) and not re.fullmatch(m.regex, out):
                raise ConfigError(field, m.text, value)
        return out
    if tp is float:
        x = _as_float(value)
        if x is None:
            raise ConfigError(field, "a number", value)
        if not math.isfinite(x):
            raise ConfigError(field, "a finite number", value)
        return x
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(field, "an integer", value)
        x = value
        if not isinstance(x, int):
            f = _as_float(x)
            if f is None or not math.isfinite(f) or not f.is_integer():
                raise ConfigError(field, "an integer", value)
            x = int(f)
        if abs(x) > _INT_LIMIT:
            raise ConfigError(field, "an integer of at most 2**62 in size", value)
        return x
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
        if isinstance(value, bool) or value not in get_args(tp):
            raise ConfigError(field, "one of " + ", ".join(map(repr, get_args(tp))), value)
        return value
    if origin in (types.UnionType, typing.Union):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        classes = [a for a in args if dataclasses.is_dataclass(a)]
        if isinstance(value, dict) and len(classes) == 1:  # a mapping: the dataclass's own errors
            return _coerce(value, classes[0], field)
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

    Missing fields take their defaults; unknown ones are errors (with the
    closest field name, if any). Then ``cls.check()`` (if defined) checks ranges
    and raises :class:`ConfigError`.
    """
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(prefix.rstrip(".") or "<root>", "a mapping of field: value", data)
    hints = typing.get_type_hints(cls, include_extras=True)
    names = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(
                prefix + str(key),
                "one of the fields " + ", ".join(sorted(names)),
                Note("an unknown field" + hint),
            )
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    cfg = cls(**kwargs)
    if hasattr(cfg, "check"):
        cfg.check(prefix)
    return cfg


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's floats (``1e-3``, ``.5``, ``1E+3``)
    and duplicate keys as errors (PyYAML keeps the last one silently)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                raise _Duplicate(str(key), key_node.start_mark.line + 1)
            seen.add(key)
        return super().construct_mapping(node, deep)


class _Duplicate(yaml.YAMLError):
    def __init__(self, key: str, line: int):
        self.key, self.line = key, line


def _yaml12_int(loader: _Loader, node) -> int:
    text = loader.construct_scalar(node).replace("_", "")
    sign, digits = (-1, text[1:]) if text[:1] == "-" else (1, text.lstrip("+"))
    base = {"0o": 8, "0x": 16}.get(digits[:2].lower(), 10)
    return sign * int(digits[2:] if base != 10 else digits, base)


# YAML 1.2's integers: decimal (leading zeros are decimal, not octal), 0o octal,
# 0x hex; no sexagesimal 1:30.
_Loader.yaml_implicit_resolvers = {
    k: [(tag, rx) for tag, rx in v if tag != "tag:yaml.org,2002:int"]
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:int",
    re.compile(r"^(?:[-+]?[0-9][0-9_]*|0o[0-7]+|0x[0-9a-fA-F]+)$"),
    list("-+0123456789"),
)
_Loader.add_constructor("tag:yaml.org,2002:int", _yaml12_int)
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*\.?[0-9_]*|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def parse_yaml(text: str) -> Any:
    """The YAML document ``text`` as jaxservo reads configs: YAML 1.2 numbers
    (``1e-3``, ``017`` = 17, ``0o17``, ``0x1F``), duplicate keys refused."""
    return yaml.load(text, Loader=_Loader)


def read_yaml(path: str | Path) -> Any:
    """The YAML document of ``path``; every problem with the file (missing, a
    folder, unreadable, not UTF-8, bad syntax, empty, duplicate keys) raises a
    :class:`ConfigError` whose message names the file and the line."""
    path = Path(path)
    src = str(path)
    fail = lambda what, got: ConfigError(FILE, what, Note(got), src)  # noqa: E731
    if not path.exists():
        raise fail("an existing YAML file", "no such file")
    if path.is_dir():
        raise fail("a YAML file", "a folder")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise fail("a UTF-8 text file", f"a byte that is not UTF-8 at offset {e.start}") from None
    except OSError as e:
        raise fail("a readable file", e.strerror or type(e).__name__) from None
    try:
        data = parse_yaml(text)
    except _Duplicate as e:
        raise fail("each field once", f"'{e.key}' twice (line {e.line})") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or type(e).__name__
        raise fail("valid YAML", f"{problem}{line}") from None
    if data is None:
        raise fail(
            "a mapping of field: value (leave out --config to run the built-in defaults)",
            "an empty file",
        )
    return data


def load(cls, path: str | Path):
    """Load ``cls`` from a YAML file (see :func:`from_dict`); every error is a
    :class:`ConfigError` naming the file and the field."""
    data = read_yaml(path)
    try:
        return from_dict(cls, data)
    except ConfigError as e:
        raise e.at(path) from None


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
