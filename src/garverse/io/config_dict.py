"""Typed config dataclasses <-> JSON-able dicts, so a stage's manifest reloads into its config.

``dataclass_to_dict(config)`` is ``dataclasses.asdict`` with tuples as lists (what a manifest
holds); ``dataclass_from_dict(cls, d)`` rebuilds ``cls`` from it, checking each value against the
field's annotation: nested dataclasses, ``tuple[X, ...]`` and fixed ``tuple[X, Y]``, ``Literal``,
``X | None``, ``bool`` / ``int`` / ``float`` / ``str``. ``dataclass_from_dict(cls,
dataclass_to_dict(c)) == c`` for every config of the package (tested). A key the dataclass does not
have raises (a manifest of another version); a missing key takes the field's default.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import functools
import json
import types
import typing
from typing import Any, Literal, TypeVar, Union

T = TypeVar("T")


class ConfigDictError(ValueError):
    """A dict does not describe the config dataclass (unknown key, wrong type, bad Literal)."""


def dataclass_to_dict(config: Any) -> dict:
    """``dataclasses.asdict`` as JSON types (tuples become lists)."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"expected a dataclass instance, got {type(config).__name__}")
    return json.loads(json.dumps(dataclasses.asdict(config)))


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        return dataclass_from_dict(tp, value, where)
    if origin is Literal:
        if value not in args:
            raise ConfigDictError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, where)
            except ConfigDictError as exc:
                errors.append(str(exc))
        raise ConfigDictError("; ".join(errors) or f"{where}: {value!r} does not match {tp}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigDictError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigDictError(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin in (dict, collections.abc.Mapping) or tp is dict:
        if not isinstance(value, dict):
            raise ConfigDictError(f"{where}: expected an object, got {value!r}")
        kt, vt = args if args else (Any, Any)
        return {_convert(kt, k, where): _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigDictError(f"{where}: expected true / false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigDictError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigDictError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigDictError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigDictError(f"{where}: cannot read a value of type {tp!r}")


def dataclass_from_dict(cls: type[T], d: Any, where: str | None = None) -> T:
    """Rebuild the dataclass ``cls`` from ``d`` (see the module docstring); raises
    :class:`ConfigDictError` naming the offending key path. The class's ``__post_init__``
    validation runs as usual (its ``ValueError`` propagates)."""
    where = where or cls.__name__
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if not isinstance(d, dict):
        raise ConfigDictError(f"{where}: expected an object, got {d!r}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ConfigDictError(f"{where}: unknown keys {unknown} (a config of another version?)")
    hints = _hints(cls)
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}") for k, v in d.items()}
    return cls(**kwargs)
