"""Validate a TOML table against an options dataclass (a plugin's ``Options`` or a core section).

One function, :func:`build_options`, used for every table so every error reads the same:
``FILE: [section] key 'x' ...: expected ...``. Field types come from the dataclass's type
hints; ``metadata`` may add ``choices``, ``min``, ``max`` and ``help``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Union

from vistad.errors import ConfigError


def shown(name: str) -> str:
    """A user's key quoted for a one-line message: ``'name'``; a quoted TOML key holding a
    newline or other control character is escaped (``'bad\\nkey'``), never split over lines."""
    return repr(name) if isinstance(name, str) else repr(str(name))


def option_fields(cls: type) -> list[tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls) if f.init]


def build_options(cls: type, table: dict[str, Any] | None, *, where: str, file: str) -> Any:
    """An instance of dataclass ``cls`` from a TOML table, or a ConfigError naming the problem.

    ``where`` is the table name as the user writes it (``detector.blob``); ``file`` the config path.
    """
    table = dict(table or {})
    fields = option_fields(cls)
    known = {f.name for f, _ in fields}
    for key in table:
        if key not in known:
            valid = ", ".join(sorted(known)) or "(none: this table takes no options)"
            raise ConfigError(f"{file}: [{where}] key {shown(key)} is unknown; valid keys: {valid}")
    kwargs: dict[str, Any] = {}
    for f, hint in fields:
        if f.name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
                raise ConfigError(f"{file}: [{where}] key '{f.name}' is required ({_describe(hint)})")
            continue
        value = _coerce(table[f.name], hint, f"{file}: [{where}] {f.name}")
        _check_meta(value, f, f"{file}: [{where}] {f.name}")
        kwargs[f.name] = value
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:  # __post_init__ cross-field checks
        raise ConfigError(f"{file}: [{where}] {e}") from None


def options_to_dict(obj: Any) -> dict[str, Any]:
    """The effective options as plain TOML-able values (tuples become lists, None dropped)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if v is None:
            continue
        out[f.name] = _plain(v)
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if dataclasses.is_dataclass(v):
        return options_to_dict(v)
    return v


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    if hint is dict or origin is dict:
        return "a table"
    if origin is tuple:
        args = typing.get_args(hint)
        inner = _describe(args[0]) if args else "values"
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {inner.replace('an ', '').replace('a ', '')}s"
        return f"a list of {len(args)} values"
    if origin in (Union, types.UnionType):
        parts = [_describe(a) for a in typing.get_args(hint) if a is not type(None)]
        return " or ".join(parts)
    return getattr(hint, "__name__", str(hint))


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        errors = []
        for a in args:
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(e)
        raise ConfigError(f"{where} = {value!r}: expected {_describe(hint)}")
    if hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            v = float(value)
            if not math.isfinite(v):
                raise ConfigError(f"{where} = {value!r}: expected a finite number")
            return v
    elif hint is str:
        if isinstance(value, str):
            return value
    elif hint is dict or origin is dict:
        if isinstance(value, dict):
            return dict(value)
    elif origin is tuple:
        args = typing.get_args(hint)
        if isinstance(value, list):
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_coerce(x, args[0], f"{where}[{i}]") for i, x in enumerate(value))
            if len(value) != len(args):
                raise ConfigError(f"{where} = {value!r}: expected a list of {len(args)} values")
            return tuple(_coerce(x, a, f"{where}[{i}]") for i, (x, a) in enumerate(zip(value, args)))
    else:
        return value
    raise ConfigError(f"{where} = {value!r}: expected {_describe(hint)}")


def _check_meta(value: Any, f: dataclasses.Field, where: str) -> None:
    meta = f.metadata or {}
    if meta.get("path") and isinstance(value, str) and not value.strip():
        # an empty path is not "no file": it would silently drop the twin or registration
        raise ConfigError(f"{where} = {value!r}: expected a file path (leave the key out for none)")
    choices = meta.get("choices")
    items = value if isinstance(value, tuple) else (value,)
    if choices is not None:
        for v in items:
            if v not in choices:
                raise ConfigError(f"{where} = {value!r}: expected one of {', '.join(repr(c) for c in choices)}")
    lo, hi = meta.get("min"), meta.get("max")
    for v in items:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if lo is not None and v < lo:
                raise ConfigError(f"{where} = {value!r}: must be >= {lo}")
            if hi is not None and v > hi:
                raise ConfigError(f"{where} = {value!r}: must be <= {hi}")
