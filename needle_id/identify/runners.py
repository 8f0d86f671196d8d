"""Dataset-level runners: friction, cutting and relaxation identification of a dataset.

Each runner reads a :class:`needle_id.data.Dataset` (read-only), fits, returns the
fit in memory and, when given an output folder, writes atomically into it: ``parameters.json`` (values,
uncertainties, units, provenance with input file hashes), ``report.md`` and
the plots (PNG). Missing experiments, too short trials or a single velocity give
a :class:`~needle_id.errors.StageError` naming the stage and the input.
"""

from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import NeedleIdError, StageError
from ..io import atomic_output_dir, provenance, write_json
from ..params import LuGreParams
from ._fitresult import markdown_report
from .cutting import CuttingFit, CuttingTrial, cutting_force_from_trials, fit_cutting
from .friction import FrictionFit, fit_lugre
from .relaxation import (
    RelaxationFit,
    fit_relaxation,
    start_values_for_tissue,
    write_tissue_start_file,
)

if TYPE_CHECKING:  # pragma: no cover
    from ..data import Dataset, Experiment

__all__ = ["combine_friction_fits", "run_cutting", "run_friction", "run_relaxation", "relaxation_long_time_modulus",
           "relaxation_modulus_rel_sd", "relaxation_start_values"]


def _experiments(dataset: Dataset, kind: str, stage: str) -> list[Experiment]:
    exps = dataset.experiments(kind=kind)
    if not exps:
        raise StageError(f"{stage}: dataset '{dataset.name}' ({dataset.root}) has no '{kind}' experiment")
    return exps


def _inputs(exps: list[Experiment], keys: tuple[str, ...]) -> list[Path]:
    return [Path(e.file(k)) for e in exps for k in keys]


