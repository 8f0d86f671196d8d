"""Typed, versioned (de)serialisation of stage results, in one place.

A stage returns either a plain JSON-able ``dict`` or an instance of a result
class registered here with :func:`register_result` (a frozen dataclass with
``to_dict()`` and ``from_dict()``).  On disk (``stage.json``) a typed result is
stored as ``{"type": NAME, "schema": N, "data": {...}}``; reading it back gives
the same object as the stage returned in memory.  A stored result whose schema
differs from the class's is treated as stale (the stage reruns).
"""

from __future__ import annotations

from typing import Any, Callable, TypeVar

__all__ = ["register_result", "encode_result", "decode_result", "RESULT_TYPES"]

T = TypeVar("T")

#: Registered result classes: name -> class (each has ``SCHEMA``, ``to_dict``, ``from_dict``).
RESULT_TYPES: dict[str, type] = {}


def register_result(name: str, schema: int = 1) -> Callable[[type[T]], type[T]]:
    """Class decorator: store instances of the class under ``name`` with schema version ``schema``."""
    def deco(cls: type[T]) -> type[T]:
        if name in RESULT_TYPES and RESULT_TYPES[name] is not cls:
            raise ValueError(f"stage result type {name!r} registered twice")
        cls.RESULT_NAME = name          # type: ignore[attr-defined]
        cls.SCHEMA = schema             # type: ignore[attr-defined]
        RESULT_TYPES[name] = cls
        return cls
    return deco


def encode_result(result: Any) -> Any:
    """The JSON-able form of a stage result (typed results carry their type and schema)."""
    name = getattr(type(result), "RESULT_NAME", None)
    if name is not None:
        return {"type": name, "schema": type(result).SCHEMA, "data": result.to_dict()}
    return result


def decode_result(stored: Any) -> Any:
    """Inverse of :func:`encode_result`; raises ValueError for an unknown type or another schema."""
    if isinstance(stored, dict) and set(stored) == {"type", "schema", "data"}:
        cls = RESULT_TYPES.get(stored["type"])
        if cls is None:
            raise ValueError(f"unknown stage result type {stored['type']!r}")
        if stored["schema"] != cls.SCHEMA:      # type: ignore[attr-defined]
            raise ValueError(f"stage result {stored['type']!r} has schema {stored['schema']}, "
                             f"this version reads {cls.SCHEMA}")  # type: ignore[attr-defined]
        return cls.from_dict(stored["data"])    # type: ignore[attr-defined]
    return stored
