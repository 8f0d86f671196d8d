"""Sub-commands ``fit`` (the main job) and ``report table1``."""

from __future__ import annotations

import argparse
import sys

__all__ = ["add_parsers"]


def _cmd_fit(args: argparse.Namespace) -> int:
    from ..pipeline.fit import run_fit

    run = run_fit(args.dataset, args.pipeline, args.out, progress=not args.quiet, force=args.force,
                  workers=args.workers, scheduler=args.scheduler)
    for w in run.warnings:
        print(f"needle-id: warning: {w}", file=sys.stderr)
    print(run.summary())
    return 0 if run.usable else 2


def _cmd_table1(args: argparse.Namespace) -> int:
    from ..errors import DatasetError
    from ..reports import to_markdown
    from ..reports.table1 import table1_from_reports, write_table1

    if args.catalogue:
        from ..pipeline.catalogue import parse_where, read_catalogue, table1_entries
        from ..reports.tables import table1

        if args.datasets:
            raise DatasetError("report table1: give DATASET folders or --catalogue FILE, not both")
        cat = read_catalogue(args.catalogue, parse_where(args.where))
        if cat.empty:
            raise DatasetError(f"no catalogue rows match {' '.join(args.where) or '(all)'}", path=args.catalogue)
        df = table1(table1_entries(cat))
    elif args.where:
        raise DatasetError("report table1: --where needs --catalogue FILE")
    elif not args.datasets:
        raise DatasetError("report table1: give DATASET folders or --catalogue FILE")
    else:
        df = table1_from_reports(args.datasets, args.reports)
    out = write_table1(df, args.out)
    print(to_markdown(df))
    print(f"wrote {out}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``fit`` and ``report``."""
    p = sub.add_parser("fit", help="the main job: identify all parameters of a dataset and write its report",
                       description=("Friction, cutting and relaxation fits, tip tracking of every insertion, "
                                    "the final fit of K_s and C_s through the simulator, validation on "
                                    "held-out insertions (Tables III, IV) and the report. Finished stages "
                                    "are reused when their inputs are unchanged."))
    p.add_argument("dataset", metavar="DATASET", help="raw dataset folder (manifest.toml)")
    p.add_argument("--pipeline", metavar="FILE", default=None,
                   help="pipeline file (default: the packaged paper-protocol.toml, a copy of "
                        "pipelines/paper-protocol.toml)")
    p.add_argument("--out", metavar="DIR", default=None, help="output folder (default: reports/<dataset-name>); a failed run keeps the "
                        "previous report there and writes its own into DIR/last-failed")
    p.add_argument("--force", action="store_true", help="recompute every stage")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from .batch import workers_arg

    p.add_argument("--workers", type=workers_arg, default=None, metavar="N",
                   help="Dask worker processes for the independent stages (default: one per idle core "
                        "by the load average, at least 1; 1: in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="use an existing Dask scheduler (tcp://host:port) instead of a local cluster")
    p.set_defaults(func=_cmd_fit)

    p = sub.add_parser("report", help="reports across datasets (table1)")
    rs = p.add_subparsers(dest="report_command", metavar="REPORT")
    rs.required = True
    t = rs.add_parser("table1", help="Table I across fitted datasets (CSV, Markdown, LaTeX)")
    t.add_argument("datasets", nargs="*", metavar="DATASET")
    t.add_argument("--catalogue", default=None, metavar="FILE",
                   help="build the table from the results catalogue of 'needle-id batch' instead")
    t.add_argument("--where", action="append", default=[], metavar="KEY=VALUE",
                   help="with --catalogue: only rows whose column KEY equals VALUE (e.g. tissue=gelatin)")
    t.add_argument("--reports", default="reports", metavar="DIR",
                   help="where 'needle-id fit' wrote the reports (default: reports)")
    t.add_argument("--out", default="reports/table1", metavar="DIR", help="output folder")
    t.set_defaults(func=_cmd_table1)
