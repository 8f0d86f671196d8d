"""Sub-commands ``friction``, ``cutting`` and ``relaxation`` (force pipelines of issue 4)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["add_parsers", "default_out", "load_friction_params"]


def default_out(dataset_name: str, stage: str) -> Path:
    """Default result folder of a stage: ``reports/<dataset-name>/<stage>``."""
    return Path("reports") / dataset_name / stage


def load_friction_params(path: str | Path):
    """LuGre parameters from a friction ``parameters.json`` (first experiment)."""
    from ..errors import DatasetError
    from ..params import LuGreParams

    try:
        data = json.loads(Path(path).read_text())
        first = next(iter(data["lugre"].values()))
        return LuGreParams(**first)
    except (OSError, KeyError, StopIteration, TypeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"not a friction parameters.json ({exc})", path=path) from None


def _open(args: argparse.Namespace):
    from ..data import open_dataset

    return open_dataset(args.dataset)


def _cmd_friction(args: argparse.Namespace) -> int:
    from ..identify import run_friction

    ds = _open(args)
    out = Path(args.out) if args.out else default_out(ds.name, "friction")
    fit = run_friction(ds, out)
    p = fit.lugre_params()
    print(f"friction of '{ds.name}': Coulomb {p.coulomb_N_m:.4g} N/m, static {p.static_N_m:.4g} N/m, "
          f"viscous {p.viscous_Ns_m2:.4g} N s/m^2, sigma0 {p.bristle_stiffness_N_m2:.4g} N/m^2; "
          f"RMSE {fit.rmse:.3g} N; wrote {out}")
    return 0


def _cmd_cutting(args: argparse.Namespace) -> int:
    from ..identify import run_cutting, run_friction

    ds = _open(args)
    out = Path(args.out) if args.out else default_out(ds.name, "cutting")
    friction = None
    note = "no friction experiment: cutting force from the zero-length intercept"
    if args.friction:
        friction, note = load_friction_params(args.friction), f"friction from {args.friction}"
    else:
        cached = default_out(ds.name, "friction") / "parameters.json"
        if cached.exists():
            friction, note = load_friction_params(cached), f"friction from {cached}"
        elif ds.experiments(kind="friction"):
            friction = run_friction(ds, default_out(ds.name, "friction")).lugre_params()
            note = "friction fitted first"
    e_fb = None
    if not ds.phantom.get("youngs_modulus_Pa") and ds.experiments(kind="relaxation"):
        # as the paper, E from indentation: the relaxation tests' long-time modulus
        from ..identify import run_relaxation
        from ..identify.runners import relaxation_long_time_modulus

        e_fb = relaxation_long_time_modulus(ds, run_relaxation(ds, default_out(ds.name, "relaxation")))
        note += "; E from the relaxation tests"
    fit = run_cutting(ds, out, friction=friction, youngs_modulus_Pa=e_fb)
    rows = ", ".join(f"{p.name} = {p.value:.4g}" if p.identifiable and p.value is not None
                     else f"{p.name}: not identifiable" for p in fit.parameters)
    print(f"cutting of '{ds.name}' ({note}): {rows}; RMSE {fit.rmse:.3g} N; wrote {out}")
    return 0


def _cmd_relaxation(args: argparse.Namespace) -> int:
    from ..identify import run_relaxation

    ds = _open(args)
    out = Path(args.out) if args.out else default_out(ds.name, "relaxation")
    fits = run_relaxation(ds, out)
    print(f"relaxation of '{ds.name}': {len(fits)} experiment(s) fitted (Kelvin-Voigt and SLS); "
          f"K_s/C_s start values in {out / 'tissue_start.toml'}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``friction``, ``cutting`` and ``relaxation``."""
    for name, func, text in (
        ("friction", _cmd_friction, "LuGre friction from the dataset's friction experiment(s)"),
        ("cutting", _cmd_cutting, "fracture cutting model (V_l, K_I0, m) from the cutting experiments"),
        ("relaxation", _cmd_relaxation, "Kelvin-Voigt and SLS fits of the relaxation experiments; "
                                         "K_s/C_s start values"),
    ):
        p = sub.add_parser(name, help=text, description=text + ". Results go to "
                           "reports/<dataset-name>/" + name + "/ unless --out is given.")
        p.add_argument("dataset", metavar="DATASET", help="dataset folder (with manifest.toml)")
        p.add_argument("--out", metavar="DIR", default=None, help="result folder (written atomically)")
        if name == "cutting":
            p.add_argument("--friction", metavar="FILE", default=None,
                           help="friction parameters.json to subtract (default: the dataset's own fit)")
        p.set_defaults(func=func)
