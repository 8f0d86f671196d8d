"""Sub-command ``shape-check``: the model's needle shape against real stereo-camera shapes (AMIRo)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ._roots import resolve_root

__all__ = ["DEFAULT_OUT", "DEFAULT_ROOT", "ROOT_ENV", "shape_root", "add_parsers"]

#: Environment variable naming the amiro-fbg-needle folder.
ROOT_ENV = "NEEDLE_ID_SHAPE_ROOT"
#: Tried (relative to the working directory) when neither ROOT nor the variable is given.
DEFAULT_ROOT = Path("../shared/real/amiro-fbg-needle")
DEFAULT_OUT = Path("reports/shape-check")


def shape_root(root: str | os.PathLike | None = None) -> Path:
    """The AMIRo folder: ``root``, else ``$NEEDLE_ID_SHAPE_ROOT``, else :data:`DEFAULT_ROOT`."""
    return resolve_root(root, ROOT_ENV, DEFAULT_ROOT)


def _cmd_shape(args: argparse.Namespace) -> int:
    import warnings

    from ..errors import ImplausibleForceWarning
    from ..identify.shape import ShapeCheckSettings, ShapeModel, analyse_shapes, write_shape_report

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ImplausibleForceWarning)   # F_c is a fitted parameter here
        res = analyse_shapes(shape_root(args.root), ShapeCheckSettings(
            model=ShapeModel(guide_length_m=1e-3 * args.guide_mm)))
    write_shape_report(res, args.out)
    import sys

    for c in res.caveats():
        print(f"shape-check: NOT BACKED: {c}", file=sys.stderr)
    b = res.base
    print(f"shape-check: 4 stops, null RMS {1e3 * res.null_rms_m:.3f} mm, model RMS {1e3 * b.rms_m:.3f} mm "
          f"(K_s {b.params.K_s_N_m2:.3g} N/m^2, F_c {b.params.F_c_N:.3g} N), camera accuracy "
          f"{1e3 * res.camera_sigma_m:.3f} mm; extensions beating it: "
          f"{[n for n in res.extensions if res.beats_noise(n)] or 'none'}; {res.runtime_s:.0f} s; wrote {args.out}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``shape-check [ROOT] --out DIR``."""
    text = ("fit the model's settled needle shape to the AMIRo stereo-camera centrelines "
            "(stepped insertion to 75-90 mm) and report the residual along the length")
    p = sub.add_parser("shape-check", help=text, description=text + ". Results go to "
                       f"{DEFAULT_OUT}/ unless --out is given; the dataset is only read.")
    p.add_argument("root", metavar="ROOT", nargs="?", default=None,
                   help=f"the amiro-fbg-needle folder (default: ${ROOT_ENV}, else {DEFAULT_ROOT})")
    p.add_argument("--out", metavar="DIR", default=str(DEFAULT_OUT),
                   help=f"result folder, written atomically (default {DEFAULT_OUT})")
    p.add_argument("--guide-mm", metavar="MM", type=float, default=0.0,
                   help="length of an entry guide at the phantom surface (default 0: the needle is held by "
                        "the carrier only; the set-up is not documented)")
    p.set_defaults(func=_cmd_shape)
