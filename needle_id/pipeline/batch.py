"""``needle-id batch``: the fit of many datasets as one Dask graph, with a results catalogue.

Every dataset's stages (:func:`~needle_id.pipeline.stages.build_stages`) plus
one report task per dataset go to one :class:`~needle_id.pipeline.executor.Executor`
(:func:`~needle_id.pipeline.executor.run_jobs`), so independent stages of all
datasets run in parallel.  Each dataset's report goes to ``OUT/<dataset>/``
exactly as ``needle-id fit`` writes it, its log to ``OUT/<dataset>/batch.log``;
the client writes a dataset's catalogue rows (one transaction) as soon as its
report task is done, and ``OUT/batch-summary.json`` at the end.  A dataset that
cannot be opened, or a failing stage, is reported with its error and does not
stop the others; finished stages are committed as they finish, so a rerun after
a crash resumes from them.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Sequence

from .. import __version__
from ..errors import NeedleIdError
from ..io.atomic import write_json
from .catalogue import catalogue_records, create_catalogue, write_records
from .executor import DaskExecutor, Executor, GraphJob, make_executor, run_jobs, stage_kind
from .runner import StageOutcome

__all__ = ["DatasetResult", "BatchRun", "run_batch", "read_dataset_list", "inner_executor", "INNER_PRIORITY"]


@dataclass(frozen=True)
class DatasetResult:
    """One dataset of a batch."""

    name: str
    path: str
    out_dir: Path | None
    outcomes: dict[str, StageOutcome] = field(default_factory=dict)
    errors: tuple[str, ...] = ()
    catalogue_rows: int = 0

    @property
    def ok(self) -> bool:
        """Every stage done or cached, report and catalogue written."""
        return not self.errors and bool(self.outcomes)


@dataclass(frozen=True)
class BatchRun:
    """Outcome of :func:`run_batch`."""

    datasets: tuple[DatasetResult, ...]
    out_dir: Path
    catalogue: Path
    summary_file: Path
    executor: str
    dashboard: str | None
    seconds: float

    @property
    def ok(self) -> bool:
        """True when every dataset succeeded."""
        return all(d.ok for d in self.datasets)


def read_dataset_list(path: str | Path) -> list[str]:
    """Dataset folders listed in a text file, one a line (``#`` comments; relative to the file)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise NeedleIdError(f"{path}: cannot read the dataset list ({exc.strerror})") from None
    out = []
    for ln in lines:
        s = ln.split("#", 1)[0].strip()
        if s:
            p = Path(s).expanduser()
            out.append(str(p if p.is_absolute() else path.parent / p))
    if not out:
        raise NeedleIdError(f"{path}: the dataset list is empty")
    return out


def _git_commit() -> str | None:
    from ..io.provenance import _git_commit as gc

    return gc()


#: Dask priority of inner tasks: above every stage task (see ``executor.stage_priorities``), since
#: the task that sent them waits for them (seceded from its worker's thread).
INNER_PRIORITY = 10 ** 6


@contextlib.contextmanager
def inner_executor() -> Iterator[Any]:
    """Where a task sends its inner parallel work (e.g. the diagnosis candidates).

    On a Dask worker: a ``concurrent.futures`` executor on the same cluster; the
    task secedes from its worker's thread pool while it waits
    (``distributed.worker_client``), so the inner tasks can run on every worker,
    this one included, without a deadlock.  They get :data:`INNER_PRIORITY`: a
    worker that frees up runs them before the next stage, so the waiting task
    resumes soon.  Elsewhere (the in-process executor): ``1``, i.e. one after the
    other in this process.
    """
    try:
        from distributed import get_worker, worker_client

        get_worker()
    except (ImportError, ValueError):
        yield 1
        return
    from distributed.cfexecutor import ClientExecutor

    class _Inner(ClientExecutor):
        _allowed_kwargs = ClientExecutor._allowed_kwargs | {"priority"}

    with worker_client() as client:
        yield _Inner(client, pure=False, priority=INNER_PRIORITY)


def _finish(ds: Any, cfg: Any, out_dir: Path, input_hash: str, git_commit: str | None,
            outcomes: dict[str, StageOutcome], *, diagnose_pipeline: str | None = None,
            diagnose: bool = False) -> dict:
    """Report task of one dataset (runs on a worker): report files, catalogue rows, the diagnosis."""
    from ..reports.fit_report import write_fit_report

    secs = float(sum(o.seconds for o in outcomes.values()))
    files = write_fit_report(out_dir, ds, cfg, outcomes, secs)
    rows = catalogue_records(ds.name, cfg.name, outcomes, tissue=ds.phantom.get("tissue"),
                             dataset_path=str(ds.root), report_dir=str(out_dir), input_hash=input_hash,
                             package_version=__version__, git_commit=git_commit)
    out = dict(files={k: str(v) for k, v in files.items()}, rows=rows)
    if diagnose and all(o.status in ("done", "cached") for o in outcomes.values()):
        from ..diagnose import diagnose as run_diagnose
        from ..diagnose.report import write_diagnosis

        try:  # the candidate fits go to the batch's own cluster (in-process: one after the other)
            with inner_executor() as pool:
                d = run_diagnose(ds.root, out_dir, None, workers=pool, pipeline=diagnose_pipeline)
            out["files"]["diagnosis"] = str(write_diagnosis(d, out_dir / "diagnosis")["md"])
        except Exception as exc:  # reported in the summary; the fit's results stand
            out["diagnosis_error"] = f"diagnosis of '{ds.name}' failed: {type(exc).__name__}: {exc}"
    return out


def _input_hash(ds: Any, stages: Sequence[Any]) -> str:
    # The manifest plus the sizes and mtimes would be cheaper, but the content
    # keys already hash every input; this hashes those names and hashes again.
    from .cache import hash_files

    files = sorted({str(p) for s in stages for p in s.inputs} | {str(ds.root / "manifest.toml")})
    try:
        blob = json.dumps(hash_files(files), sort_keys=True)
    except OSError as exc:
        return f"unreadable: {exc}"
    return hashlib.sha256(blob.encode()).hexdigest()


class _Logs:
    """Per-dataset log files and a progress bar per stage kind."""

    def __init__(self, jobs: Sequence[GraphJob], show: bool, header: str) -> None:
        self.files = {}
        for j in jobs:
            j.out_dir.mkdir(parents=True, exist_ok=True)
            fh = open(j.out_dir / "batch.log", "a", encoding="utf-8")
            fh.write(f"\n== {_now()} needle-id batch {__version__}: {header}\n")
            fh.flush()
            self.files[j.label] = fh
        self.bars: dict[str, Any] = {}
        if show:
            from tqdm import tqdm

            totals: dict[str, int] = {}
            for j in jobs:
                for s in j.stages:
                    totals[stage_kind(s.name)] = totals.get(stage_kind(s.name), 0) + 1
            totals["report"] = len(jobs)
            for i, (kind, n) in enumerate(totals.items()):
                self.bars[kind] = tqdm(total=n, desc=f"{kind:>10}", unit="task", position=i, leave=True,
                                       file=sys.stderr)

    def log(self, label: str, line: str) -> None:
        fh = self.files.get(label)
        if fh is not None:
            fh.write(f"{_now()} {line}\n")
            fh.flush()

    def tick(self, kind: str, status: str) -> None:
        bar = self.bars.get(kind)
        if bar is not None:
            bar.set_postfix_str(status)
            bar.update(1)

    def close(self) -> None:
        for b in self.bars.values():
            b.close()
        for fh in self.files.values():
            fh.close()


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def run_batch(datasets: Sequence[str | Path], pipeline: str | Path | None = None,
              out: str | Path = "reports", *, workers: int | None = None, scheduler: str | None = None,
              executor: Executor | None = None, catalogue: str | Path | None = None,
              diagnose: bool = False, force: bool = False, progress: bool = True) -> BatchRun:
    """Fit every dataset as one Dask graph; reports, logs, catalogue and a summary.

    Parameters
    ----------
    datasets : sequence of path
        Raw dataset folders (read in place by the workers).
    pipeline : path, optional
        Pipeline file (default ``pipelines/paper-protocol.toml``).
    out : path
        Output root: ``out/<dataset>/`` per dataset, ``out/batch-summary.json``.
    workers, scheduler : optional
        Local Dask cluster size (default one worker per core; 1 = in-process)
        or an existing scheduler's address.
    executor : Executor, optional
        An executor to use (not closed); overrides ``workers``/``scheduler``.
    catalogue : path, optional
        Results catalogue (default ``out/catalogue.sqlite``).
    diagnose : bool
        Also run the sim-to-real diagnosis (:func:`needle_id.diagnose.diagnose`) of every
        fully fitted dataset in its report task, into ``out/<dataset>/diagnosis/``.
    force : bool
        Recompute every stage.
    progress : bool
        Progress bars on stderr and the dashboard address.
    """
    if not datasets:
        raise NeedleIdError("batch: no dataset given")
    t0 = time.perf_counter()
    own = executor is None
    ex = make_executor(workers, scheduler) if own else executor
    if isinstance(ex, DaskExecutor):
        # first of all (in the background), so the workers spawn and import the stage code while
        # this process imports it too and hashes the inputs
        ex.start()
    jobs: list[GraphJob] = []
    early: dict[str, DatasetResult] = {}
    order: list[str] = []
    meta: dict[str, tuple[str, Path]] = {}
    try:
        from ..data import open_dataset
        from .config import load_pipeline
        from .stages import build_stages

        cfg = load_pipeline(pipeline)
        out_root = Path(out).resolve()
        cat = Path(catalogue).resolve() if catalogue is not None else out_root / "catalogue.sqlite"
        create_catalogue(cat)
        commit = _git_commit()
        extra = dict(diagnose=True, diagnose_pipeline=None if pipeline is None else str(pipeline)) \
            if diagnose else {}
        for d in datasets:
            try:
                ds = open_dataset(d)
            except (NeedleIdError, OSError) as exc:
                label = f"{d}"
                early[label] = DatasetResult(Path(d).name, str(d), None,
                                             errors=(f"cannot open dataset {d}: {exc}",))
                order.append(label)
                continue
            if ds.name in meta or ds.name in early:
                label = f"{d}"
                early[label] = DatasetResult(ds.name, str(d), None, errors=(
                    f"dataset {d}: another dataset of this batch ({meta[ds.name][0]}) has the name "
                    f"'{ds.name}'; their reports would share {out_root / ds.name}",))
                order.append(label)
                continue
            out_dir = out_root / ds.name
            stages = build_stages(ds, cfg, out_dir)
            ih = _input_hash(ds, stages)
            jobs.append(GraphJob(ds.name, tuple(stages), out_dir, force=force,
                                 finish=functools.partial(_finish, ds, cfg, out_dir, ih, commit, **extra)))
            meta[ds.name] = (str(d), out_dir)
            order.append(ds.name)
    except BaseException:
        if own:
            ex.close()
        raise

    logs = _Logs(jobs, progress, f"pipeline {cfg.name}, {ex.description}")
    errors: dict[str, list[str]] = {j.label: [] for j in jobs}
    rows_written: dict[str, int] = {}
    status_of: dict[str, dict[str, str]] = {j.label: {} for j in jobs}

    def tick(label: str, name: str, status: str) -> None:
        status_of[label][name] = status
        logs.log(label, f"stage {name}: {status}")
        logs.tick(stage_kind(name), status)

    def finished(label: str, value: Any) -> None:
        logs.tick("report", "done")
        if isinstance(value, BaseException) or not isinstance(value, dict):
            msg = f"report of '{label}' failed: {type(value).__name__}: {value}"
            errors[label].append(msg)
            logs.log(label, msg)
            return
        bad = [n for n, s in status_of[label].items() if s not in ("done", "cached")]
        if bad:
            logs.log(label, f"catalogue not updated: stage(s) {', '.join(bad)} did not finish")
            return
        try:
            rows_written[label] = write_records(cat, value["rows"], replace=[(label, cfg.name)])
        except Exception as exc:  # the summary says so; other datasets go on
            errors[label].append(f"catalogue {cat}: {exc}")
            logs.log(label, f"catalogue {cat}: {exc}")
            return
        logs.log(label, f"report {value['files'].get('report', '')}; {rows_written[label]} catalogue row(s)")
        if value.get("diagnosis_error"):
            errors[label].append(value["diagnosis_error"])
            logs.log(label, value["diagnosis_error"])
        elif value["files"].get("diagnosis"):
            logs.log(label, f"diagnosis {value['files']['diagnosis']}")

    dash = None
    try:
        if isinstance(ex, DaskExecutor) and jobs:
            dash = ex.dashboard_link
            if progress:
                print(f"needle-id batch: {ex.description}; dashboard: "
                      f"{dash or 'not running (install bokeh for it)'}", file=sys.stderr)
        results = run_jobs(jobs, ex, progress=tick, on_finish=finished)
    finally:
        if own:
            ex.close()
    out_list: list[DatasetResult] = []
    for label in order:
        if label in early:
            out_list.append(early[label])
            continue
        r = results[label]
        errs = [o.message.splitlines()[0] for o in r.outcomes.values() if o.status == "failed"]
        for o in r.outcomes.values():
            if o.status == "failed":
                logs.log(label, o.message)
        errs += errors[label]
        out_list.append(DatasetResult(label, meta[label][0], meta[label][1], r.outcomes, tuple(errs),
                                      rows_written.get(label, 0)))
    logs.close()
    summary = out_root / "batch-summary.json"
    out_root.mkdir(parents=True, exist_ok=True)
    secs = time.perf_counter() - t0
    write_json(summary, dict(
        created_utc=_now(), package_version=__version__, git_commit=commit, pipeline=cfg.name,
        executor=ex.description, seconds=secs, catalogue=str(cat),
        datasets=[dict(name=d.name, path=d.path, ok=d.ok, out_dir=str(d.out_dir) if d.out_dir else None,
                       stages={n: o.status for n, o in d.outcomes.items()}, errors=list(d.errors),
                       catalogue_rows=d.catalogue_rows) for d in out_list]))
    return BatchRun(tuple(out_list), out_root, cat, summary, ex.description, dash, secs)
