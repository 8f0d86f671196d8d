"""Content-addressed stage cache: a stage reruns only when its inputs change."""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable

from ..io.atomic import to_jsonable
from ..io.provenance import file_sha256

__all__ = ["stage_key", "hash_files", "code_fingerprint"]


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """Hash of needle-id's own source files: a code change invalidates cached stages."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def hash_files(paths: Iterable[str | Path]) -> dict[str, str]:
    """SHA-256 of each input file (sorted by path)."""
    return {str(p): file_sha256(p) for p in sorted(map(str, paths))}


def stage_key(name: str, version: str, settings: Any, input_hashes: dict[str, str],
              upstream_keys: dict[str, str]) -> str:
    """Hash of everything a stage's result depends on."""
    blob = json.dumps(to_jsonable(dict(name=name, version=version, code=code_fingerprint(),
                                       settings=settings,
                                       inputs=input_hashes, upstream=upstream_keys)),
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()
