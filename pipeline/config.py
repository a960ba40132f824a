"""Typed loading of configuration: YAML mappings into frozen dataclasses.

One generic validator for every section of ``params.yaml``. A dataclass field declares
its type (``bool``, ``int``, ``float``, ``str``, ``Literal[...]``, ``tuple[...]``,
``list[str]``, ``X | None`` or a nested dataclass) and, in its metadata, optional
``min``/``max`` bounds. Anything that does not fit raises :class:`ParamsError` naming the
dotted key, the value and what is allowed, e.g.::

    render.backend: 'blendr' is not one of pyrender, blender
"""
from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal, Union


class ParamsError(ValueError):
    """A parameter file or override that does not fit the declared schema."""


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(str(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin in (tuple, list):
        return repr(tp).replace("typing.", "")
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", repr(tp))


def _check_bounds(key: str, value: float, meta: typing.Mapping[str, Any]) -> None:
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and value < lo:
        raise ParamsError(f"{key}: {value!r} is below the minimum {lo}")
    if hi is not None and value > hi:
        raise ParamsError(f"{key}: {value!r} is above the maximum {hi}")


def _convert(key: str, value: Any, tp: Any, meta: typing.Mapping[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ParamsError(f"{key}: expected a mapping of {tp.__name__} settings, got {value!r}")
        return from_mapping(tp, value, key)
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed or isinstance(value, bool) != any(isinstance(a, bool) for a in allowed):
            raise ParamsError(f"{key}: {value!r} is not one of {', '.join(str(a) for a in allowed)}")
        return value
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise ParamsError(f"{key}: null is not allowed, expected {_type_name(tp)}")
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(key, value, arg, meta)
            except ParamsError as err:
                errors.append(str(err))
        raise ParamsError(f"{key}: {value!r} is not {_type_name(tp)}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ParamsError(f"{key}: {value!r} is not a list, expected {_type_name(tp)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", v, args[0], meta) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ParamsError(f"{key}: {value!r} must have {len(args)} items, expected {_type_name(tp)}")
        return tuple(_convert(f"{key}[{i}]", v, a, meta) for i, (v, a) in enumerate(zip(value, args)))
    if origin is list:
        (item,) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ParamsError(f"{key}: {value!r} is not a list, expected {_type_name(tp)}")
        return tuple(_convert(f"{key}[{i}]", v, item, meta) for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ParamsError(f"{key}: {value!r} is not a boolean (true or false)")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(f"{key}: {value!r} is not an integer")
        _check_bounds(key, value, meta)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamsError(f"{key}: {value!r} is not a number")
        if value != value or value in (float("inf"), float("-inf")):
            raise ParamsError(f"{key}: {value!r} is not a finite number")
        _check_bounds(key, float(value), meta)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ParamsError(f"{key}: {value!r} is not a string")
        return value
    raise TypeError(f"{key}: unsupported field type {tp!r} in the schema")


def from_mapping(cls: type, data: typing.Mapping[str, Any] | None, prefix: str = "") -> Any:
    """Build the frozen dataclass ``cls`` from ``data``, validating every key.

    Missing keys take the dataclass defaults; unknown keys are an error that lists the
    known ones. ``prefix`` is the dotted path used in messages (``render.blender``).
    """
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = prefix or "params"
        raise ParamsError(
            f"{where}: unknown key(s) {', '.join(unknown)}; known keys are {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        kwargs[name] = _convert(key, value, hints[name], fields[name].metadata)
    try:
        return cls(**kwargs)
    except ParamsError:
        raise
    except (ValueError, TypeError) as err:
        raise ParamsError(f"{prefix or 'params'}: {err}") from err


def to_mapping(obj: Any) -> Any:
    """The plain-YAML form of a config dataclass (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_mapping(v) for v in obj]
    return obj
