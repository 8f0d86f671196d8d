"""The final fit as the pipeline runs it: data-driven starts, propagated cutting uncertainty,
experiment-design advice and the repeat spread the validation is judged against.

Called from :mod:`needle_id.pipeline.stages` (``final-fit``); all logic lives here.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import ParameterError
from .chain import cutting_nuisance
from .checks import pooled_spread_mm
from .design import cutting_design, design_advice_lines
from .final_fit import TissueFit, fit_tissue
from .insertion_force import InsertionForceRecord, attach_insertion_forces
from .problem import FITTABLE_PARAMETERS, DeflectionMeasurement, DeflectionProblem
from .starts import scan_start
from .tissue_design import TARGET_REL_HALF_WIDTH, tissue_design, tissue_design_lines

__all__ = ["run_final_fit", "FORCE_ITERATIONS", "FORCE_TOLERANCE"]

#: Refits after re-correcting the measured forces' tip slope at the optimum (at most).
FORCE_ITERATIONS = 3
#: Largest relative change of a condition's measured force that ends the refits.
FORCE_TOLERANCE = 2e-3


def _fit_with_measured_forces(law_problem: DeflectionProblem, law_fit: TissueFit,
                              records: Mapping[str, Sequence[InsertionForceRecord]], scan: Any, nuis: Any,
                              seed: int, profile_intervals: bool
                              ) -> tuple[DeflectionProblem, TissueFit, list[dict[str, Any]], str, int]:
    """Refit with each condition's measured cutting force, starting from the cutting-law fit.

    The forces' tip-slope correction is taken at the current optimum (first the law fit's),
    then refitted, until no condition's force changes by more than :data:`FORCE_TOLERANCE`
    (at most :data:`FORCE_ITERATIONS` refits). The law fit is a far better point for the
    correction than the start scan (on family-01 the scan's point left the forces 4-11 %
    high; on family-11, V_l close to the fastest insertion, the simulator refused it).
    ``law_fit`` may be a point estimate only (``fit_tissue(point_only=True)``: no intervals,
    profile or guard, which the refit makes); a refit the simulator refuses then keeps
    the law fit, refitted from its optimum with intervals, with the reason in the
    returned note. The last item returned is the number of simulations made here.
    """
    names = law_problem.model.free
    problem, fit, rows = law_problem, law_fit, []
    n_refits = n_sims = 0
    kw = dict(bounds=dict(scan.bounds), scan=scan, n_starts=1, seed=seed, nuisance=nuis)

    def law_fallback(msg: str, new_rows: list[dict[str, Any]]):
        full = law_fit
        if law_fit.interval_method.startswith("none"):      # the law fit was a point estimate
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                full = fit_tissue(law_problem, start=dict(law_fit.values), profile_intervals=profile_intervals, **kw)
        return law_problem, full, new_rows, msg, n_sims + (full.n_calls - scan.n_calls if full is not law_fit else 0)

    converged = False
    for _ in range(FORCE_ITERATIONS):
        vals = [fit.values[n] for n in names]
        new_problem, new_rows = attach_insertion_forces(law_problem, records, vals)
        if problem is not law_problem:
            change = max((abs(b.condition.cutting_force_N / a.condition.cutting_force_N - 1)
                          for a, b in zip(problem.measurements, new_problem.measurements)
                          if a.condition.cutting_force_N is not None), default=0.0)
            converged = change <= FORCE_TOLERANCE
            if converged:
                break
        if all(m.condition.cutting_force_N is None for m in new_problem.measurements):
            return law_fallback("no measured insertion force usable: the cutting law is used", new_rows)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                new_fit = fit_tissue(new_problem, start=dict(fit.values), profile_intervals=profile_intervals, **kw)
        except (ParameterError, ValueError, FloatingPointError) as exc:
            return law_fallback(f"the fit with the measured insertion forces failed ({type(exc).__name__}: {exc}); "
                                "the cutting law is used",
                                [dict(r, used=False, reason=f"refit failed: {exc}") for r in new_rows])
        problem, fit, rows = new_problem, new_fit, new_rows
        n_refits += 1
        n_sims += new_fit.n_calls - scan.n_calls        # a fit's count includes the scan it was given
    state = "converged" if converged else f"not converged to {100 * FORCE_TOLERANCE:g} % after {n_refits} refits"
    return problem, fit, rows, (f"each calibration condition simulated with its insertions' measured cutting "
                                f"force ({n_refits} refit(s) from the cutting-law fit, forces {state})"), n_sims


def run_final_fit(problem: DeflectionProblem, upstream: Mapping[str, Any],
                  preset_start: Mapping[str, float], preset_bounds: Mapping[str, tuple[float, float]], *,
                  all_measurements: Sequence[DeflectionMeasurement] = (), n_starts: int = 1, seed: int = 0,
                  profile_intervals: bool = False,
                  insertion_forces: Mapping[str, Sequence[InsertionForceRecord]] | None = None,
                  design_target: float = TARGET_REL_HALF_WIDTH, design_protocols: Sequence[dict[str, Any]] = (),
                  advise: bool = True) -> tuple[TissueFit, dict[str, Any]]:
    """Scan for a start, fit, propagate the cutting covariance; return the fit and report extras.

    Parameters
    ----------
    problem : DeflectionProblem
        Calibration problem (model with the upstream parameters set).
    upstream : mapping
        Stage results; ``upstream["cutting"]`` may hold ``covariance_internal``,
        ``vmax_m_s`` and the per-velocity data for the design advice.
    preset_start, preset_bounds : mapping
        The relaxation-rule start and bounds (kept in the report for comparison only).
    all_measurements : sequence of DeflectionMeasurement
        Every condition (calibration and held-out): their repeat spread is reported.
    insertion_forces : mapping, optional
        Robot/F-T records of each calibration condition's repeats (by condition name, in
        the order of the repeats): each condition is then simulated with the cutting force
        its own insertions measured (:func:`~needle_id.identify.insertion_force.attach_insertion_forces`)
        instead of the cutting law's, refitted from the cutting-law fit (:func:`_fit_with_measured_forces`).
    design_target : float
        Relative 95 % half-width of the free tissue parameters the final fit's design advice
        (:func:`~needle_id.identify.tissue_design.tissue_design`) aims at; ``design_protocols``:
        given protocols it predicts as well (its ``protocols``).
    advise : bool
        ``False`` skips both design advices, the cutting protocol's and the final fit's
        (``design`` and ``tissue_design`` are then ``None``, the advice lists empty), for a
        caller that does not read them (the recovery benchmark's dense protocol run).
    """
    scan = scan_start(problem)
    cut = upstream.get("cutting") or {}
    nuis = None
    notes = []
    if "K_I0_Pa_sqrt_m" in problem.model.free:
        notes.append("K_I0 is fitted here: the cutting covariance is not propagated")
    else:
        nuis = cutting_nuisance(cut)
        if nuis is None:
            notes.append("the cutting stage gave no covariance: its uncertainty is not propagated")
    with warnings.catch_warnings():
        if insertion_forces:           # the fit with the measured forces is the one reported
            warnings.simplefilter("ignore", RuntimeWarning)
        fit = fit_tissue(problem, scan=scan, n_starts=n_starts, seed=seed, profile_intervals=profile_intervals,
                         nuisance=nuis, point_only=bool(insertion_forces))     # refitted below
    force_rows: list[dict[str, Any]] = []
    force_failed = None
    n_stage_sims = fit.n_calls                        # the scan's simulations included
    if insertion_forces:
        problem, fit, force_rows, msg, n_refit_sims = _fit_with_measured_forces(
            problem, fit, insertion_forces, scan, nuis, seed, profile_intervals)
        n_stage_sims += n_refit_sims
        notes.append(msg)
        force_failed = msg if "failed" in msg else None
    loud = [force_failed] if force_failed else []
    for n in scan.edge:
        loud.append(f"the start scan's best {FITTABLE_PARAMETERS[n][0]} lies on the edge of the scanned "
                    f"range {scan.bounds[n]}: the truth may be outside it")
    for n in fit.names:
        if fit.notes.get(n):
            loud.append(f"{FITTABLE_PARAMETERS[n][0]} = {fit.values[n]:.4g}: {fit.notes[n]}")
    for msg in loud[: len(scan.edge) + (1 if force_failed else 0)]:
        warnings.warn(f"final fit: {msg}", RuntimeWarning, stacklevel=2)
    design = None
    advice: list[str] = []
    vel = cut.get("velocities_m_s")
    if advise and vel and cut.get("best_fit"):
        bf = cut["best_fit"]
        fastest = max(m.condition.velocity_m_s for m in (all_measurements or problem.measurements))
        vl = bf.get("limiting_crack_speed_m_s")
        if vl is None or not math.isfinite(float(vl)):       # the velocity-independent fallback
            advice = [f"The cutting protocol has {len(set(vel))} distinct velocities: too few to identify V_l "
                      f"and m, so the cutting force is taken velocity-independent. Add cutting trials at >= 4 "
                      f"velocities up to the fastest insertion ({1e3 * fastest:.3g} mm/s) and beyond."]
        else:
            try:
                design = cutting_design(vel, cut["mean_N"], cut["std_N"], cut["n_trials"],
                                        bf["limiting_crack_speed_m_s"], bf["crack_exponent_m"], fastest)
                advice = design_advice_lines(design)
            except (ValueError, TypeError, ZeroDivisionError, FloatingPointError) as exc:
                advice = [f"experiment-design advice unavailable: {exc}"]
    tdesign = None
    tadvice: list[str] = []
    if advise and fit.sandwich_parts:
        calls0 = problem.model.n_calls
        try:
            tdesign = tissue_design(fit, problem, target=design_target,
                                    max_velocity_m_s=max(vel) if vel else None, protocols=design_protocols,
                                    slowest_m_s=[m.condition.velocity_m_s for m in all_measurements or ()])
            tadvice = tissue_design_lines(tdesign)
        except (ParameterError, ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
            tadvice = [f"experiment-design advice for the final fit unavailable: {exc}"]
        n_stage_sims += problem.model.n_calls - calls0
    spread = pooled_spread_mm(all_measurements or problem.measurements)
    extra = dict(start_scan=dict(rule=scan.rule, start=scan.start, bounds={k: list(v) for k, v in scan.bounds.items()},
                                 rmse_m=scan.rmse_m, edge=list(scan.edge), n_calls=scan.n_calls),
                 relaxation_rule_start=dict(start=dict(preset_start),
                                            bounds={k: list(v) for k, v in preset_bounds.items()}),
                 final_fit_warnings=loud, uncertainty_notes=notes + ([fit.message] if fit.message else []),
                 design=design, design_advice=advice, tissue_design=tdesign, tissue_design_advice=tadvice,
                 repeat_spread_mm={k: (None if not math.isfinite(v) else v) for k, v in spread.items()},
                 identifiable=dict(fit.identifiable), notes=dict(fit.notes),
                 n_calls_stage=n_stage_sims,
                 insertion_cutting_forces=force_rows,
                 calibration_cutting_force_N={m.condition.name: m.condition.cutting_force_N
                                              for m in problem.measurements
                                              if m.condition.cutting_force_N is not None})
    return fit, extra
