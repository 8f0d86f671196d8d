"""Sub-commands ``fit`` (the main job) and ``report table1``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_parsers"]


def _cmd_fit(args: argparse.Namespace) -> int:
    from ..pipeline.fit import run_fit

    run = run_fit(args.dataset, args.pipeline, args.out, progress=not args.quiet, force=args.force,
                  workers=args.workers, scheduler=args.scheduler)
    for o in run.failures():
        print(f"needle-id: {o.message.splitlines()[0]}", file=sys.stderr)
    ff = run.outcomes.get("final-fit")
    if ff is not None and ff.result:
        v = ff.result["values"]
        txt = ", ".join(f"{k} = {x:.4g}" for k, x in v.items())
        print(f"{run.dataset}: {txt}; RMSE {1e3 * ff.result['fit']['rmse_m']:.3f} mm")
    val = run.outcomes.get("validation")
    if val is not None and val.result and val.result.get("validation_rmse_mm") is not None:
        print(f"validation RMSE {val.result['validation_rmse_mm']:.3f} mm on held-out insertions")
    print(f"report: {run.out_dir / 'report.md'} ({run.seconds:.1f} s; "
          f"{sum(o.status == 'cached' for o in run.outcomes.values())} stage(s) reused)")
    return 0 if run.ok else 2


def _cmd_table1(args: argparse.Namespace) -> int:
    import pandas as pd

    from ..data import open_dataset
    from ..errors import DatasetError
    from ..io import atomic_output_dir
    from ..reports import table1, to_latex, to_markdown

    if args.catalogue:
        from ..pipeline.catalogue import parse_where, read_catalogue, table1_entries

        if args.datasets:
            raise DatasetError("report table1: give DATASET folders or --catalogue FILE, not both")
        cat = read_catalogue(args.catalogue, parse_where(args.where))
        if cat.empty:
            raise DatasetError(f"no catalogue rows match {' '.join(args.where) or '(all)'}", path=args.catalogue)
        rows = table1_entries(cat)
    elif args.where:
        raise DatasetError("report table1: --where needs --catalogue FILE")
    elif not args.datasets:
        raise DatasetError("report table1: give DATASET folders or --catalogue FILE")
    else:
        rows = []
    for d in args.datasets:
        ds = open_dataset(d)
        params = Path(args.reports) / ds.name / "params.json"
        if not params.exists():
            raise DatasetError(f"no fitted parameters for '{ds.name}' (run 'needle-id fit {d}' first)",
                               path=params)
        rec = {r["parameter"]: r for r in json.loads(params.read_text())["parameters"]}

        def val(k: str):
            r = rec.get(k)
            if r is None:
                return None
            return r["value"] if r.get("identifiable", True) and r["value"] is not None else "not identifiable"

        pj = json.loads(params.read_text())
        rows.append(dict(tissue=ds.name, V_l_m_s=val("limiting_crack_speed_m_s"), K_I0_Pa_sqrt_m=val("K_I0_Pa_sqrt_m"),
                         m=val("crack_exponent_m"), E_Pa=val("youngs_modulus_Pa"),
                         K_s_N_m2=val("stiffness_Ks_N_m2"), C_s_Ns_m2=val("damping_Cs_Ns_m2"),
                         deflection_rmse_m=(pj.get("final_fit") or {}).get("rmse_m"),
                         cutting_rmse_N=(pj.get("cutting") or {}).get("rmse_N")))
    df = table1(rows)
    out = Path(args.out)
    with atomic_output_dir(out) as tmp:
        df.to_csv(tmp / "table1.csv", index=False)
        (tmp / "table1.md").write_text(to_markdown(df))
        (tmp / "table1.tex").write_text(to_latex(df, caption="Identified model parameters", label="tab:table1"))
    print(to_markdown(pd.DataFrame(df)))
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
                   help="pipeline file (default: pipelines/paper-protocol.toml)")
    p.add_argument("--out", metavar="DIR", default=None, help="output folder (default: reports/<dataset-name>)")
    p.add_argument("--force", action="store_true", help="recompute every stage")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from .batch import workers_arg

    p.add_argument("--workers", type=workers_arg, default=None, metavar="N",
                   help="Dask worker processes for the independent stages (default: one per core; "
                        "1: in this process)")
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
