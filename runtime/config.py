"""Configuration plumbing shared by every stage: frozen dataclasses, named presets merged over defaults.

A stage declares ``@dataclass(frozen=True) class XConf`` with defaults; presets are dicts of overrides;
``resolve(XConf, preset, overrides)`` gives the frozen config that is written into every output.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from runtime.errors import ConfigError

C = TypeVar("C")


def resolve(cls: type[C], *layers: Mapping[str, Any] | None) -> C:
    """Build ``cls`` from its defaults with each mapping in ``layers`` merged over the previous ones.

    Nested dataclass fields may be given as mappings; unknown keys raise :class:`ConfigError`.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for layer in layers:
        for key, value in (layer or {}).items():
            if key not in fields:
                raise ConfigError(key, f"unknown setting for {cls.__name__}", hint=f"valid: {sorted(fields)}")
            if value is None:
                continue
            sub = _dataclass_type(cls, key)
            if sub is not None and isinstance(value, Mapping):
                base = kwargs.get(key)
                base_map = to_dict(base) if base is not None else {}
                value = resolve(sub, base_map, value)
            kwargs[key] = value
    return cls(**kwargs)


def _dataclass_type(cls: type, name: str) -> type | None:
    """The dataclass type of field ``name``, from its annotation or, failing that, its default."""
    import typing

    try:
        t = typing.get_type_hints(cls).get(name)
    except NameError:  # annotations naming local classes cannot be resolved; fall back to the default
        t = None
    if isinstance(t, type) and dataclasses.is_dataclass(t):
        return t
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    default = f.default if f.default is not dataclasses.MISSING else None
    if default is None and f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
    return type(default) if dataclasses.is_dataclass(default) else None


def coerce_value(tp: Any, value: Any, name: str) -> Any:
    """``value`` in its JSON/YAML/CLI form (Enum by value, tuple as list, nested config as mapping) converted
    to the field type ``tp``; a bad Enum value raises :class:`ConfigError` naming the setting ``name``."""
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            if arg is type(None):
                continue
            try:
                return coerce_value(arg, value, name)
            except ConfigError:
                continue
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(value, tp):
            return value
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(name, f"{value!r} is not one of {[e.value for e in tp]}") from None
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_dict(tp, value) if isinstance(value, Mapping) else value
    if origin is tuple and isinstance(value, (list, tuple)):
        return tuple(value)
    return value


def coerce_fields(cls: type[Any], d: Mapping[str, Any]) -> dict[str, Any]:
    """``d`` with every known field of ``cls`` coerced by :func:`coerce_value`; unknown keys are kept for
    :func:`resolve` to reject with the list of valid ones."""
    hints = typing.get_type_hints(cls)
    return {k: coerce_value(hints[k], v, k) if k in hints else v for k, v in d.items()}


def from_dict(cls: type[C], d: Mapping[str, Any]) -> C:
    """Rebuild a (nested) frozen config from its JSON form (:func:`to_dict`): the inverse of ``to_dict``."""
    return resolve(cls, coerce_fields(cls, d))


def coerce_enum_fields(obj: Any) -> None:
    """For ``__post_init__`` of a frozen config: accept its Enum fields given by value (presets, CLI
    overrides, a config read back from JSON)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        t = hints.get(f.name)
        v = getattr(obj, f.name)
        if isinstance(t, type) and issubclass(t, enum.Enum) and not isinstance(v, t):
            object.__setattr__(obj, f.name, coerce_value(t, v, f.name))


def to_dict(obj: Any) -> Any:
    """JSON-ready view of a config (Enums by value, Paths as strings, tuples as lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, Mapping):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    return obj
