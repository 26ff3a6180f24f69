"""Dataclasses from plain mappings (YAML, JSON) and back: the one typed config reader of every layer.

:func:`from_dict` fills a (nested) dataclass from a mapping, checking every key against the fields
and every value against the field's annotation (numbers, integers, booleans, strings, ``Literal``
choices, optionals, tuples, dicts, nested dataclasses); anything else raises :class:`ConfigError`
naming the key path (``grapes.mask.hue_deg[1]: expected a number, got 'x'``). ``base`` starts from an
existing instance (a preset) and overrides only the keys given, nested dataclasses included. The
dataclass's own ``__post_init__`` checks run as usual; their :class:`ConfigError` gets the path too.
:func:`to_dict` is the way back.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, get_args, get_origin

from slam.errors import ConfigError


def from_dict(cls: type[Any], data: Any, where: str = "config", base: Any = None) -> Any:
    """Instantiate dataclass ``cls`` from the mapping ``data`` (every key optional).

    ``where``: the name the errors start with (a file, a YAML section). ``base``: an instance of
    ``cls`` whose values the keys of ``data`` override (default: the dataclass's defaults)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping of {cls.__name__} fields, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(map(str, data)) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(names)}")
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}", _field_base(cls, k, base)) for k, v in data.items()}
    try:
        return cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
    except ConfigError as e:
        raise ConfigError(_located(str(e), where)) from None


def _field_base(cls: type[Any], name: str, base: Any) -> Any:
    """The value a key of ``cls`` overrides: ``base``'s, else the field's own default. A nested
    dataclass section given in part then keeps the field's default for the rest, which may differ
    from its class's defaults (``GraphConfig.vo_measured_floor`` is not ``OdomNoise()``)."""
    if base is not None:
        return getattr(base, name)
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _located(msg: str, where: str) -> str:
    """A dataclass's own error message with the key path in front once: ``where`` itself when the
    message starts with it; ``a.b`` + ``b.c ...`` -> ``a.b.c ...``; else ``where: msg``."""
    if msg.startswith(where):
        return msg
    head, _, last = where.rpartition(".")
    if head and (msg.startswith(last + ".") or msg.startswith(last + ":")):
        return f"{head}.{msg}"
    return f"{where}: {msg}"


def to_dict(obj: Any) -> Any:
    """Plain YAML/JSON-able structure of a (nested) dataclass."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def _convert(tp: Any, value: Any, where: str, base: Any = None) -> Any:
    """``value`` checked against (and coerced to) the annotation ``tp``; ``base``: the current value of a
    nested dataclass field (its other fields are kept)."""
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return from_dict(tp, value, where, base if isinstance(base, tp) else None)
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{where}: must be one of {'|'.join(map(str, get_args(tp)))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, where, base)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = get_args(tp)
        if not args or args[-1] is Ellipsis:  # tuple[X, ...]
            inner = args[0] if args else Any
            return tuple(_convert(inner, v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected a list of {len(args)}, got {value!r}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        kt, vt = get_args(tp)
        return {_convert(kt, k, where): _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value
