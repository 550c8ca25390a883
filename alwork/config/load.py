"""Typed configs from TOML, strict about keys and ranges.

Each module owns the dataclass for its own section (``BevGrid`` in ``alwork.data.bev``, the
domain samplers in ``alwork.sim``) and checks its own values in ``__post_init__`` (with
:func:`check_range`), so a value is refused where its setting is declared; this module
turns nested dicts into those dataclasses, refusing unknown keys and wrong types with a
message that names the key.

A ``where`` may start with the file it came from: ``"configs/x.toml: train"`` names the
key ``steps`` as ``"configs/x.toml: train.steps"``, and an error a dataclass raises
itself is prefixed with the file too, so every message reads ``file: section.key: why``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from alwork.errors import ConfigError

T = TypeVar("T")


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a syntax error becomes a :class:`ConfigError` naming the file."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: a folder where a config file should be")
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the config ({exc.strerror or exc})") from None


def _key(where: str, key: str) -> str:
    """``where`` extended by ``key``; after a bare ``"file: "`` the key starts the path."""
    return f"{where}{key}" if not where or where.endswith(": ") else f"{where}.{key}"


def _source(where: str) -> str:
    """The ``"file: "`` part of ``where`` (empty when it names no file)."""
    head, sep, _ = where.rpartition(": ")
    return head + sep


INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1  # what SQLite and PostgreSQL store as an integer


def check_int64(key: str, value: Any) -> None:
    """Refuse an integer the database cannot store (beyond 64 bits), naming ``key``."""
    if isinstance(value, int) and not isinstance(value, bool) and not INT64_MIN <= value <= INT64_MAX:
        raise ConfigError(f"{key}: {value} is beyond what the database stores (a 64-bit integer)")


def check_range(
    section: str,
    obj: Any,
    name: str,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """Refuse ``obj.name`` unless it is a finite number within ``lo``..``hi``.

    ``lo_open`` / ``hi_open`` exclude the bound itself; ``None`` leaves that side open.
    The message names ``section.name``, the allowed range and the value, e.g.
    ``train.steps: must be >= 1, got -5``. NaN and infinities never pass.
    """
    value = getattr(obj, name)
    check_int64(f"{section}.{name}" if section else name, value)
    ok = (
        math.isfinite(value)
        and (lo is None or (value > lo if lo_open else value >= lo))
        and (hi is None or (value < hi if hi_open else value <= hi))
    )
    if ok:
        return
    if lo is not None and hi is not None:
        rule = f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    elif lo is not None:
        rule = f"{'>' if lo_open else '>='} {lo}"
    elif hi is not None:
        rule = f"{'<' if hi_open else '<='} {hi}"
    else:
        rule = "a finite number"
    raise ConfigError(f"{section}.{name}: must be {rule}, got {value!r}")


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return from_dict(hint, value, where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        out = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        _, vt = typing.get_args(hint) or (Any, Any)
        return {k: _coerce(v, vt, _key(where, k)) for k, v in value.items()}
    if origin is typing.Literal:
        if value not in typing.get_args(hint):
            choices = ", ".join(map(repr, typing.get_args(hint)))
            raise ConfigError(f"{where}: {value!r} is not one of {choices}")
        return value
    if hint is Any:
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], where: str = "config") -> T:
    """Build dataclass ``cls`` from ``data``; missing keys keep their defaults.

    An unknown key raises ``ConfigError("where.key: unknown key (known: ...)")``; a value
    the dataclass itself refuses (its ``__post_init__``) keeps its message, prefixed with
    the file ``where`` names, if any.
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        known = ", ".join(sorted(names))
        raise ConfigError(f"{_key(where, unknown[0])}: unknown key (known: {known})")
    kwargs = {k: _coerce(v, hints[k], _key(where, k)) for k, v in data.items()}
    source = _source(where)
    try:
        obj = cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where.removesuffix(': ')}: {exc}") from None
    except ConfigError as exc:
        if source and not str(exc).startswith(source):
            raise ConfigError(f"{source}{exc}") from None
        raise
    return obj


def to_dict(obj: Any) -> dict[str, Any]:
    """A dataclass tree as plain dicts and lists (TOML/JSON friendly)."""
    return dataclasses.asdict(obj)