def _robot_ft(exp: Experiment) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot time, position [m] and the F/T axial force interpolated to the robot clock."""
    robot, ft = exp.load_robot(), exp.load_ft()
    t = robot["time_s"].to_numpy(float)
    keep = (t >= ft["time_s"].iloc[0]) & (t <= ft["time_s"].iloc[-1])
    t = t[keep]
    x = 1e-3 * robot["position_mm"].to_numpy(float)[keep]
    f = np.interp(t, ft["time_s"].to_numpy(float), ft["Fx_N"].to_numpy(float))
    return t, x, f


def _save(fig_owner: Any, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    ax = fig_owner.plot()
    ax.figure.tight_layout()
    ax.figure.savefig(path, dpi=120)
    plt.close(ax.figure)
    return path.name


@contextlib.contextmanager
def _maybe_output(out_dir: str | os.PathLike | None):
    """``atomic_output_dir(out_dir)``, or ``None`` (write nothing) when no folder is given."""
    if out_dir is None:
        yield None
        return
    with atomic_output_dir(out_dir) as out:
        yield out


def _write(out: Path | None, title: str, fits: dict, payload: dict, inputs: list[Path],
           plots: dict[str, Any]) -> None:
    if out is None:
        return
    for name, owner in plots.items():
        _save(owner, out / name)
    write_json(out / "parameters.json", dict(payload, provenance=provenance(inputs)))
    extra = ["## Inputs", ""] + [f"- `{p}`" for p in inputs] + ["", "## Plots", ""] + \
        [f"![{n}]({n})" for n in plots]
    (out / "report.md").write_text(markdown_report(title, fits, extra=extra))


def combine_friction_fits(fits: list[FrictionFit]) -> FrictionFit:
    """One friction result from the fits of several friction trials.

    Each parameter is the mean over the trials where it is identified; its standard error
    is the larger of the between-trial sd / sqrt(n) and the trials' own standard errors
    / sqrt(n) (each trial has its own friction level, which one trial's white-noise error
    cannot show). The map, RMSE and plot are the first trial's; a note names the trials.
    One fit is returned with a note on each parameter it identified: its standard error is
    that trial's own, without the trial-to-trial scatter one trial cannot show.
    """
    import dataclasses

    if len(fits) == 1:
        from .trial_friction import ONE_TRIAL_NOTE

        one = fits[0]
        params = tuple(dataclasses.replace(p, note=(p.note + "; " if p.note else "") + ONE_TRIAL_NOTE)
                       if p.value is not None and p.identifiable else p for p in one.parameters)
        return dataclasses.replace(one, parameters=params)
    first = fits[0]
    params = []
    for k, p in enumerate(first.parameters):
        rows = [f.parameters[k] for f in fits if f.parameters[k].value is not None and f.parameters[k].identifiable]
        if not rows:
            params.append(p)
            continue
        vals = np.array([r.value for r in rows], float)
        n = vals.size
        se_own = [r.stderr for r in rows if r.stderr is not None and math.isfinite(r.stderr)]
        sd_between = float(vals.std(ddof=1)) / math.sqrt(n) if n > 1 else math.inf
        se_w = math.sqrt(float(np.mean(np.square(se_own))) / n) if se_own else math.inf
        se = max(sd_between, se_w) if n > 1 or se_own else None
        se = se if se is not None and math.isfinite(se) else (sd_between if math.isfinite(sd_between) else None)
        params.append(dataclasses.replace(p, value=float(vals.mean()), stderr=se, ci95=(None, None),
                                          note=(p.note + "; " if p.note else "") + f"mean of {n} friction trials"))
    return dataclasses.replace(first, parameters=tuple(params),
                               notes=tuple(first.notes) + (f"friction: mean of {len(fits)} trials",))


def run_friction(dataset: Dataset, out_dir: str | os.PathLike | None = None) -> FrictionFit:
    """Fit LuGre friction to every ``friction`` experiment and combine them
    (:func:`combine_friction_fits`); report the first one's plot.

    Inserted length is the carrier position (tip depth below the surface).
    """
    stage = "friction identification"
    exps = _experiments(dataset, "friction", stage)
    fits: dict[str, FrictionFit] = {}
    for e in exps:
        try:
            t, x, f = _robot_ft(e)
            # friction only: the needle moves inside its own path once it has reached
            # its deepest point (a pre-insertion before the sine cuts tissue)
            i0 = int(np.argmax(x >= x.max() - 1e-6))
            t, x, f = t[i0:], x[i0:], f[i0:]
            fits[e.id] = fit_lugre(t, x, f, np.clip(x, 0.0, None))
        except NeedleIdError as exc:
            raise StageError(f"{stage}: experiment '{e.id}' of '{dataset.name}': {exc}") from exc
    combined = combine_friction_fits(list(fits.values()))
    with _maybe_output(out_dir) as out:
        first = next(iter(fits.values()))
        _write(out, f"Friction identification: {dataset.name}", fits,
               {"stage": "friction", "dataset": dataset.name,
                    "fits": {k: v.to_dict() for k, v in fits.items()},
                    "lugre": {k: vars(v.lugre_params()) for k, v in fits.items()},
                    "combined": combined.to_dict(), "lugre_combined": vars(combined.lugre_params())},
               _inputs(exps, ("ft", "robot")), {"friction_velocity_map.png": first})
    return combined


def run_cutting(dataset: Dataset, out_dir: str | os.PathLike | None = None, *,
                friction: LuGreParams | FrictionFit | None = None,
                youngs_modulus_Pa: float | None = None,
                youngs_modulus_rel_sd: float | None = None,
                friction_removal: str = "intercept") -> CuttingFit:
    """Cutting force per velocity and the fracture-model fit of the ``cutting`` experiments.

    E comes from the manifest's ``[phantom] youngs_modulus_Pa``; when the manifest
    has none, ``youngs_modulus_Pa`` (e.g. from the relaxation fits) is used.  E
    only scales the reported K_I0: the cutting force depends on K_I0^2 / E'.
    ``youngs_modulus_rel_sd`` (with the relaxation E; see
    :func:`relaxation_modulus_rel_sd`) widens K_I0's standard error and interval
    by E's uncertainty; it does not touch the fitted force.

    ``friction_removal="intercept"`` (default, issue 9): each trial's cutting force is
    the intercept at zero inserted length of its own force-length line, so the single
    friction trial's error (and the trial-to-trial friction scatter) does not enter the
    cutting force; ``friction`` is then the reference of each trial's friction slope
    (:func:`~needle_id.identify.trial_friction.friction_between_trials`). ``"lugre"``
    subtracts ``L q_ss(V)`` of ``friction`` instead (docs/identification.md compares them).
    The pipeline's ``[cutting] friction_removal`` sets it.
    """
    stage = "cutting identification"
    exps = _experiments(dataset, "cutting", stage)
    needle = dataset.needle()
    ph = dict(dataset.phantom)
    e_source = "manifest"
    if not ph.get("youngs_modulus_Pa"):
        if youngs_modulus_Pa is None:
            raise StageError(f"{stage}: dataset '{dataset.name}' gives no phantom youngs_modulus_Pa")
        ph["youngs_modulus_Pa"], e_source = float(youngs_modulus_Pa), "relaxation fits"
    e_rel_sd = float(youngs_modulus_rel_sd or 0.0) if e_source == "relaxation fits" else 0.0
    fr = friction.lugre_params() if isinstance(friction, FrictionFit) else friction
    trials = []
    for e in exps:
        t, x, f = _robot_ft(e)
        s = e.settings
        trials.append(CuttingTrial(t, x, f, 1e-3 * float(s["velocity_mm_s"]), label=e.id,
                                   needle_length_m=1e-3 * float(s.get("needle_length_mm", np.inf))))
    try:
        data = cutting_force_from_trials(trials, fr, bevel_length_m=needle.bevel_length_m,
                                         friction_removal=friction_removal)
        fit = fit_cutting(data, float(ph["youngs_modulus_Pa"]), float(ph.get("poisson_ratio") or 0.49),
                          needle.effective_cutting_width_m, needle.bevel_angle_deg,
                          youngs_modulus_rel_sd=e_rel_sd)
    except NeedleIdError as exc:
        raise StageError(f"{stage}: dataset '{dataset.name}': {exc}") from exc
    if data.velocity_m_s.size < 2:
        raise StageError(f"{stage}: dataset '{dataset.name}' tests a single velocity "
                         f"({1e3 * data.velocity_m_s[0]:.3g} mm/s): V_l and m are not identifiable")
    with _maybe_output(out_dir) as out:
        if out is not None:
            data.to_pandas().to_csv(out / "cutting_force_per_velocity.csv", index=False)
        _write(out, f"Cutting identification: {dataset.name}", {"cutting": fit},
               {"stage": "cutting", "dataset": dataset.name, "fit": fit.to_dict(),
                "youngs_modulus_Pa": float(ph["youngs_modulus_Pa"]), "youngs_modulus_source": e_source,
                    "per_velocity": data.to_pandas().to_dict(orient="list"), "trials": list(data.trials)},
               _inputs(exps, ("ft", "robot")), {"cutting_force_vs_velocity.png": fit})
    return fit


def run_relaxation(dataset: Dataset, out_dir: str | os.PathLike | None = None) -> list[RelaxationFit]:
    """Kelvin-Voigt and SLS fits of the ``relaxation`` experiments, and the K_s/C_s start file."""
    stage = "relaxation identification"
    exps = _experiments(dataset, "relaxation", stage)
    fits: dict[str, RelaxationFit] = {}
    for e in exps:
        try:
            d = e.load_force()
            s = e.settings
            radius = (0.5e-3 * float(s["indenter_diameter_mm"])
                      if s.get("indenter", "flat") == "flat" and s.get("indenter_diameter_mm") else None)
            fits[e.id] = fit_relaxation(d["time_s"].to_numpy(float),
                                        1e-3 * d["indenter_position_mm"].to_numpy(float),
                                        d["force_N"].to_numpy(float), indenter_radius_m=radius,
                                        poisson_ratio=float(dataset.phantom.get("poisson_ratio") or 0.49),
                                        n_terms="auto")
        except NeedleIdError as exc:
            raise StageError(f"{stage}: experiment '{e.id}' of '{dataset.name}': {exc}") from exc
    inputs = _inputs(exps, ("force",))
    sv = relaxation_start_values(dataset, list(fits.values()))
    with _maybe_output(out_dir) as out:
        plots = {f"relaxation_{k}.png": v for k, v in fits.items()}
        sections = {f"{k} Kelvin-Voigt": v for k, v in fits.items()}
        sections.update({f"{k} {v.sls.model}": v.sls for k, v in fits.items()})
        _write(out, f"Relaxation identification: {dataset.name}", sections,
               {"stage": "relaxation", "dataset": dataset.name,
                    "fits": {k: {"kelvin_voigt": v.to_dict(), "sls": v.sls.to_dict(), "rmse_ratio": v.rmse_ratio}
                          for k, v in fits.items()}, "tissue_start_values": sv},
               inputs, plots)
        if out is not None:
            write_tissue_start_file(out / "tissue_start.toml", sv, inputs=inputs)
    return list(fits.values())


def relaxation_start_values(dataset: Dataset, fits: list[RelaxationFit]) -> dict[str, Any]:
    """K_s and C_s start values and bounds for the final fit from the relaxation fits.

    The same dictionary :func:`run_relaxation` writes to ``tissue_start.toml``
    (see :func:`needle_id.identify.relaxation.start_values_for_tissue`).
    """
    try:
        return start_values_for_tissue(list(fits), tissue=dataset.phantom.get("tissue"),
                                       youngs_modulus_Pa=dataset.phantom.get("youngs_modulus_Pa"))
    except NeedleIdError as exc:
        raise StageError(f"relaxation identification: dataset '{dataset.name}': {exc}") from exc


def _long_time_moduli(dataset: Dataset, fits: list[RelaxationFit]) -> list[tuple[float, float | None]]:
    """(E_inf, stderr) [Pa] per relaxation fit with a known flat indenter (Sneddon)."""
    nu = float(dataset.phantom.get("poisson_ratio") or 0.49)
    vals = []
    for exp, f in zip(dataset.experiments(kind="relaxation"), fits):
        dia = exp.settings.get("indenter_diameter_mm")
        k = next((p for p in f.sls.parameters if p.name == "k_inf_N_m"), None)
        if dia and k is not None and k.value:
            conv = (1 - nu**2) / (2 * 0.5e-3 * float(dia))
            vals.append((k.value * conv, None if k.stderr is None else k.stderr * conv))
    return vals


def relaxation_long_time_modulus(dataset: Dataset, fits: list[RelaxationFit]) -> float | None:
    """Mean long-time Young's modulus [Pa] of the SLS/Prony fits (Sneddon, flat indenter).

    Used as E of the cutting model when the manifest gives none, as the paper
    takes E from indentation.  ``None`` when no indenter diameter is known.
    The fits of :func:`run_relaxation` choose their number of Prony arms (BIC):
    a single arm overestimates E when the hold is short against the slowest
    relaxation.
    """
    vals = _long_time_moduli(dataset, fits)
    return float(np.mean([v for v, _ in vals])) if vals else None


def relaxation_modulus_rel_sd(dataset: Dataset, fits: list[RelaxationFit]) -> float | None:
    """Relative standard deviation of :func:`relaxation_long_time_modulus`.

    ``sqrt(sum se_i^2 / n^2 + s^2 / n)``: the fits' own standard errors of the mean
    plus the scatter between the tests (``s``, sample sd over the depths, when
    there are two or more), so a depth-dependent bias of the model shows up as
    uncertainty.  ``None`` when no modulus or standard error is available.
    """
    vals = _long_time_moduli(dataset, fits)
    if not vals or any(se is None or not np.isfinite(se) for _, se in vals):
        return None
    e = np.array([v for v, _ in vals])
    se = np.array([s for _, s in vals], float)
    n = e.size
    var = float(np.sum(se**2)) / n**2 + (float(np.var(e, ddof=1)) / n if n > 1 else 0.0)
    return math.sqrt(var) / float(np.mean(e))
