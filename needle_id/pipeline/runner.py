"""Run a graph of pipeline stages with caching and failure isolation.

A stage is a pure function of its inputs: ``func(ctx) -> dict`` where ``ctx``
gives the stage's settings, the results of the stages it depends on (and their
folders), and a private temporary output folder.  Its result (JSON-able) and
files are stored atomically in ``<out>/stages/<name>/``; a result names its
files relative to its own folder, so an output folder can be moved or reached
from any working directory.  A rerun with the same key (input file contents,
settings, upstream keys, the stage's code version) reuses them.  A failing stage
stops its dependents with a :class:`~needle_id.errors.StageError` naming the
stage and input; independent stages still run.  The graph executes on Dask
(:mod:`needle_id.pipeline.executor`): Dask's synchronous scheduler in-process by
default, or a ``dask.distributed`` cluster; the cache check, atomic commit and
failure isolation below are the same in both.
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

__all__ = ["Stage", "StageContext", "StageOutcome", "run_stages", "execute_stage", "cached_outcome",
           "skipped_outcome", "stage_key_of", "blocking_upstream"]


@dataclass(frozen=True)
class StageContext:
    """What a stage function sees."""

    name: str
    settings: Mapping[str, Any]
    upstream: Mapping[str, Any]
    out_dir: Path
    upstream_dirs: Mapping[str, Path] = field(default_factory=dict)
    upstream_keys: Mapping[str, str] = field(default_factory=dict)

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


def stage_key_of(st: Stage, keys: Mapping[str, str]) -> tuple[str, dict[str, str]]:
    """The content key of ``st`` (and the hashes of its input files), given its upstream keys.

    An upstream stage without a key (failed, and tolerated by ``st``) enters as ``"failed"``.
    Raises ``OSError`` when an input cannot be read.
    """
    hashes = hash_files(st.inputs)
    return stage_key(st.name, __version__, dict(st.settings), hashes,
                     {d: keys.get(d, "failed") for d in st.depends_on}, code=st.code,
                     function=_func_source(st.func)), {str(p): h for p, h in zip(st.inputs, hashes)}


def cached_outcome(st: Stage, key: str, folder: Path, force: bool = False) -> StageOutcome | None:
    """The stored outcome of ``st`` in ``folder`` when its key matches ``key`` (else ``None``).

    An older or damaged stored result counts as a miss (the stage is recomputed).
    """
    meta = folder / "stage.json"
    if force or not meta.exists():
        return None
    t0 = time.perf_counter()
    try:
        stored = json.loads(meta.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if stored.get("key") != key:
        return None
    try:
        result = decode_result(stored.get("result"))
    except (KeyError, TypeError, ValueError):
        return None
    return StageOutcome(st.name, "cached", result, time.perf_counter() - t0, key=key)


def blocking_upstream(st: Stage, outcomes: Mapping[str, StageOutcome]) -> list[str]:
    """Upstream stages of ``st`` that failed or were skipped and that ``st`` does not tolerate."""
    return [d for d in st.depends_on if d in outcomes and outcomes[d].status in ("failed", "skipped")
            and d not in st.tolerate]


def skipped_outcome(name: str, failed_up: Sequence[str],
                    outcomes: Mapping[str, StageOutcome] | None = None) -> StageOutcome:
    """Outcome of a stage not run because upstream stages failed or were skipped."""
    why = ", ".join(f"{d} ({outcomes[d].status})" if outcomes and d in outcomes else d for d in failed_up)
    return StageOutcome(name, "skipped", None, 0.0, f"stage {name!r} skipped: upstream stage(s) {why}")


def execute_stage(st: Stage, key: str, folder: Path, upstream: Mapping[str, StageOutcome]) -> StageOutcome:
    """Run one stage and commit its folder atomically; never raises for a failing stage.

    This is the task every executor runs (in-process or on a Dask worker).  A
    stage with a failed or skipped upstream stage that it does not tolerate is
    skipped; any exception of the stage function becomes a ``"failed"`` outcome
    naming the stage and its input.
    """
    t0 = time.perf_counter()
    failed_up = blocking_upstream(st, upstream)
    if failed_up:
        return skipped_outcome(st.name, failed_up, upstream)
    results = {d: upstream[d].result for d in st.depends_on
               if d in upstream and upstream[d].status in ("done", "cached")}
    try:
        with atomic_output_dir(folder) as tmp:
            result = st.func(StageContext(st.name, st.settings, results, tmp,
                                          {d: folder.parent / d for d in st.depends_on},
                                          {d: upstream[d].key for d in results if upstream[d].key}))
            secs = time.perf_counter() - t0
            write_json(tmp / "stage.json", dict(key=key, stage=st.name, result=encode_result(result),
                                                seconds=secs, package_version=__version__))
    except Exception as exc:  # any failure is isolated to this stage
        what = f" (input: {st.describe})" if st.describe else ""
        msg = f"stage {st.name!r} failed{what}: {exc}"
        return StageOutcome(st.name, "failed", None, time.perf_counter() - t0,
                            msg + "\n" + traceback.format_exc(limit=3))
    return StageOutcome(st.name, "done", result, secs, key=key)


def run_stages(stages: Sequence[Stage], out_dir: str | Path, *, force: bool = False,
               progress: Callable[[str, str], None] | None = None,
               executor: Any = None) -> dict[str, StageOutcome]:
    """Run ``stages`` in dependency order below ``out_dir/stages``.

    Parameters
    ----------
    stages : sequence of Stage
        The stage graph.
    out_dir : path
        Output folder; stage folders go to ``out_dir/stages/<name>``.
    force : bool
        Recompute every stage.
    progress : callable, optional
        ``progress(stage_name, status)`` after each stage.
    executor : needle_id.pipeline.executor.Executor, optional
        Where the stages run: a :class:`~needle_id.pipeline.executor.DaskExecutor`
        (independent stages in parallel on Dask workers) or, by default, Dask's
        synchronous in-process scheduler.

    Returns the outcome of every stage.  Finished stages survive an interrupted
    run (each is committed atomically) and are reused next time.
    """
    from .executor import GraphJob, run_jobs

    job = GraphJob("", tuple(stages), Path(out_dir), force=force)
    tick = None if progress is None else (lambda _label, name, status: progress(name, status))
    return run_jobs([job], executor, progress=tick)[""].outcomes
