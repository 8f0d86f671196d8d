"""The one checker of parsed TOML files (dataset manifests, pipeline files; the schema types of
``docs/datasets.md``).

:class:`TomlChecker` checks values against named schema types and tables against
schemas, and collects every problem as a :class:`~needle_id.errors.DatasetError`
naming the file and the key path, so a reader can report them all at once.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path, PurePosixPath
from typing import Any

from ..errors import DatasetError

__all__ = ["TomlChecker", "SCHEMA_TYPES", "UNIT_SUFFIXES"]

# value types of the schema: name -> description used in messages
SCHEMA_TYPES = {
    "num": "a finite number", "pos": "a finite number > 0", "nonneg": "a finite number >= 0",
    "int": "an integer >= 0", "bool": "true or false", "str": "a non-empty string",
    "numlist": "a list of finite numbers", "corners": "a list of two integers >= 2",
    "vec2": "a list of two finite numbers", "text": "a string", "list": "a list", "table": "a table",
}
UNIT_SUFFIXES = ("_m", "_mm", "_mm_s", "_m_s", "_Pa", "_Hz", "_s", "_deg", "_N", "_N_m",
                  "_kg_m3", "_Nm", "_rad")

class TomlChecker:
    """Type checks of a parsed TOML file that collect :class:`DatasetError` s naming the file and key path."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.errors: list[DatasetError] = []

    def fail(self, key: str, message: str) -> None:
        self.errors.append(DatasetError(f"{key}: {message}", path=self.path))

    def value(self, key: str, value: Any, kind: str) -> tuple[bool, Any]:
        """Check ``value`` against the schema type ``kind``; returns (ok, converted value)."""
        def number(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        ok = False
        out: Any = value
        if kind in ("num", "pos", "nonneg"):
            ok = number(value) and (kind == "num" or value > 0 or (kind == "nonneg" and value == 0))
            out = float(value) if ok else value
        elif kind == "int":
            ok = isinstance(value, int) and not isinstance(value, bool) and value >= 0
        elif kind == "bool":
            ok = isinstance(value, bool)
        elif kind == "str":
            ok = isinstance(value, str) and value.strip() != ""
        elif kind == "text":
            ok = isinstance(value, str)
        elif kind == "list":
            ok = isinstance(value, list)
        elif kind == "table":
            ok = isinstance(value, dict)
        elif kind in ("numlist", "vec2"):
            ok = isinstance(value, list) and all(number(v) for v in value)
            ok = ok and (kind == "numlist" or len(value) == 2)
            out = tuple(float(v) for v in value) if ok else value
        elif kind == "corners":
            ok = (isinstance(value, list) and len(value) == 2
                  and all(isinstance(v, int) and not isinstance(v, bool) and v >= 2 for v in value))
            out = tuple(value) if ok else value
        if not ok:
            self.fail(key, f"must be {SCHEMA_TYPES[kind]}, got {value!r} ({type(value).__name__})")
        return ok, out

    def table(self, key: str, value: Any, schema: Mapping[str, str], *, closed: bool,
              required: tuple[str, ...] = ()) -> dict[str, Any]:
        """Check a TOML table; unknown keys are errors when ``closed``."""
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {value!r} ({type(value).__name__})")
            return {}
        out: dict[str, Any] = {}
        for name in required:
            if name not in value:
                self.fail(key, f"missing required key '{name}'")
        for name, v in value.items():
            sub = f"{key}.{name}"
            if name in schema:
                ok, conv = self.value(sub, v, schema[name])
                if ok:
                    out[name] = conv
            elif closed:
                self.fail(sub, f"unknown key; expected one of {', '.join(schema)}")
            else:
                conv = self.extra(sub, name, v)
                if conv is not None:
                    out[name] = conv
        return out

    def extra(self, key: str, name: str, value: Any) -> Any:
        """An extra (free-form) key: a scalar or list; a unit-suffixed key must be numeric."""
        if name.endswith(UNIT_SUFFIXES):
            ok, conv = self.value(key, value, "numlist" if isinstance(value, list) else "num")
            return conv if ok else None
        if isinstance(value, (str, int, float, bool)):
            return value
        if isinstance(value, list) and all(isinstance(v, (str, int, float, bool)) for v in value):
            return tuple(value)
        self.fail(key, f"must be a string, number, boolean or a list of them, got {type(value).__name__}")
        return None

    def rel_path(self, key: str, root: Path, value: Any) -> Path | None:
        """Resolve a relative file path; it must stay inside the dataset folder."""
        if not isinstance(value, str) or not value.strip():
            self.fail(key, f"must be a path relative to the dataset folder, got {value!r}")
            return None
        pure = PurePosixPath(value.replace("\\", "/"))
        norm = os.path.normpath(str(pure))
        if pure.is_absolute() or Path(value).is_absolute() or norm == ".." or norm.startswith("../"):
            self.fail(key, f"{value!r} points outside the dataset folder (paths are relative to it)")
            return None
        return root / norm
