"""Command line interface: ``needle-id <command> ...``.

Every command exits 0 on success and prints a one-line ``needle-id: error:``
message with a non-zero exit code on bad input.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, Sequence

from . import __version__
from .errors import NeedleIdError

__all__ = ["main", "build_parser"]


def _positive_float(name: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {text!r}")
        return value
    return parse


def _depth_list(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"rotations must be comma-separated depths in mm, got {text!r}") from None
    return vals


def _modes(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"modes must be an integer 1..8, got {text!r}") from None
    if not 1 <= n <= 8:
        raise argparse.ArgumentTypeError(f"modes must be in 1..8, got {n}")
    return n


def _add_insertion_args(p: argparse.ArgumentParser) -> None:
    from .params import needle_preset_names, tissue_preset_names

    p.add_argument("--needle", default="brachytherapy-18G", choices=needle_preset_names(),
                   help="needle preset (default: %(default)s)")
    p.add_argument("--tissue", default="gelatin", choices=tissue_preset_names(),
                   help="tissue preset (default: %(default)s)")
    p.add_argument("--velocity", type=_positive_float("velocity"), required=True, metavar="MM_PER_S",
                   help="constant insertion velocity [mm/s]")
    p.add_argument("--depth", type=_positive_float("depth"), required=True, metavar="MM",
                   help="final insertion depth [mm]")
    p.add_argument("--rotations", type=_depth_list, default=(), metavar="MM[,MM...]",
                   help="depths of 180-degree axial rotations [mm]")
    p.add_argument("--template", action="store_true", help="insert through the grid template")
    p.add_argument("--modes", type=_modes, default=4, metavar="N", help="Galerkin modes 1..8 (default 4)")
    p.add_argument("--step-mm", type=_positive_float("step-mm"), default=None, metavar="S",
                   help="nominal insertion step [mm] (default: converged default 0.2)")
    p.add_argument("--entry", choices=("ramped", "literal"), default="ramped",
                   help="cutting-force build-up at entry (default: %(default)s)")
    p.add_argument("--no-friction", action="store_true", help="switch LuGre friction off")
    p.add_argument("--out", required=True, metavar="DIR", help="result folder (written atomically)")


def _build_inputs(args: argparse.Namespace):
    import dataclasses

    from .model import InsertionProfile, RotationSchedule, SimulationSettings
    from .params import LuGreParams, needle_preset, template_preset, tissue_preset

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=UserWarning)
        needle = needle_preset(args.needle)
        tissue = tissue_preset(args.tissue)
    if args.no_friction:
        tissue = dataclasses.replace(tissue, friction=LuGreParams.none())
    profile = InsertionProfile.constant_velocity(1e-3 * args.velocity, 1e-3 * args.depth)
    rotations = RotationSchedule.at_depths_mm(*args.rotations)
    template = template_preset() if args.template else None
    kw = dict(n_modes=args.modes, entry=args.entry)
    if args.step_mm is not None:
        kw["step_m"] = 1e-3 * args.step_mm
    settings = SimulationSettings(**kw)
    return needle, tissue, profile, rotations, template, settings


def _cmd_simulate(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import atomic_output_dir, provenance, write_json
    from .model import simulate

    needle, tissue, profile, rotations, template, settings = _build_inputs(args)
    result = simulate(needle, tissue, profile, rotations=rotations, template=template, settings=settings)
    with atomic_output_dir(args.out) as tmp:
        result.to_pandas().to_csv(tmp / "simulation.csv", index=False, float_format="%.9g")
        meta = dict(result.info)
        meta["inputs_cli"] = dict(needle=args.needle, tissue=args.tissue, velocity_mm_s=args.velocity,
                                  depth_mm=args.depth, rotations_mm=list(args.rotations),
                                  template=args.template, modes=args.modes, entry=args.entry,
                                  friction=not args.no_friction)
        meta["final_tip_deflection_mm"] = 1e3 * result.final_tip_deflection_m
        meta["provenance"] = provenance()
        write_json(tmp / "simulation.json", meta)
        fig = result.plot()
        fig.savefig(tmp / "simulation.png", dpi=120)
        plt.close(fig)
    print(f"final tip deflection {1e3 * result.final_tip_deflection_m:.3f} mm at depth "
          f"{args.depth:g} mm ({result.info['n_steps']} steps of {result.info['step_mm']:g} mm, "
          f"{1e3 * result.info['run_time_s']:.0f} ms); wrote {args.out}")
    return 0


def _cmd_convergence(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import atomic_output_dir, provenance, write_json
    from .model.convergence import convergence_study

    needle, tissue, profile, rotations, template, settings = _build_inputs(args)
    study = convergence_study(needle, tissue, profile, rotations=rotations, template=template,
                              settings=settings)
    with atomic_output_dir(args.out) as tmp:
        study.steps.to_csv(tmp / "step_convergence.csv", index=False, float_format="%.6g")
        study.modes.to_csv(tmp / "mode_convergence.csv", index=False, float_format="%.6g")
        fig = study.plot()
        fig.savefig(tmp / "convergence.png", dpi=120)
        plt.close(fig)
        write_json(tmp / "convergence.json", dict(label=study.label, provenance=provenance()))
    print(study.steps.to_string(index=False))
    print(study.modes.to_string(index=False))
    print(f"wrote {args.out}")
    return 0


def _cmd_presets(args: argparse.Namespace) -> int:
    from .params import needle_preset, needle_preset_names, tissue_preset, tissue_preset_names

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        print("needles:")
        for name in needle_preset_names():
            p = needle_preset(name)
            print(f"  {name:20s} E = {p.youngs_modulus_Pa:.3g} Pa, l = {p.length_m:g} m, "
                  f"A = {p.area_m2:.4g} m^2, I = {p.second_moment_m4:.4g} m^4")
            print(f"  {'':20s} {p.notes}")
        print("tissues:")
        for name in tissue_preset_names():
            t = tissue_preset(name)
            print(f"  {name:20s} K_s = {t.stiffness_Ks_N_m2:.4g} N/m^2, C_s = {t.damping_Cs_Ns_m2:.4g} "
                  f"N s/m^2, K_I0 = {t.K_I0_Pa_sqrt_m:.4g} Pa sqrt(m)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``needle-id``."""
    parser = argparse.ArgumentParser(
        prog="needle-id",
        description=("Identify the parameters of the two-body needle-tissue model from lab "
                     "recordings, and simulate insertions with it."),
    )
    parser.add_argument("--version", action="version", version=f"needle-id {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("simulate", help="simulate one insertion and write simulation.csv/.json/.png",
                       description="Simulate one constant-velocity insertion with cited presets.")
    _add_insertion_args(p)
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("convergence", help="step and mode convergence tables of one insertion",
                       description=("Final tip deflection against the insertion step and against "
                                    "the number of modes n = 1..8 (cf. the paper's Fig. 8b)."))
    _add_insertion_args(p)
    p.set_defaults(func=_cmd_convergence)

    p = sub.add_parser("presets", help="list the literature parameter presets")
    p.set_defaults(func=_cmd_presets)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except NeedleIdError as exc:
        print(f"needle-id: error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, PermissionError, IsADirectoryError) as exc:
        print(f"needle-id: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
