"""``needle-id fit``: from a raw dataset to identified parameters and a report.

Order: the whole dataset is validated first (a cached stage, seconds); an error
in a friction, cutting, relaxation or calibration record, or in the manifest,
stops the run before anything is tracked.  An insertion with an error drops out
of its condition (its tracking stage fails with the validation message); the
final fit runs while every condition keeps at least one usable repeat.

Where the report goes (see ``docs/outputs.md``): a run whose final fit and
validation finished writes its report into ``out`` (replacing the previous one)
and removes ``out/last-failed``; any other run leaves the previous report in
``out`` untouched and writes its own report, naming what failed, into
``out/last-failed``.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..data import Dataset, open_dataset
from ..errors import StageError
from ..io.atomic import atomic_output_dir
from .config import PipelineConfig, load_pipeline
from .cache import shared_file_hashes
from .runner import Stage, StageContext, StageOutcome, run_stages
from .stages import build_stages

__all__ = ["FitRun", "Execution", "execute", "run_fit", "check_stage", "FAILED_DIR"]

#: Sub-folder of the output folder that receives the report of a run that failed.
FAILED_DIR = "last-failed"


@dataclass(frozen=True)
class FitRun:
    """Outcome of :func:`run_fit`.

    ``report_dir`` is where this run's report went: ``out_dir`` when the run
    succeeded, ``out_dir / "last-failed"`` otherwise (the previous report in
    ``out_dir`` is then kept).  ``warnings`` name inputs that dropped out.
    """

    dataset: str
    out_dir: Path
    pipeline: PipelineConfig
    outcomes: dict[str, StageOutcome]
    files: dict[str, Path]
    seconds: float
    report_dir: Path = Path()
    warnings: tuple[str, ...] = ()
    check: Any = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        """True when every stage finished (done or cached) and the fit ran."""
        return self.usable and all(o.status in ("done", "cached") for o in self.outcomes.values())

    @property
    def usable(self) -> bool:
        """True when the final fit and the validation finished (some insertions may have dropped out)."""
        return all(n in self.outcomes and self.outcomes[n].status in ("done", "cached")
                   for n in ("final-fit", "validation"))

    def summary(self) -> str:
        """A few lines for the terminal: fitted values, RMSEs, where the report is."""
        lines = []
        ff, val = self.outcomes.get("final-fit"), self.outcomes.get("validation")
        if ff is not None and ff.status in ("done", "cached"):
            txt = ", ".join(f"{k} = {x:.4g}" for k, x in ff.result.values.items())
            lines.append(f"{self.dataset}: {txt}; RMSE {1e3 * ff.result.fit['rmse_m']:.3f} mm")
        if val is not None and val.status in ("done", "cached") and val.result.validation_rmse_mm is not None:
            lines.append(f"validation RMSE {val.result.validation_rmse_mm:.3f} mm on held-out insertions")
        reused = sum(o.status == "cached" for o in self.outcomes.values())
        if self.usable:
            lines.append(f"report: {self.report_dir / 'report.md'} ({self.seconds:.1f} s; {reused} stage(s) reused)")
        else:
            kept = (self.out_dir / "report.md").exists()
            lines.append(f"run FAILED; {'the previous report in ' + str(self.out_dir) + ' is kept; ' if kept else ''}"
                         f"this run's report: {self.report_dir / 'report.md'} ({self.seconds:.1f} s)")
        return "\n".join(lines)

    def failures(self) -> list[StageOutcome]:
        """Failed and skipped stages."""
        return [o for o in self.outcomes.values() if o.status in ("failed", "skipped")]


def _check(ds: Dataset):
    def run(ctx: StageContext) -> dict:
        from ..data.validation import validate_dataset

        rep = validate_dataset(ds.root)
        return dict(errors=[dict(file=i.file, message=i.message, experiment=i.experiment) for i in rep.errors],
                    warnings=[dict(file=i.file, message=i.message, experiment=i.experiment)
                              for i in rep.warnings],
                    text=rep.format())
    return run


def check_stage(ds: Dataset) -> Stage:
    """The dataset-validation stage (keyed on the bytes of every file of the dataset)."""
    return Stage("dataset-check", _check(ds), inputs=(ds.root,), describe=f"dataset {ds.root}",
                 code=("needle_id.data", "needle_id.pipeline.fit:_check"))


def _check_while_workers_start(ds: Dataset, out_dir: Path, force: bool, ex: Any) -> StageOutcome:
    """The dataset check; with an executor that can start early, its workers start meanwhile.

    The client imports the stage code only after the check: measured here (issue 12), doing
    it during the check competed with the starting workers for the two cores and delayed the
    first stage (16.6 s against 11.7 s); the workers' start is the critical path then.
    """
    if ex is None or not hasattr(ex, "start"):
        return run_stages([check_stage(ds)], out_dir, force=force)["dataset-check"]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1, thread_name_prefix="needle-id-dataset-check") as pool:
        check = pool.submit(run_stages, [check_stage(ds)], out_dir, force=force)
        ex.start()
        return check.result()["dataset-check"]


def _excluded(ds: Dataset, errors: list[dict]) -> tuple[dict[str, str], list[str]]:
    """Insertions with validation errors (id -> message) and the errors that stop the run."""
    kinds = {e.id: e.kind for e in ds.experiments()}
    drop: dict[str, str] = {}
    fatal: list[str] = []
    for e in errors:
        text = f"{e['file']}: {e['message']}"
        if e["experiment"] is not None and kinds.get(e["experiment"]) == "insertion":
            drop.setdefault(e["experiment"], text)
        else:
            fatal.append(text)
    return drop, fatal


def _failing(reason: str):
    def run(ctx: StageContext) -> None:
        raise StageError(f"input failed dataset validation: {reason}")
    return run


def _publish(tmp: Path, out_dir: Path) -> None:
    """Move the report files of ``tmp`` into ``out_dir`` (each file atomically) and drop last-failed."""
    for f in sorted(tmp.iterdir()):
        dst = out_dir / f.name
        if f.is_dir():
            old = out_dir / f".{f.name}.old-{os.getpid()}"
            if dst.exists():
                os.replace(dst, old)
            os.replace(f, dst)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(f, dst)
    tmp.rmdir()
    shutil.rmtree(out_dir / FAILED_DIR, ignore_errors=True)


@dataclass(frozen=True)
class Execution:
    """What :func:`execute` ran: the dataset, pipeline, output folder, stage outcomes, warnings."""

    dataset: Dataset
    pipeline: PipelineConfig
    out_dir: Path
    outcomes: dict[str, StageOutcome]
    warnings: tuple[str, ...]
    check: dict
    seconds: float

    @property
    def usable(self) -> bool:
        """The final fit and validation finished."""
        return all(n in self.outcomes and self.outcomes[n].status in ("done", "cached")
                   for n in ("final-fit", "validation"))


@shared_file_hashes()      # the check and the stage keys read the same files: each is hashed once
def execute(dataset: str | Path, pipeline: str | Path | None, out_dir: Path, *, progress: bool = False,
            force: bool = False, workers: int | None = 1, scheduler: str | None = None,
            executor: Any = None) -> Execution:
    """Validate the dataset, then run (or reuse) every stage below ``out_dir/stages``; writes no report.

    ``workers``, ``scheduler`` and ``executor`` choose where the stages run (see :func:`run_fit`).
    """
    from .executor import default_workers, make_executor

    t0 = time.perf_counter()
    ds = open_dataset(dataset)
    cfg = load_pipeline(pipeline)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    own = executor is None
    if own and workers is None and scheduler is None:
        workers = default_workers()               # one per idle core (docs/scaling.md)
    # a cold run starts its workers now: they boot and import the stage code during the check
    cold = force or not (out_dir / "stages" / "dataset-check" / "stage.json").exists()
    early = make_executor(workers, scheduler) if own and cold else None
    try:
        chk = _check_while_workers_start(ds, out_dir, force, early)
        if chk.status not in ("done", "cached"):
            raise StageError(chk.message.splitlines()[0])
    except BaseException:
        if early is not None:
            early.close()
        raise
    warnings: list[str] = []
    drop, fatal = _excluded(ds, chk.result["errors"])
    stages = build_stages(ds, cfg, out_dir)
    if fatal:
        stages = []
        warnings += [f"dataset validation: {t}" for t in fatal]
    else:
        stages = [Stage(s.name, _failing(drop[s.name[6:]]), s.depends_on, s.inputs, s.settings, s.describe,
                        s.code, s.tolerate) if s.name.startswith("track-") and s.name[6:] in drop else s
                  for s in stages]
    bar: Any = None
    if progress and stages:
        from tqdm import tqdm

        bar = tqdm(total=len(stages), desc=f"needle-id fit {ds.name}", unit="stage", leave=True)

    def tick(name: str, status: str) -> None:
        if bar is not None:
            bar.set_postfix_str(f"{name}: {status}")
            bar.update(1)

    ex = (early or make_executor(workers, scheduler)) if own else executor
    try:
        outcomes = run_stages(stages, out_dir, force=force, progress=tick, executor=ex)
    finally:
        if bar is not None:
            bar.close()
        if own:
            ex.close()
    outcomes = {"dataset-check": chk, **outcomes}
    ff = outcomes.get("final-fit")
    ff_ok = ff is not None and ff.status in ("done", "cached")
    if ff_ok:
        warnings += [f"insertion '{k}' left out of its condition: {v}" for k, v in ff.result.dropped.items()]
    warnings += [o.message.splitlines()[0] for o in outcomes.values() if o.status in ("failed", "skipped")
                 and not (ff_ok and o.name.startswith("track-"))]
    from ..identify.checks import collect_warnings   # issue 9: bounds, weak parameters, design, misfit

    def _ok(name: str) -> Any:
        o = outcomes.get(name)
        return o.result if o is not None and o.status in ("done", "cached") else None
    warnings += collect_warnings(_ok("final-fit"), _ok("validation"), _ok("cutting"))
    return Execution(ds, cfg, out_dir, outcomes, tuple(warnings), chk.result, time.perf_counter() - t0)


def run_fit(dataset: str | Path, pipeline: str | Path | None = None, out: str | Path | None = None, *,
            progress: bool = True, force: bool = False, workers: int | None = 1,
            scheduler: str | None = None, executor: Any = None) -> FitRun:
    """Run the whole chain on one dataset and write its report.

    Parameters
    ----------
    dataset : path
        Raw dataset folder (read-only).
    pipeline : path, optional
        Pipeline file (default: the packaged ``paper-protocol.toml``).
    out : path, optional
        Output folder (default ``reports/<dataset-name>``). Finished stages in
        ``out/stages`` are reused when the bytes they read, their settings and
        their code are unchanged.
    progress : bool
        Show a progress bar (tqdm) on stderr.
    force : bool
        Recompute every stage.
    workers : int, optional
        Dask worker processes for the independent stages (tracking of every
        insertion, the force fits); ``1`` runs them in this process with Dask's
        synchronous scheduler, ``None`` uses one worker per idle core
        (:func:`~needle_id.pipeline.executor.default_workers`).
    scheduler : str, optional
        Address of an existing Dask scheduler instead of a local cluster.
    executor : needle_id.pipeline.executor.Executor, optional
        An executor to reuse (then ``workers`` and ``scheduler`` are ignored; it is not closed).
    """
    t0 = time.perf_counter()
    if out is None:
        out = Path("reports") / open_dataset(dataset).name
    ex = execute(dataset, pipeline, Path(out), progress=progress, force=force, workers=workers,
                 scheduler=scheduler, executor=executor)
    ds, cfg, out_dir, outcomes, warnings, chk = ex.dataset, ex.pipeline, ex.out_dir, ex.outcomes, \
        list(ex.warnings), ex.outcomes["dataset-check"]
    from ..reports.fit_report import write_fit_report

    secs = time.perf_counter() - t0
    if ex.usable:
        tmp = out_dir / f".report-tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        write_fit_report(tmp, ds, cfg, outcomes, secs, stages_dir=out_dir / "stages", warnings=tuple(warnings))
        _publish(tmp, out_dir)
        report_dir = out_dir
    else:
        report_dir = out_dir / FAILED_DIR
        with atomic_output_dir(report_dir) as tmp:
            write_fit_report(tmp, ds, cfg, outcomes, secs, stages_dir=out_dir / "stages",
                             warnings=tuple(warnings))
            (tmp / "dataset-check.txt").write_text(chk.result["text"] + "\n")
    files = {p.name: p for p in sorted(report_dir.iterdir()) if not p.name.startswith(".")
             and p.name not in ("stages", FAILED_DIR)}
    return FitRun(ds.name, out_dir, cfg, outcomes, files, time.perf_counter() - t0, report_dir,
                  tuple(warnings), chk.result)
