"""Typed construction of frozen dataclasses from parsed TOML (unknown keys are errors)."""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from ...errors import ParameterError

__all__ = ["build_dataclass"]


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ParameterError(f"truth: [{where}] must be a table")
        return build_dataclass(tp, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ParameterError(f"truth: {where} must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ParameterError(f"truth: {where} must have {len(args)} entries")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        return _convert(next(a for a in args if a is not type(None)), value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"truth: {where} = {value!r} must be a number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(f"truth: {where} = {value!r} must be an integer")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ParameterError(f"truth: {where} = {value!r} must be true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ParameterError(f"truth: {where} = {value!r} must be a string")
        return value
    return value


def build_dataclass(cls: type, data: dict, where: str) -> Any:
    """Build ``cls`` from ``data``, converting nested tables and lists by the type hints."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ParameterError(f"truth: unknown key(s) {', '.join(unknown)} in [{where or 'top level'}]; "
                             f"allowed: {', '.join(sorted(names))}")
    kw = {k: _convert(hints[k], v, f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kw)
    except TypeError as exc:
        raise ParameterError(f"truth: [{where or 'top level'}]: {exc}") from None
