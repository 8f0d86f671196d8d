"""Content-addressed stage cache: a stage reruns only when its inputs change."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Iterable

from ..io.atomic import to_jsonable
from ..io.provenance import file_sha256

__all__ = ["stage_key", "hash_files"]


def hash_files(paths: Iterable[str | Path]) -> dict[str, str]:
    """SHA-256 of each input file (sorted by path)."""
    return {str(p): file_sha256(p) for p in sorted(map(str, paths))}


def stage_key(name: str, version: str, settings: Any, input_hashes: dict[str, str],
              upstream_keys: dict[str, str]) -> str:
    """Hash of everything a stage's result depends on."""
    blob = json.dumps(to_jsonable(dict(name=name, version=version, settings=settings,
                                       inputs=input_hashes, upstream=upstream_keys)),
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()
