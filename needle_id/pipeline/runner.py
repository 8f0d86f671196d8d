"""Run a graph of pipeline stages with caching and failure isolation.

A stage is a pure function of its inputs: ``func(ctx) -> dict`` where ``ctx``
gives the stage's settings, the results of the stages it depends on (and their
folders), and a private temporary output folder.  Its result (JSON-able) and
files are stored atomically in ``<out>/stages/<name>/``; a result names its
files relative to its own folder, so an output folder can be moved or reached
from any working directory.  A rerun with the same key (input file contents,
settings, upstream keys, the stage's code version) reuses them.  A failing stage
stops its dependents with a :class:`~needle_id.errors.StageError` naming the
stage and input; independent stages still run.  Because stages are functions of
their inputs, a distributed engine (e.g. Dask delayed) can execute the same graph.
"""

from __future__ import annotations

import inspect
import json
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from .. import __version__
from ..errors import StageError
from ..io.atomic import atomic_output_dir, write_json
from .cache import hash_files, stage_key
from .results import decode_result, encode_result

__all__ = ["Stage", "StageContext", "StageOutcome", "run_stages"]


@dataclass(frozen=True)
class StageContext:
    """What a stage function sees."""

    name: str
    settings: Mapping[str, Any]
    upstream: Mapping[str, Any]
    out_dir: Path
    upstream_dirs: Mapping[str, Path] = field(default_factory=dict)

    def upstream_file(self, stage: str, relative: str | Path) -> Path:
        """A file of an upstream stage, from the path its result stores (relative to its folder)."""
        return Path(self.upstream_dirs[stage]) / relative


@dataclass(frozen=True)
class Stage:
    """One step of a pipeline.

    Parameters
    ----------
    name : str
        Unique stage name (also its folder name).
    func : callable
        ``func(ctx: StageContext) -> dict`` (JSON-able result); may write files into ``ctx.out_dir``.
    depends_on : sequence of str
        Names of stages whose results this stage reads.
    inputs : sequence of path
        Raw files the stage reads (hashed for the cache key).
    settings : mapping
        Settings (part of the cache key).
    describe : str
        What the stage reads, for error messages.
    code : tuple of str, optional
        The ``needle_id`` modules the stage runs; their source and everything they
        import, plus the stage function's own source, version the stage's cache
        key.  ``None`` (default): every module of the package.
    tolerate : sequence of str
        Upstream stages (of ``depends_on``) whose failure does not skip this
        stage: it runs without their results (absent from ``ctx.upstream``).
    """

    name: str
    func: Callable[[StageContext], dict]
    depends_on: tuple[str, ...] = ()
    inputs: tuple[Path, ...] = ()
    settings: Mapping[str, Any] = field(default_factory=dict)
    describe: str = ""
    code: tuple[str, ...] | None = None
    tolerate: tuple[str, ...] = ()


def _func_source(func: Callable) -> str:
    try:
        return inspect.getsource(func)
    except (OSError, TypeError):
        return getattr(func, "__qualname__", repr(func))


@dataclass(frozen=True)
class StageOutcome:
    """Status of one stage after a run: ``"done"``, ``"cached"``, ``"failed"`` or ``"skipped"``."""

    name: str
    status: str
    result: Any
    seconds: float
    message: str = ""
    key: str = ""


def _order(stages: Sequence[Stage]) -> list[Stage]:
    by = {s.name: s for s in stages}
    if len(by) != len(stages):
        raise StageError("duplicate stage names")
    done, out = set(), []

    def visit(s: Stage, path: tuple[str, ...]) -> None:
        if s.name in done:
            return
        if s.name in path:
            raise StageError(f"stage dependency cycle: {' -> '.join(path + (s.name,))}")
        for d in s.depends_on:
            if d not in by:
                raise StageError(f"stage {s.name!r} depends on unknown stage {d!r}")
            visit(by[d], path + (s.name,))
        done.add(s.name)
        out.append(s)

    for s in stages:
        visit(s, ())
    return out


def run_stages(stages: Sequence[Stage], out_dir: str | Path, *, force: bool = False,
               progress: Callable[[str, str], None] | None = None) -> dict[str, StageOutcome]:
    """Run ``stages`` in dependency order below ``out_dir/stages``.

    Returns the outcome of every stage.  Finished stages survive an interrupted
    run (each is committed atomically) and are reused next time.
    """
    root = Path(out_dir) / "stages"
    root.mkdir(parents=True, exist_ok=True)
    outcomes: dict[str, StageOutcome] = {}
    keys: dict[str, str] = {}
    for st in _order(stages):
        t0 = time.perf_counter()
        failed_up = [d for d in st.depends_on if outcomes[d].status in ("failed", "skipped")
                     and d not in st.tolerate]
        if failed_up:
            why = ", ".join(f"{d} ({outcomes[d].status})" for d in failed_up)
            outcomes[st.name] = StageOutcome(st.name, "skipped", None, 0.0,
                                             f"stage {st.name!r} skipped: upstream stage(s) {why}")
            if progress:
                progress(st.name, "skipped")
            continue
        try:
            key = stage_key(st.name, __version__, dict(st.settings), hash_files(st.inputs),
                            {d: keys.get(d, "failed") for d in st.depends_on}, code=st.code,
                            function=_func_source(st.func))
        except OSError as exc:
            outcomes[st.name] = StageOutcome(st.name, "failed", None, 0.0,
                                             f"stage {st.name!r} cannot read its input: {exc}")
            if progress:
                progress(st.name, "failed")
            continue
        folder = root / st.name
        meta = folder / "stage.json"
        if not force and meta.exists():
            try:
                stored = json.loads(meta.read_text())
            except (OSError, json.JSONDecodeError):
                stored = {}
            hit, cached = False, None
            if stored.get("key") == key:
                try:
                    cached, hit = decode_result(stored.get("result")), True
                except (KeyError, TypeError, ValueError):
                    hit = False       # an older or damaged result: recompute
            if hit:
                keys[st.name] = key
                outcomes[st.name] = StageOutcome(st.name, "cached", cached,
                                                 time.perf_counter() - t0, key=key)
                if progress:
                    progress(st.name, "cached")
                continue
        upstream = {d: outcomes[d].result for d in st.depends_on if outcomes[d].status in ("done", "cached")}
        try:
            with atomic_output_dir(folder) as tmp:
                result = st.func(StageContext(st.name, st.settings, upstream, tmp,
                                              {d: root / d for d in st.depends_on}))
                secs = time.perf_counter() - t0
                write_json(tmp / "stage.json", dict(key=key, stage=st.name, result=encode_result(result),
                                                    seconds=secs, package_version=__version__))
        except Exception as exc:  # any failure is isolated to this stage
            what = f" (input: {st.describe})" if st.describe else ""
            msg = f"stage {st.name!r} failed{what}: {exc}"
            outcomes[st.name] = StageOutcome(st.name, "failed", None, time.perf_counter() - t0,
                                             msg + "\n" + traceback.format_exc(limit=3))
            if progress:
                progress(st.name, "failed")
            continue
        keys[st.name] = key
        outcomes[st.name] = StageOutcome(st.name, "done", result, secs, key=key)
        if progress:
            progress(st.name, "done")
    return outcomes
