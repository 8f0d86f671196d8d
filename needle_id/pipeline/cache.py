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
import contextlib
import hashlib
import json
import os
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Iterator

from ..io.atomic import to_jsonable
from ..io.provenance import file_sha256

__all__ = ["stage_key", "hash_files", "code_fingerprint", "module_closure", "shared_file_hashes"]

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


_STATEMENT_LISTS = ("body", "orelse", "handlers", "finalbody", "cases")


def _statements(tree: ast.AST, module_level_only: bool):
    """Every statement of ``tree`` (import statements hold no expressions worth walking):
    also inside functions, or only those that run at import time (``module_level_only``)."""
    todo = list(getattr(tree, "body", ()))
    while todo:
        node = todo.pop()
        if module_level_only and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        yield node
        for name in _STATEMENT_LISTS:
            todo.extend(getattr(node, name, ()))


def _raw_imports(source: bytes, filename: str, module_level_only: bool) -> list[list]:
    """The import statements of ``source``: ``["import", name]`` or ``["from", level, module, names]``."""
    tree = ast.parse(source, filename=filename)
    out: list[list] = []
    for node in _statements(tree, module_level_only):
        if isinstance(node, ast.Import):
            out.extend(["import", a.name] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            out.append(["from", node.level, node.module or "", [a.name for a in node.names]])
    return out


class _ImportIndex:
    """Import statements of source files by content hash, kept on disk between processes.

    Parsing the package's modules to find what a stage's code imports cost ~1 s of every
    run (also a rerun on cached stages); the statements of a file depend only on its
    bytes, so they are stored under ``<cache dir>/code-imports-1.json`` (``$NEEDLE_ID_CACHE_DIR``,
    else ``$XDG_CACHE_HOME/needle-id``, else ``~/.cache/needle-id``).  A missing,
    unreadable or unwritable index only means parsing again.
    """

    MAX_ENTRIES = 5000

    def __init__(self) -> None:
        self._entries: dict[str, list] | None = None
        self._used: set[str] = set()
        self._dirty = False

    @staticmethod
    def path() -> Path:
        base = os.environ.get("NEEDLE_ID_CACHE_DIR")
        if not base:
            xdg = os.environ.get("XDG_CACHE_HOME")
            if not xdg:
                try:
                    xdg = str(Path.home() / ".cache")
                except RuntimeError:          # no home directory: the temporary folder
                    import tempfile

                    xdg = tempfile.gettempdir()
            base = str(Path(xdg) / "needle-id")
        return Path(base) / "code-imports-1.json"

    def _load(self) -> dict[str, list]:
        if self._entries is None:
            try:
                data = json.loads(self.path().read_text())
                self._entries = data if isinstance(data, dict) else {}
            except (OSError, ValueError):
                self._entries = {}
        return self._entries

    def imports(self, source: bytes, filename: str, module_level_only: bool) -> list[list]:
        key = f"{hashlib.sha256(source).hexdigest()}:{int(module_level_only)}"
        entries = self._load()
        self._used.add(key)
        found = entries.get(key)
        if not isinstance(found, list):
            found = entries[key] = _raw_imports(source, filename, module_level_only)
            self._dirty = True
        return found

    def save(self) -> None:
        """Write the index (atomically) when something was parsed; errors are ignored."""
        if not self._dirty or self._entries is None:
            return
        self._dirty = False
        path = self.path()
        try:
            try:
                old = json.loads(path.read_text())    # what other processes added meanwhile
            except (OSError, ValueError):
                old = {}
            merged = {**(old if isinstance(old, dict) else {}), **self._entries}
            if len(merged) > self.MAX_ENTRIES:
                merged = {k: v for k, v in merged.items() if k in self._used}
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(merged, separators=(",", ":")))
            os.replace(tmp, path)
        except OSError:
            pass


_INDEX = _ImportIndex()


def _imports(path: Path, module: str, module_level_only: bool = False) -> set[str]:
    """Every ``needle_id`` module imported in ``path``: anywhere (also inside functions),
    or only what runs at import time (``module_level_only``).

    Found once per file version and process (every stage kind's code fingerprint walks
    the same files; the on-disk index saves the parsing, this the reading and hashing).
    """
    st = path.stat()
    return set(_found_imports(path, module, module_level_only, st.st_mtime_ns, st.st_size, st.st_ino))


@lru_cache(maxsize=4096)
def _found_imports(path: Path, module: str, module_level_only: bool, _mtime_ns: int, _size: int,
                   _inode: int) -> frozenset[str]:
    is_pkg = path.name == "__init__.py"
    here = module.split(".") if is_pkg else module.split(".")[:-1]
    found: set[str] = set()
    for entry in _INDEX.imports(path.read_bytes(), str(path), module_level_only):
        if entry[0] == "import":
            if entry[1].split(".")[0] == _PKG:
                found.add(entry[1])
            continue
        _, level, mod, names = entry
        if level:
            base = here[: len(here) - level + 1]
            mod = ".".join(base + ([mod] if mod else []))
        if mod.split(".")[0] != _PKG:
            continue
        found.add(mod)
        for name in names:          # ``from . import x`` may name a submodule
            if _module_file(f"{mod}.{name}") is not None:
                found.add(f"{mod}.{name}")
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
    found = _top_level_sources(f.read_text()).get(func)
    if found is None:
        raise ValueError(f"stage code {entry!r}: no function {func!r} in {f}")
    return found


@lru_cache(maxsize=64)
def _top_level_sources(text: str) -> dict[str, bytes]:
    """Source of every top-level function and class of a module's text (parsed once per text)."""
    out: dict[str, bytes] = {}
    for node in ast.parse(text).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.setdefault(node.name, (ast.get_source_segment(text, node) or "").encode())
    return out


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
    _INDEX.save()
    return h.hexdigest()[:16]


#: SHA-256 of files hashed inside :func:`shared_file_hashes`, by (path, size, mtime, ctime, inode).
_FILE_HASHES: dict[tuple[str, int, int, int, int], str] | None = None


@contextlib.contextmanager
def shared_file_hashes() -> Iterator[None]:
    """Within this block, a file is hashed once: ``needle-id fit``'s dataset check hashes every
    file of the dataset and the stages' keys hash most of them again, moments later.

    Raw data does not change during a run; outside the block every call reads the bytes again
    (file times are too coarse to tell a quick rewrite of the same size apart).
    """
    global _FILE_HASHES
    outer = _FILE_HASHES
    if outer is None:
        _FILE_HASHES = {}
    try:
        yield
    finally:
        if outer is None:
            _FILE_HASHES = None


def _file_hash(path: Path) -> str:
    memo = _FILE_HASHES
    if memo is None:
        return file_sha256(path)
    st = path.stat()
    stamp = (str(path.absolute()), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)
    found = memo.get(stamp)
    if found is None:
        found = memo[stamp] = file_sha256(path)
    return found


def _hash_input(path: Path) -> str:
    if path.is_dir():      # a folder of frames: names relative to it, and contents
        h = hashlib.sha256()
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(str(f.relative_to(path)).encode() + b"\0" + _file_hash(f).encode())
        return "dir:" + h.hexdigest()
    return _file_hash(path)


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
