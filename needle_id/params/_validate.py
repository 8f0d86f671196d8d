"""Small helpers that check parameter ranges and name the offending field."""

from __future__ import annotations

import math

from ..errors import ParameterError

__all__ = ["require_positive", "require_nonnegative", "require_range"]


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def require_positive(owner: str, name: str, value: float) -> None:
    """Raise :class:`ParameterError` unless ``value`` is finite and > 0."""
    if not (_is_number(value) and math.isfinite(value) and value > 0):
        raise ParameterError(f"{owner}.{name} = {value!r}: must be a finite number > 0")


def require_nonnegative(owner: str, name: str, value: float) -> None:
    """Raise :class:`ParameterError` unless ``value`` is finite and >= 0."""
    if not (_is_number(value) and math.isfinite(value) and value >= 0):
        raise ParameterError(f"{owner}.{name} = {value!r}: must be a finite number >= 0")


def require_range(owner: str, name: str, value: float, lo: float, hi: float,
                  *, lo_open: bool = False, hi_open: bool = False) -> None:
    """Raise :class:`ParameterError` unless ``value`` lies in the given interval."""
    ok = _is_number(value) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    if not ok:
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        raise ParameterError(f"{owner}.{name} = {value!r}: must lie in {lb}{lo:g}, {hi:g}{rb}")
