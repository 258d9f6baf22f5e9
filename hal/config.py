"""One strict TOML loader for every config file of the project (python-control's rule:
an unknown key is an error).

A config section is a frozen dataclass. `from_mapping(cls, data, where)` checks that
every key is known, every value has the declared type and lies in the declared range
(`field(metadata={"min": .., "max": ..})`), and names the file and the dotted key on
failure. Nested dataclasses, lists of floats and `X | None` are supported.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from hal.errors import ConfigError

T = TypeVar("T")


def rng(lo: float | None = None, hi: float | None = None, doc: str = "") -> dict[str, Any]:
    """Field metadata for a range check: `field(default=1.0, metadata=rng(0, 10))`."""
    return {"min": lo, "max": hi, "doc": doc}


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: a directory, not a config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def load(cls: type[T], path: str | Path, section: str | None = None) -> T:
    """Load `path` (optionally one top-level `section` of it) into dataclass `cls`."""
    data = read_toml(path)
    where = str(path)
    if section is not None:
        if section not in data:
            raise ConfigError(f"{where}: missing section [{section}]")
        data = data[section]
        where = f"{where} [{section}]"
    return from_mapping(cls, data, where)


def _check_value(tp: Any, value: Any, where: str, key: str, meta: dict[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    if origin in (types.UnionType, typing.Union):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        return _check_value(non_none[0], value, where, key, meta)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: key {key!r} must be a table, got {type(value).__name__}")
        return from_mapping(tp, value, where, prefix=f"{key}.")
    if origin is list or origin is tuple:
        (inner, *_) = typing.get_args(tp) or (Any,)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: key {key!r} must be a list, got {type(value).__name__}")
        out = [_check_value(inner, v, where, f"{key}[{n}]", meta) for n, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: key {key!r} must be a table, got {type(value).__name__}")
        return dict(value)
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{where}: key {key!r} must be one of {list(allowed)}, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: key {key!r} must be a number, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: key {key!r} must be finite, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: key {key!r} must be an integer, got {type(value).__name__} {value!r}")
    elif tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: key {key!r} must be true or false, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: key {key!r} must be a string, got {type(value).__name__}")
    lo, hi = meta.get("min"), meta.get("max")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if lo is not None and value < lo:
            raise ConfigError(f"{where}: key {key!r} = {value!r} is below its minimum {lo}")
        if hi is not None and value > hi:
            raise ConfigError(f"{where}: key {key!r} = {value!r} is above its maximum {hi}")
    return value


def path_in_file(path: str, base_dir: str | Path) -> str:
    """A path written in a config file: absolute as it is (after ~), else relative to
    `base_dir`, the directory of that file, never to the working directory."""
    p = Path(path).expanduser()
    return str(p if p.is_absolute() else Path(base_dir) / p)


def did_you_mean(name: str, known: Any) -> str:
    """' (did you mean 'x'?)' for a misspelt key or section, '' when nothing is close."""
    close = difflib.get_close_matches(str(name), [str(k) for k in known], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _refuse_unknown(fields: dict[str, Any], keys: Any, where: str, prefix: str) -> None:
    unknown = sorted(set(keys) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key '{prefix}{unknown[0]}'{did_you_mean(unknown[0], fields)}"
            + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else "")
            + f"; known keys: {', '.join(sorted(fields))}"
        )


def with_overrides(obj: T, overrides: dict[str, Any], where: str = "command line", prefix: str = "") -> T:
    """`obj` (a config dataclass) with some keys replaced, through the same checks as
    a file's (dataclasses.replace would skip the ranges and types)."""
    if not overrides:
        return obj
    cls = type(obj)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    _refuse_unknown(fields, overrides, where, prefix)
    hints = typing.get_type_hints(cls)
    # only the new values are checked (the others were, when obj was made: re-checking
    # them from asdict() would see its tuples where a file has lists)
    checked = {k: _check_value(hints[k], v, where, prefix + k, dict(fields[k].metadata)) for k, v in overrides.items()}
    return dataclasses.replace(obj, **checked)


def from_mapping(cls: type[T], data: dict[str, Any], where: str = "<config>", prefix: str = "") -> T:
    """Build dataclass `cls` from a mapping, strictly."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: {prefix or 'section'} must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    hints = typing.get_type_hints(cls)
    _refuse_unknown(fields, data, where, prefix)
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _check_value(hints[name], data[name], where, prefix + name, dict(f.metadata))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
            raise ConfigError(f"{where}: missing required key {prefix}{name!r}")
    return cls(**kwargs)

