"""The one TOML reader and writer of needle-id.

Reading uses the standard library's :mod:`tomllib` (Python >= 3.11, the
declared floor); writing is a small deterministic writer (the standard library
only reads TOML).  Every module that reads or writes TOML goes through here.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["TOMLDecodeError", "read_toml", "loads_toml", "dumps_toml", "write_toml", "format_value"]

#: Raised for text that is not valid TOML.
TOMLDecodeError = tomllib.TOMLDecodeError


def loads_toml(text: str) -> dict[str, Any]:
    """Parse TOML text."""
    return tomllib.loads(text)


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Parse a TOML file (raises OSError or :data:`TOMLDecodeError`)."""
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def write_toml(path: str | os.PathLike, data: Mapping[str, Any], header: str = "") -> Path:
    """Write ``data`` as TOML via a temporary file and rename (see :func:`dumps_toml`)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dumps_toml(data, header))
    os.replace(tmp, path)
    return path
def _key(k: str) -> str:
    if k and all(c.isalnum() or c in "-_" for c in k):
        return k
    return '"' + k.replace("\\", "\\\\").replace('"', '\\"') + '"'


def format_value(v: Any) -> str:
    """One TOML value: string, bool, int, float, list or inline table."""
    if hasattr(v, "item") and not isinstance(v, (str, bytes, list, tuple, Mapping)):
        v = v.item()                        # numpy scalar -> Python scalar
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write non-finite float {v!r} to TOML")
        s = repr(float(v))
        return s if any(c in s for c in ".en") else s + ".0"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {format_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(format_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def _emit(data: Mapping[str, Any], prefix: str, out: list[str]) -> None:
    scalars = [(k, v) for k, v in data.items()
               if v is not None and not isinstance(v, Mapping) and not _is_table_array(v)]
    for k, v in scalars:
        out.append(f"{_key(k)} = {format_value(v)}")
    for k, v in data.items():
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        if isinstance(v, Mapping):
            out.append("")
            out.append(f"[{name}]")
            _emit(v, name, out)
        elif _is_table_array(v):
            for item in v:
                out.append("")
                out.append(f"[[{name}]]")
                for ik, iv in item.items():
                    if iv is not None:
                        out.append(f"{_key(ik)} = {format_value(iv)}")


def dumps_toml(data: Mapping[str, Any], header: str = "") -> str:
    """Serialise nested mappings to TOML text.

    Parameters
    ----------
    data : mapping
        Scalars, lists, nested mappings (written as ``[tables]``) and lists of
        mappings (written as ``[[arrays of tables]]``; mappings *inside* such an
        entry are written as inline tables).  ``None`` values are left out.
    header : str
        Comment lines put at the top (without the ``#``).

    Returns
    -------
    str
    """
    out = [f"# {line}" if line else "#" for line in header.splitlines()]
    _emit(data, "", out)
    return "\n".join(out).lstrip("\n") + "\n"
