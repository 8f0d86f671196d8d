"""Sub-command ``liver``: friction, cutting, punctures and relaxation of the ex-vivo liver data."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ._roots import resolve_root

__all__ = ["DEFAULT_OUT", "DEFAULT_ROOT", "ROOT_ENV", "liver_root", "add_parsers"]

#: Environment variable naming the liver-axial-force folder.
ROOT_ENV = "NEEDLE_ID_LIVER_ROOT"
#: Tried (relative to the working directory) when neither ROOT nor the variable is given.
DEFAULT_ROOT = Path("../shared/real/liver-axial-force")
DEFAULT_OUT = Path("reports/liver-axial-force")


def liver_root(root: str | os.PathLike | None = None) -> Path:
    """The liver data folder: ``root``, else ``$NEEDLE_ID_LIVER_ROOT``, else :data:`DEFAULT_ROOT`.

    Independent of where needle-id is installed; a missing folder is a clear error.
    """
    return resolve_root(root, ROOT_ENV, DEFAULT_ROOT)


def _cmd_liver(args: argparse.Namespace) -> int:
    from ..identify.liver import analyse_liver

    out = Path(args.out)
    res = analyse_liver(liver_root(args.root), out)
    df = res.to_pandas()
    ok = df[df["status"] == "ok"]
    print(f"liver: {len(ok)}/{len(df)} trials analysed in {res.runtime_s:.1f} s; friction "
          f"{ok['friction_N_per_m'].median():.3g} N/m, cutting {ok['cutting_baseline_N'].median():.3g} N, "
          f"{int(ok['n_punctures'].sum())} punctures, SLS better than Kelvin-Voigt in "
          f"{int((ok['sls_rmse_N'] < ok['kv_rmse_N']).sum())}/{len(ok)} holds; "
          "V_l and m not identifiable; wrote " + str(out))
    for name, row in res.failures().iterrows():
        print(f"  failed {name}: {row['reason']}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``liver [ROOT] --out DIR``."""
    text = ("friction per length, cutting force, punctures and relaxation of the ex-vivo human "
            "liver recordings (de Jong & Dankelman 2017)")
    p = sub.add_parser("liver", help=text, description=text + ". Results go to "
                       f"{DEFAULT_OUT}/ unless --out is given; the dataset is only read.")
    p.add_argument("root", metavar="ROOT", nargs="?", default=None,
                   help=f"the liver-axial-force folder (default: ${ROOT_ENV}, else {DEFAULT_ROOT} "
                        "relative to the working directory)")
    p.add_argument("--out", metavar="DIR", default=str(DEFAULT_OUT),
                   help=f"result folder, written atomically (default {DEFAULT_OUT})")
    p.set_defaults(func=_cmd_liver)
