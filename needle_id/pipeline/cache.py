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

#: How stages are executed and cached is not part of any stage's code: editing the
#: runner or the cache does not change a stage's result, so it re-runs nothing.
#: (Result classes carry their own schema version, see :mod:`needle_id.pipeline.results`.)
EXECUTION_MODULES = frozenset({"needle_id.pipeline", "needle_id.pipeline.runner", "needle_id.pipeline.cache",
                               "needle_id.pipeline.results", "needle_id.pipeline.batch",
                               "needle_id.pipeline.executor", "needle_id.pipeline.fit"})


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


def _module_level(tree: ast.AST):
    """Nodes outside function bodies (what runs when the module is imported)."""
    todo = list(ast.iter_child_nodes(tree))
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        yield node
        todo.extend(ast.iter_child_nodes(node))


def _imports(path: Path, module: str, module_level_only: bool = False) -> set[str]:
    """Every ``needle_id`` module imported in ``path``: anywhere (also inside functions),
    or only what runs at import time (``module_level_only``).  Parsed once per file version
    and process (every stage's code fingerprint walks the same files)."""
    st = path.stat()
    return set(_parsed_imports(path, module, module_level_only, st.st_mtime_ns, st.st_size))


@lru_cache(maxsize=None)
def _parsed_imports(path: Path, module: str, module_level_only: bool, _mtime_ns: int,
                    _size: int) -> frozenset[str]:
    tree = ast.parse(path.read_bytes(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    here = module.split(".") if is_pkg else module.split(".")[:-1]
    found: set[str] = set()
    for node in (_module_level(tree) if module_level_only else ast.walk(tree)):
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
    return frozenset(found)


@lru_cache(maxsize=None)
def module_closure(modules: tuple[str, ...]) -> tuple[str, ...]:
    """``modules`` and every ``needle_id`` module they import, transitively (sorted).

    A module's imports count wherever they are (also inside functions, which the
    stage may call).  Packages (``__init__.py``) are included since importing a
    submodule runs them, but only what they import at import time is followed: a
    lazy import inside a package's function (``needle_id.fit``) is not code the
    stage runs.
    """
    todo: list[tuple[str, bool]] = [(m, False) for m in modules]
    full: set[str] = set()
    seen: set[str] = set()
    while todo:
        m, parent_only = todo.pop()
        if m in full or (parent_only and m in seen) or (m in EXECUTION_MODULES and m not in modules):
            continue
        f = _module_file(m)
        if f is None:
            raise ValueError(f"stage code module {m!r} is not a needle_id module")
        parent_only = parent_only or f.name == "__init__.py"
        seen.add(m)
        if not parent_only:
            full.add(m)
        parts = m.split(".")
        todo.extend((".".join(parts[:i]), True) for i in range(1, len(parts)))
        todo.extend((x, False) for x in _imports(f, m, module_level_only=parent_only))
    return tuple(sorted(seen))


def _function_source(entry: str) -> bytes:
    """Source of ``module:function`` (read from the file; the module is not imported)."""
    module, func = entry.split(":", 1)
    f = _module_file(module)
    if f is None:
        raise ValueError(f"stage code {entry!r}: {module!r} is not a needle_id module")
    text = f.read_text()
    for node in ast.parse(text).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.name == func:
            return (ast.get_source_segment(text, node) or "").encode()
    raise ValueError(f"stage code {entry!r}: no function {func!r} in {f}")


@lru_cache(maxsize=None)
def code_fingerprint(modules: tuple[str, ...] | None = None) -> str:
    """Hash of the source of ``modules`` and their imports; ``None``: every module of the package.

    An entry ``"module:function"`` adds the source of that one function only.
    """
    h = hashlib.sha256()
    if modules is None:
        files = sorted(_PKG_ROOT.rglob("*.py"))
    else:
        mods = tuple(sorted(m for m in modules if ":" not in m))
        files = [_module_file(m) for m in module_closure(mods)]  # type: ignore[misc]
        for entry in sorted(m for m in modules if ":" in m):
            h.update(entry.encode() + b"\0" + _function_source(entry))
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
