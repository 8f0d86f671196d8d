"""Sub-command ``batch``: fit many datasets as one Dask graph."""

from __future__ import annotations

import argparse
import sys

__all__ = ["add_parsers", "workers_arg"]


def workers_arg(text: str) -> int:
    """argparse type: a number of workers >= 1."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"workers must be an integer >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"workers must be >= 1, got {n}")
    return n


def _cmd_batch(args: argparse.Namespace) -> int:
    from ..errors import NeedleIdError
    from ..pipeline.batch import read_dataset_list, run_batch

    datasets = list(args.datasets)
    if args.list:
        datasets += read_dataset_list(args.list)
    if not datasets:
        raise NeedleIdError("batch: give DATASET folders or --list FILE")
    run = run_batch(datasets, args.pipeline, args.out, workers=args.workers, scheduler=args.scheduler,
                    catalogue=args.catalogue, diagnose=args.diagnose, force=args.force,
                    progress=not args.quiet)
    n_ok = sum(d.ok for d in run.datasets)
    print(f"needle-id batch: {n_ok} of {len(run.datasets)} dataset(s) fitted in {run.seconds:.1f} s "
          f"({run.executor})")
    for d in run.datasets:
        n_cached = sum(o.status == "cached" for o in d.outcomes.values())
        n_done = sum(o.status == "done" for o in d.outcomes.values())
        if d.ok:
            print(f"  ok      {d.name}: {n_done} stage(s) run, {n_cached} reused; {d.catalogue_rows} "
                  f"catalogue row(s); report {d.out_dir / 'report.md'}")
        else:
            print(f"  FAILED  {d.name} ({d.path}):")
            for e in d.errors:
                print(f"          {e}")
            if d.out_dir is not None:
                print(f"          log: {d.out_dir / 'batch.log'}")
    print(f"catalogue: {run.catalogue}\nsummary: {run.summary_file}")
    if not run.ok:
        print(f"needle-id: {len(run.datasets) - n_ok} dataset(s) failed (see the summary)", file=sys.stderr)
    return 0 if run.ok else 2


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``batch``."""
    p = sub.add_parser(
        "batch", help="fit many datasets on a Dask cluster, with a results catalogue",
        description=("Runs 'needle-id fit' for every dataset as one Dask graph (stages as tasks, "
                     "their content keys as task keys): independent stages of all datasets run in "
                     "parallel, finished stages are reused, a failing dataset does not stop the others. "
                     "Reports go to OUT/<dataset>/ with a batch.log; every identified parameter goes "
                     "to the catalogue (OUT/catalogue.sqlite)."))
    p.add_argument("datasets", nargs="*", metavar="DATASET", help="raw dataset folders (read in place)")
    p.add_argument("--list", metavar="FILE", default=None,
                   help="text file with one dataset folder a line (relative to the file)")
    p.add_argument("--pipeline", metavar="FILE", default=None,
                   help="pipeline file (default: pipelines/paper-protocol.toml)")
    p.add_argument("--diagnose", action="store_true", help="also run the sim-to-real diagnosis of every fitted dataset "
                                                              "(into OUT/<dataset>/diagnosis/)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=workers_arg, default=None, metavar="N",
                   help="local Dask worker processes (default: one per core; 1: in this process)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler, tcp://host:port (workers must see the same paths)")
    p.add_argument("--out", default="reports", metavar="DIR", help="output root (default: reports)")
    p.add_argument("--catalogue", default=None, metavar="FILE",
                   help="results catalogue (default: OUT/catalogue.sqlite)")
    p.add_argument("--force", action="store_true", help="recompute every stage")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_batch)
