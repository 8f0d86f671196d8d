"""Sub-command ``catalogue``: list and filter the results catalogue."""

from __future__ import annotations

import argparse

__all__ = ["add_parsers"]


def _cmd_catalogue(args: argparse.Namespace) -> int:
    import pandas as pd

    from ..pipeline.catalogue import parse_where, read_catalogue

    df = read_catalogue(args.catalogue, parse_where(args.where))
    if args.csv:
        df.to_csv(args.csv, index=False)
        print(f"wrote {args.csv} ({len(df)} row(s))")
        return 0
    cols = [c for c in ("dataset", "pipeline", "parameter", "value", "stderr", "ci_low", "ci_high", "unit",
                        "identifiable") if c in df.columns] if not args.all_columns else list(df.columns)
    with pd.option_context("display.max_rows", None, "display.max_columns", None, "display.width", 200):
        print(df[cols].to_string(index=False) if len(df) else "(no rows match)")
    print(f"{len(df)} row(s), {df['dataset'].nunique() if len(df) else 0} dataset(s) in {args.catalogue}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``catalogue``."""
    p = sub.add_parser("catalogue", help="list and filter the results catalogue of 'needle-id batch'",
                       description=("Every identified parameter of every dataset (SQLite; read it in Python "
                                    "with pandas.read_sql). Filter with --where column=value, e.g. "
                                    "--where tissue=gelatin --where parameter=stiffness_Ks_N_m2."))
    p.add_argument("--catalogue", default="reports/catalogue.sqlite", metavar="FILE",
                   help="the catalogue file (default: reports/catalogue.sqlite)")
    p.add_argument("--where", action="append", default=[], metavar="KEY=VALUE",
                   help="keep rows whose column KEY equals VALUE (repeatable)")
    p.add_argument("--all-columns", action="store_true", help="show every column (provenance too)")
    p.add_argument("--csv", metavar="FILE", default=None, help="write the rows as CSV instead")
    p.set_defaults(func=_cmd_catalogue)
