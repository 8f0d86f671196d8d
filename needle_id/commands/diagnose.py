"""Sub-command ``diagnose``: where the model misses the data, which effect explains it, how far the gap closes."""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["add_parsers"]


class _LazyDask(cf.Executor):
    """A Dask LocalCluster's executor that starts the cluster at the first submitted task."""

    def __init__(self, n_workers: int) -> None:
        self._n = n_workers
        self._cluster: Any = None
        self._ex: cf.Executor | None = None

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        if self._ex is None:
            from ..pipeline.executor import DaskExecutor

            self._cluster = DaskExecutor(self._n, dashboard=False).start()
            self._ex = self._cluster.client.get_executor(pure=False)
        return self._ex.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = self._ex = None


def _cmd_diagnose(args: argparse.Namespace) -> int:
    from ..data import open_dataset
    from ..diagnose import diagnose
    from ..diagnose.report import write_diagnosis

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(desc="needle-id diagnose: candidates", unit="fit", file=sys.stderr)

    def tick(name: str) -> None:
        if bar is not None:
            bar.set_postfix_str(name)
            bar.update(1)

    # the candidate fits run on a Dask LocalCluster, the executor of `needle-id batch` (one process: in
    # order); it starts at the first candidate, so bad input and a --run-fit fit do not wait for it
    workers: int | _LazyDask = _LazyDask(args.workers) if args.workers > 1 else args.workers
    try:
        d = diagnose(args.dataset, args.fit, args.effects, workers=workers, pipeline=args.pipeline,
                     run_fit=args.run_fit, joint_streams=args.joint_streams, progress=tick)
    finally:
        if bar is not None:
            bar.close()
        if isinstance(workers, _LazyDask):
            workers.shutdown()
    out = Path(args.out) if args.out else (Path(args.fit) if args.fit else Path("reports") /
                                           open_dataset(args.dataset).name) / "diagnosis"
    files = write_diagnosis(d, out)
    for m in d.messages:
        print(f"needle-id: {m.splitlines()[0]}", file=sys.stderr)
    print(d.summary)
    rank = d.to_pandas()
    if len(rank):
        print()
        for _, r in rank.iterrows():
            print(f"  {r.candidate:<40s} held-out RMSE {r.heldout_rmse_mm:7.3f} mm"
                  + ("" if r.candidate == "base" else
                     f"  gap closed {r.gap_closed_pct:5.1f} %  p={r.p:.2g}  dBIC={r.delta_bic:+.1f}"
                     f"  {'SIGNIFICANT' if r.significant else ''}"))
    print(f"\ndiagnosis: {files['md']} (+ .html, .json, figures/; {d.n_calls} simulator calls, {d.seconds:.1f} s)")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``diagnose``."""
    p = sub.add_parser("diagnose", help="sim-to-real gap diagnosis of a fitted dataset",
                       description=("Localise the gap between model and measurements (depth, velocity, "
                                    "rotations, phase, residual structure, every data stream), refit every "
                                    "candidate effect of the catalogue on the calibration insertions and rank "
                                    "them on the held-out ones, and report how far the gap closes. Reuses "
                                    "the finished stages of 'needle-id fit'. See docs/diagnosis.md."))
    p.add_argument("dataset", metavar="DATASET", help="raw dataset folder (manifest.toml)")
    p.add_argument("--fit", metavar="DIR", default=None,
                   help="output folder of 'needle-id fit' (default: reports/<dataset-name>)")
    p.add_argument("--effects", metavar="NAME,...", default=None,
                   help="catalogue effects to test (default: every implemented one)")
    p.add_argument("--workers", type=int, default=2, metavar="N", help="worker processes of the Dask LocalCluster the candidate fits run on (default 2; "
                   "1: one after the other in this process)")
    p.add_argument("--out", metavar="DIR", default=None, help="output folder (default: <fit>/diagnosis)")
    p.add_argument("--pipeline", metavar="FILE", default=None,
                   help="the pipeline file the fit was made with (default: pipelines/paper-protocol.toml)")
    p.add_argument("--run-fit", action="store_true", help="run 'needle-id fit' first when there is no fit output")
    p.add_argument("--joint-streams", action="store_true",
                   help=("score the candidates on every recorded stream (camera tip depth against the robot's, "
                         "base Fx, Fy, Mz) as well as the tip deflection, each weighted by its repeat spread "
                         "(docs/diagnosis.md, section 3)"))
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_diagnose)
