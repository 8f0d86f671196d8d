"""Content-addressed stage cache: a stage reruns only when what it reads changes.

A stage's key hashes the *bytes* of its input files (not their paths, so a
byte-identical copy of a dataset at another place reuses the cache), its
settings, the keys of the stages it reads, and the version of its own code:
the source of the modules it declares plus every ``needle_id`` module they
import (found from the import statements), so editing a report module does not
re-track every video.
"""

from __future__ import annotations

import ast
import hashlib
import json
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable

from ..io.atomic import to_jsonable
from ..io.provenance import file_sha256

__all__ = ["stage_key", "hash_files", "code_fingerprint", "module_closure"]

_PKG_ROOT = Path(__file__).resolve().parents[1]
_PKG = "needle_id"


def _module_file(name: str) -> Path | None:
    """Source file of module ``name`` of this package (``None`` when not found)."""
    parts = name.split(".")
    if parts[0] != _PKG:
        return None
    base = _PKG_ROOT.joinpath(*parts[1:])
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def _imports(path: Path, module: str) -> set[str]:
    """Every ``needle_id`` module imported anywhere in ``path`` (also inside functions)."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    here = module.split(".") if is_pkg else module.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == _PKG)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != _PKG:
                continue
            found.add(mod)
            for a in node.names:        # ``from . import x`` may name a submodule
                if _module_file(f"{mod}.{a.name}") is not None:
                    found.add(f"{mod}.{a.name}")
    return found


@lru_cache(maxsize=None)
def module_closure(modules: tuple[str, ...]) -> tuple[str, ...]:
    """``modules`` and every ``needle_id`` module they import, transitively (sorted).

    Parent packages (their ``__init__``) are included since importing a
    submodule runs them.
    """
    todo, seen = list(modules), set()
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        f = _module_file(m)
        if f is None:
            raise ValueError(f"stage code module {m!r} is not a needle_id module")
        seen.add(m)
        parts = m.split(".")
        todo.extend(".".join(parts[:i]) for i in range(1, len(parts)))
        todo.extend(_imports(f, m))
    return tuple(sorted(seen))


@lru_cache(maxsize=None)
def code_fingerprint(modules: tuple[str, ...] | None = None) -> str:
    """Hash of the source of ``modules`` and their imports; ``None``: every module of the package."""
    h = hashlib.sha256()
    if modules is None:
        files = sorted(_PKG_ROOT.rglob("*.py"))
    else:
        files = [_module_file(m) for m in module_closure(tuple(sorted(modules)))]  # type: ignore[misc]
    for p in files:
        h.update(str(p.relative_to(_PKG_ROOT)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _hash_input(path: Path) -> str:
    if path.is_dir():      # a folder of frames: names relative to it, and contents
        h = hashlib.sha256()
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(str(f.relative_to(path)).encode() + b"\0" + file_sha256(f).encode())
        return "dir:" + h.hexdigest()
    return file_sha256(path)


def hash_files(paths: Iterable[str | Path]) -> list[str]:
    """SHA-256 of each input file (a folder: of its files), in the stage's order.

    Only contents count, not where the dataset lies, so a byte-identical copy
    of a dataset reuses the cache.
    """
    return [_hash_input(Path(p)) for p in paths]


def stage_key(name: str, version: str, settings: Any, input_hashes: list[str] | dict[str, str],
              upstream_keys: dict[str, str], code: tuple[str, ...] | None = None,
              function: str = "") -> str:
    """Hash of everything a stage's result depends on.

    ``code``: the modules it runs (see :func:`code_fingerprint`); ``function``:
    the source of the stage function itself.
    """
    blob = json.dumps(to_jsonable(dict(name=name, version=version, code=code_fingerprint(code),
                                       function=hashlib.sha256(function.encode()).hexdigest(),
                                       settings=settings,
                                       inputs=input_hashes, upstream=upstream_keys)),
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()
