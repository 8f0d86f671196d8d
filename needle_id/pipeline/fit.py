"""``needle-id fit``: from a raw dataset to identified parameters and a report."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..data import open_dataset
from .config import PipelineConfig, load_pipeline
from .runner import StageOutcome, run_stages
from .stages import build_stages

__all__ = ["FitRun", "run_fit"]


@dataclass(frozen=True)
class FitRun:
    """Outcome of :func:`run_fit`."""

    dataset: str
    out_dir: Path
    pipeline: PipelineConfig
    outcomes: dict[str, StageOutcome]
    files: dict[str, Path]
    seconds: float

    @property
    def ok(self) -> bool:
        """True when every stage finished (done or cached)."""
        return all(o.status in ("done", "cached") for o in self.outcomes.values())

    def failures(self) -> list[StageOutcome]:
        """Failed and skipped stages."""
        return [o for o in self.outcomes.values() if o.status in ("failed", "skipped")]


def run_fit(dataset: str | Path, pipeline: str | Path | None = None, out: str | Path | None = None, *,
            progress: bool = True, force: bool = False, workers: int | None = 1,
            scheduler: str | None = None, executor: Any = None) -> FitRun:
    """Run the whole chain on one dataset and write its report.

    Parameters
    ----------
    dataset : path
        Raw dataset folder (read-only).
    pipeline : path, optional
        Pipeline file (default ``pipelines/paper-protocol.toml``).
    out : path, optional
        Output folder (default ``reports/<dataset-name>``). Finished stages in
        ``out/stages`` are reused when their inputs are unchanged.
    progress : bool
        Show a progress bar (tqdm) on stderr.
    force : bool
        Recompute every stage.
    workers : int, optional
        Dask worker processes for the independent stages (tracking of every
        insertion, the force fits); ``1`` runs them in this process with Dask's
        synchronous scheduler, ``None`` uses one worker per core.
    scheduler : str, optional
        Address of an existing Dask scheduler instead of a local cluster.
    executor : needle_id.pipeline.executor.Executor, optional
        An executor to reuse (then ``workers`` and ``scheduler`` are ignored; it is not closed).
    """
    t0 = time.perf_counter()
    ds = open_dataset(dataset)
    cfg = load_pipeline(pipeline)
    out_dir = Path(out) if out is not None else Path("reports") / ds.name
    stages = build_stages(ds, cfg, out_dir)
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(stages), desc=f"needle-id fit {ds.name}", unit="stage", leave=True)

    def tick(name: str, status: str) -> None:
        if bar is not None:
            bar.set_postfix_str(f"{name}: {status}")
            bar.update(1)

    from .executor import make_executor

    own = executor is None
    ex = make_executor(workers, scheduler) if own else executor
    try:
        outcomes = run_stages(stages, out_dir, force=force, progress=tick, executor=ex)
    finally:
        if bar is not None:
            bar.close()
        if own:
            ex.close()
    from ..reports.fit_report import write_fit_report

    secs = time.perf_counter() - t0
    files = write_fit_report(out_dir, ds, cfg, outcomes, secs)
    return FitRun(ds.name, out_dir, cfg, outcomes, files, time.perf_counter() - t0)
