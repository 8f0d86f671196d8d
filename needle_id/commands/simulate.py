"""Sub-commands ``simulate``, ``convergence`` and ``presets``."""

from __future__ import annotations

import argparse
import warnings

from ._common import depth_list, modes_arg, positive_float

__all__ = ["add_parsers"]


def _add_insertion_args(p: argparse.ArgumentParser) -> None:
    from ..params import needle_preset_names, tissue_preset_names

    p.add_argument("--needle", default="brachytherapy-18G", choices=needle_preset_names(),
                   help="needle preset (default: %(default)s)")
    p.add_argument("--tissue", default="gelatin", choices=tissue_preset_names(),
                   help="tissue preset (default: %(default)s)")
    p.add_argument("--velocity", type=positive_float("velocity"), required=True, metavar="MM_PER_S",
                   help="constant insertion velocity [mm/s]")
    p.add_argument("--depth", type=positive_float("depth"), required=True, metavar="MM",
                   help="final insertion depth [mm]")
    p.add_argument("--rotations", type=depth_list, default=(), metavar="MM[,MM...]",
                   help="depths of 180-degree axial rotations [mm]")
    p.add_argument("--template", action="store_true", help="insert through the grid template")
    p.add_argument("--modes", type=modes_arg, default=4, metavar="N", help="Galerkin modes 1..8 (default 4)")
    p.add_argument("--step-mm", type=positive_float("step-mm"), default=None, metavar="S",
                   help="nominal insertion step [mm]: the step with --stepping fixed, the accuracy level "
                        "of the adaptive steps otherwise (default: converged default 0.2)")
    p.add_argument("--stepping", choices=("adaptive", "fixed"), default="adaptive",
                   help="error-controlled adaptive steps (default) or the fixed graded grid of the "
                        "nominal step")
    p.add_argument("--entry", choices=("ramped", "literal"), default="ramped",
                   help="cutting-force build-up at entry (default: %(default)s)")
    p.add_argument("--no-friction", action="store_true", help="switch LuGre friction off")
    p.add_argument("--out", required=True, metavar="DIR", help="result folder (written atomically)")


def _build_inputs(args: argparse.Namespace):
    import dataclasses

    from ..model import InsertionProfile, RotationSchedule, SimulationSettings
    from ..params import LuGreParams, needle_preset, template_preset, tissue_preset

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=UserWarning)
        needle = needle_preset(args.needle)
        tissue = tissue_preset(args.tissue)
    if args.no_friction:
        tissue = dataclasses.replace(tissue, friction=LuGreParams.none())
    profile = InsertionProfile.constant_velocity(1e-3 * args.velocity, 1e-3 * args.depth)
    rotations = RotationSchedule.at_depths_mm(*args.rotations)
    template = template_preset() if args.template else None
    kw = dict(n_modes=args.modes, entry=args.entry, stepping=args.stepping)
    if args.step_mm is not None:
        kw["step_m"] = 1e-3 * args.step_mm
    settings = SimulationSettings(**kw)
    return needle, tissue, profile, rotations, template, settings


def _cmd_simulate(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import atomic_output_dir, provenance, write_json
    from ..model import simulate

    needle, tissue, profile, rotations, template, settings = _build_inputs(args)
    result = simulate(needle, tissue, profile, rotations=rotations, template=template, settings=settings)
    with atomic_output_dir(args.out) as tmp:
        result.to_pandas().to_csv(tmp / "simulation.csv", index=False, float_format="%.9g")
        meta = dict(result.info)
        meta["inputs_cli"] = dict(needle=args.needle, tissue=args.tissue, velocity_mm_s=args.velocity,
                                  depth_mm=args.depth, rotations_mm=list(args.rotations),
                                  template=args.template, modes=args.modes, entry=args.entry,
                                  friction=not args.no_friction, stepping=args.stepping)
        meta["final_tip_deflection_mm"] = 1e3 * result.final_tip_deflection_m
        meta["provenance"] = provenance()
        write_json(tmp / "simulation.json", meta)
        fig = result.plot()
        fig.savefig(tmp / "simulation.png", dpi=120)
        plt.close(fig)
    info = result.info
    steps = (f"{info['n_steps']} adaptive steps, tolerance {info['tolerance_m']:.3g} m"
             if info["stepping"] == "adaptive" else f"{info['n_steps']} steps of {info['step_mm']:g} mm")
    print(f"final tip deflection {1e3 * result.final_tip_deflection_m:.3f} mm at depth "
          f"{args.depth:g} mm ({steps}, {1e3 * info['run_time_s']:.1f} ms); wrote {args.out}")
    return 0


def _cmd_convergence(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import atomic_output_dir, provenance, write_json
    from ..model.convergence import convergence_study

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
    from ..params import needle_preset, needle_preset_names, tissue_preset, tissue_preset_names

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


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``simulate``, ``convergence`` and ``presets``."""
    p = sub.add_parser("simulate", help="simulate one insertion and write simulation.csv/.json/.png",
                       description="Simulate one constant-velocity insertion with cited presets.")
    _add_insertion_args(p)
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("convergence", help="step and mode convergence tables of one insertion",
                       description=("Final tip deflection against the insertion step and against "
                                    "the number of modes n = 1..8 (cf. the paper's Fig. 8b)."))
    _add_insertion_args(p)
    p.set_defaults(func=_cmd_convergence)

    p = sub.add_parser("presets", help="list the literature parameter presets",
                       description=("List the cited needle and tissue parameter presets (paper Tables I-II "
                                    "and the literature they cite) with their key values."))
    p.set_defaults(func=_cmd_presets)
