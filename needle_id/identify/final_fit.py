"""Nonlinear least-squares fit of tissue parameters through the forward simulator.

lmfit (on SciPy's ``least_squares``) fits the logarithms of the free
parameters, so K_s ~ 1e5 and C_s ~ 1e4 are equally well scaled and stay
positive. Start values and bounds come from a cheap log-grid scan of the
calibration residuals (:mod:`needle_id.identify.starts`) unless given. The
reported 95 % intervals are trial-clustered sandwich intervals with a t
quantile (:mod:`needle_id.identify.uncertainty`): they respect the strong
correlation of the residuals along depth caused by repeat-to-repeat scatter,
and include the propagated uncertainty of the cutting parameters when a
:class:`~needle_id.identify.chain.Nuisance` is given. A fit that ends on a
bound, or whose interval spans more than a decade or reaches a bound, is
flagged (``identifiable = False`` with a note, and a ``RuntimeWarning``).
Profile-likelihood intervals (independent points, too narrow) can still be
computed for comparison. A multi-start reports the spread of the optima, and a
convergence guard re-simulates the calibration conditions at half the step.
See ``docs/identification.md``.

Numerics (issue 12): by default the fit simulates with adaptive stepping at the
model's accuracy level (``step_m``, modes and model options unchanged) on time
grids frozen per start and re-frozen at each optimum, with a difference-quotient
Jacobian on those grids (:mod:`needle_id.identify.problem_grid`) given to the
optimiser, to the profile likelihood (warm-started along the ridge,
:mod:`needle_id.identify.problem_profile`) and to the sandwich. ``stepping="model"``,
``jacobian="finite-difference"`` is the older path (the model's own stepping,
lmfit's finite differences across separate runs), kept for comparison.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import lmfit
import numpy as np
import pandas as pd

from ..errors import ParameterError
from .chain import Nuisance
from .problem import FITTABLE_PARAMETERS, DeflectionProblem
from .problem_grid import fit_from_start, log_parameters
from .problem_profile import profile_intervals as grid_profile
from .sandwich_terms import FORCE_SYSTEMATIC_REL_SD, curves_jacobian, force_sensitivity, nuisance_propagation
from .sandwich_terms import trial_deviations as _trial_deviations
from .starts import StartScan, on_bound, scan_start
from .uncertainty import propagate, t_interval, trial_sandwich

__all__ = ["TissueFit", "fit_tissue"]

#: Interval wider than this ratio (upper / lower) counts as "not determined".
MAX_INTERVAL_RATIO = 10.0


@dataclass(frozen=True, eq=False)
class TissueFit:
    """Result of :func:`fit_tissue`: one object with everything a report needs.

    Attributes
    ----------
    names : tuple of str
        Free tissue fields.
    values, stderr : dict
        Best-fit values and standard errors (natural units, delta method from the
        trial-clustered covariance; None if unavailable).
    intervals : dict
        95 % intervals ``(lo, hi)`` by :attr:`interval_method`; ``None`` where unavailable.
    identifiable : dict
        False where the fit ended on a bound or the interval is open or wider than a decade.
    notes : dict
        Per parameter: why it is flagged ("" when fine).
    correlation : ndarray
        Correlation matrix of the fitted (log) parameters (trial-clustered covariance).
    start, bounds : dict
        Start values and bounds used.
    rmse_m : float
        RMS of the residuals over all calibration points.
    n_points, n_calls : int
        Residual count and simulator runs (including scan, multi-start, Jacobians).
    fit_time_s : float
        Wall time of the whole fit.
    starts : pandas.DataFrame
        One row per start: start point, optimum, cost; the spread of the optima.
    guard : dict
        Convergence guard: per-condition change of the final deflection [m] at half step.
    uncertainty : dict
        How the intervals were made: degrees of freedom, lack-of-fit factor, the naive
        (independent-points) and the upstream-propagated standard errors in log space.
    profile_intervals : dict
        Profile-likelihood intervals (independent points; for comparison only).
    numerics : dict
        How the fit simulated: stepping, Jacobian, modes, step, steps of the frozen grids.
    sandwich_parts : dict
        In memory only: the pieces of the trial-clustered sandwich per calibration condition
        (``conditions``, ``jacobians`` d curve / d log parameter, ``deviations`` each repeat's
        deviation less its measured force's part, ``force_sensitivity``, ``n_repeats``) and
        ``lack_of_fit``, ``cutting_covariance`` (log space), for the experiment-design advice
        of :mod:`~needle_id.identify.tissue_design`. Empty for a point estimate.
    minimizer_result : lmfit.minimizer.MinimizerResult
        lmfit's result of the best start (``chisqr``, ``aic``, ``bic``, ``fit_report``);
        in memory only. Its statistics treat every residual as independent, which the
        repeat scatter makes untrue: the intervals above are the honest ones.
    """

    names: tuple[str, ...]
    values: dict[str, float]
    stderr: dict[str, float | None]
    intervals: dict[str, tuple[float, float] | None]
    correlation: np.ndarray
    start: dict[str, float]
    bounds: dict[str, tuple[float, float]]
    rmse_m: float
    n_points: int
    n_calls: int
    fit_time_s: float
    starts: pd.DataFrame
    guard: dict[str, Any]
    message: str = ""
    residuals_m: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    identifiable: dict[str, bool] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)
    interval_method: str = "trial-clustered sandwich, t quantile"
    uncertainty: dict[str, Any] = field(default_factory=dict)
    profile_intervals: dict[str, tuple[float, float] | None] = field(default_factory=dict)
    start_rule: str = "given"
    minimizer_result: Any = field(default=None, repr=False, compare=False)
    numerics: dict[str, Any] = field(default_factory=dict)
    sandwich_parts: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def on_bound(self) -> tuple[str, ...]:
        """Parameters whose optimum lies on a bound."""
        return tuple(n for n in self.names if on_bound(self.values[n], self.bounds[n]))

    def to_pandas(self) -> pd.DataFrame:
        """Parameter table in the common layout (parameter, value, stderr, ci95_low, ci95_high,
        unit, identifiable, method, note) plus symbol, start and bounds."""
        rows = []
        for n in self.names:
            short, unit = FITTABLE_PARAMETERS[n]
            ci = self.intervals.get(n)
            rows.append(dict(parameter=n, value=self.values[n], stderr=self.stderr[n],
                             ci95_low=ci[0] if ci else None, ci95_high=ci[1] if ci else None,
                             unit=unit, identifiable=bool(self.identifiable.get(n, True)),
                             method=f"least squares through the simulator; 95 % interval: {self.interval_method}",
                             note=self.notes.get(n, ""), symbol=short, field=n, start=self.start[n],
                             lower_bound=self.bounds[n][0], upper_bound=self.bounds[n][1],
                             on_bound=n in self.on_bound))
        return pd.DataFrame(rows)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return dict(parameters=self.to_pandas().to_dict(orient="records"),
                    correlation=self.correlation.tolist(), rmse_m=self.rmse_m,
                    n_points=self.n_points, n_calls=self.n_calls, fit_time_s=self.fit_time_s,
                    multistart=self.starts.to_dict(orient="records"), guard=self.guard,
                    message=self.message, on_bound=list(self.on_bound), start_rule=self.start_rule,
                    interval_method=self.interval_method, uncertainty=self.uncertainty,
                    numerics=self.numerics,
                    profile_intervals={k: list(v) if v else None for k, v in self.profile_intervals.items()},
                    lmfit=self.lmfit_statistics())

    def lmfit_statistics(self) -> dict[str, Any] | None:
        """lmfit's fit statistics of the best start (independent residuals assumed) and its report."""
        r = self.minimizer_result
        if r is None:
            return None
        return dict(chisqr=float(r.chisqr), redchi=float(r.redchi), aic=float(r.aic), bic=float(r.bic),
                    nfev=int(r.nfev), ndata=int(r.ndata), nvarys=int(r.nvarys),
                    fit_report=lmfit.fit_report(r, show_correl=False))

    def plot(self, problem: DeflectionProblem, ax: Any = None) -> Any:
        """Measured mean +- std and fitted deflection against depth for each calibration condition."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
        vals = [self.values[n] for n in self.names]
        for m in problem.measurements:
            d = 1e3 * m.depth_m
            line, = ax.plot(d, 1e3 * m.deflection_m, "--", label=f"{m.condition.label} measured")
            ax.fill_between(d, 1e3 * (m.deflection_m - m.std_m), 1e3 * (m.deflection_m + m.std_m),
                            color=line.get_color(), alpha=0.2)
            ax.plot(d, 1e3 * problem.model.simulate(vals, m.condition, m.depth_m), "-",
                    color=line.get_color(), label=f"{m.condition.label} fitted")
        ax.set_xlabel("insertion depth [mm]")
        ax.set_ylabel("tip deflection [mm]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        return ax.figure


def _scan_brackets(scan: StartScan | None, names, vals: Mapping[str, float]) -> bool:
    """Whether ``scan`` brackets the optimum ``vals``: its best point is inside the scanned box
    and every free parameter of the optimum lies strictly inside the refined cell around it
    (the region the extra starts, within a factor 3 of the scanned start, would explore)."""
    if scan is None or scan.edge or "stage" not in scan.grid:
        return False
    ref = scan.grid[scan.grid["stage"] == "refine"]
    return bool(len(ref)) and all(n in ref and ref[n].min() < vals[n] < ref[n].max() for n in names)


def fit_tissue(problem: DeflectionProblem, start: Mapping[str, float] | None = None,
               bounds: Mapping[str, tuple[float, float]] | None = None, *, n_starts: int = 3,
               seed: int = 0, profile_intervals: bool = False, guard_tolerance_m: float = 5e-5,
               max_nfev: int = 200, nuisance: Nuisance | None = None, jacobian_step: float = 0.02,
               scan: StartScan | None = None, skip_bracketed_starts: bool = True,
               stepping: str = "adaptive", jacobian: str = "grid", point_only: bool = False) -> TissueFit:
    """Fit the free tissue parameters of ``problem.model`` to the measurements.

    Parameters
    ----------
    problem : DeflectionProblem
        Model plus calibration measurements.
    start, bounds : mapping, optional
        Start value and ``(lower, upper)`` bounds for every free parameter (natural
        units); both ``None``: from :func:`~needle_id.identify.starts.scan_start`.
    n_starts : int
        Number of starts: the given start plus ``n_starts - 1`` points drawn
        log-uniformly inside the bounds, or within a factor 3 of the start when it
        comes from a scan (seeded).
    seed : int
        Seed of the multi-start draw.
    profile_intervals : bool
        Also compute profile-likelihood intervals (lmfit's F test; on the grid path
        by :func:`~needle_id.identify.problem_profile.profile_intervals`, on the
        finite-difference path by lmfit ``conf_interval``), which
        treat every depth point as independent; stored for comparison only.
    guard_tolerance_m : float
        Largest accepted change of a final deflection when the step is halved.
    max_nfev : int
        Function-evaluation budget per start.
    nuisance : Nuisance, optional
        Uncertain upstream (cutting) parameters whose covariance is propagated.
    jacobian_step : float
        Central-difference step in log parameters for the sandwich Jacobian of the
        ``"finite-difference"`` path (the grid path uses
        :data:`~needle_id.identify.problem_grid.INTERVAL_LOG_STEP` on frozen grids).
    scan : StartScan, optional
        A scan already made (its start and bounds are used when none are given).
    skip_bracketed_starts : bool
        Skip the extra starts when the first optimum lies inside the scan's refined
        cell around its best point (the scan has already searched that cell and the
        whole box); the skip is recorded in ``message``.
    stepping : {"adaptive", "model"}
        ``"adaptive"`` (default): simulate with adaptive stepping at the accuracy
        level of the model's settings (same ``step_m``, modes, options);
        ``"model"``: the model's own settings (fixed steps for a default
        :class:`~needle_id.model.SimulationSettings`).
    jacobian : {"grid", "finite-difference"}
        ``"grid"`` (default): frozen-grid residuals with their difference-quotient
        Jacobian (module docstring); ``"finite-difference"``: lmfit's own
        2-point Jacobian across separate runs (only smooth with fixed steps).
    point_only : bool
        Only the optimum (RMSE, starts): no intervals, profile or convergence guard
        (``stderr`` and ``intervals`` None). For an intermediate fit whose optimum only
        serves as the next start (the cutting-law fit before the measured-force refit).
    """
    t0 = time.perf_counter()
    if stepping not in ("adaptive", "model"):
        raise ParameterError(f"fit_tissue: stepping = {stepping!r}: must be 'adaptive' or 'model'")
    if jacobian not in ("grid", "finite-difference"):
        raise ParameterError(f"fit_tissue: jacobian = {jacobian!r}: must be 'grid' or 'finite-difference'")
    calls0 = problem.model.n_calls
    user_problem = problem
    if stepping == "adaptive" and problem.model.settings.stepping != "adaptive":
        problem = DeflectionProblem(problem.model.with_settings(
            replace(problem.model.settings, stepping="adaptive")), problem.measurements)
    names = problem.model.free
    rule = "given"
    if start is None and bounds is None:
        scan = scan or scan_start(problem)
        start, bounds = scan.start, scan.bounds
        rule = scan.rule
    elif scan is not None:
        rule = scan.rule
    start, bounds = dict(start or {}), dict(bounds or {})
    for n in names:
        if n not in start or n not in bounds:
            raise ParameterError(f"fit_tissue: start and bounds must be given for {n!r}")
        lo, hi = bounds[n]
        if not (0 < lo < hi) or not (lo <= start[n] <= hi):
            raise ParameterError(f"fit_tissue: need 0 < lower <= start <= upper for {n!r}, "
                                 f"got start {start[n]!r}, bounds {bounds[n]!r}")

    def resid(p: lmfit.Parameters) -> np.ndarray:
        vals = [math.exp(p[f"p{i}"].value) for i in range(len(names))]
        return problem.residuals(vals)

    rng = np.random.default_rng(seed)
    starts = [dict(start)]
    # extra starts: log-uniform inside the bounds, or within a factor 3 of a scanned start
    box = {n: ((max(bounds[n][0], start[n] / 3), min(bounds[n][1], start[n] * 3)) if scan is not None
               else bounds[n]) for n in names}
    for _ in range(max(n_starts, 1) - 1):
        starts.append({n: float(math.exp(rng.uniform(math.log(box[n][0]), math.log(box[n][1]))))
                       for n in names})
    rows, best, messages = [], None, []
    for k, s in enumerate(starts):
        if jacobian == "grid":
            out = fit_from_start(problem, names, s, bounds, max_nfev=max_nfev,
                                 grids_from=best[3].objective if best is not None else None)
            mini, res = out.minimizer, out.result
        else:
            out = None
            mini = lmfit.Minimizer(resid, log_parameters(names, s, bounds))
            res = mini.minimize(method="least_squares", max_nfev=max_nfev)
        row = {"start": k}
        row.update({f"start_{FITTABLE_PARAMETERS[n][0]}": s[n] for n in names})
        row.update({f"opt_{FITTABLE_PARAMETERS[n][0]}": math.exp(res.params[f"p{i}"].value)
                    for i, n in enumerate(names)})
        row["cost"] = float(np.sum(res.residual**2))
        row["success"] = bool(res.success)
        row["nfev"] = out.nfev if out is not None else int(res.nfev)
        row["grid_rounds"] = out.rounds if out is not None else 0
        rows.append(row)
        if best is None or row["cost"] < best[2]["cost"]:
            best = (mini, res, row, out)
        opt = {n: row[f"opt_{FITTABLE_PARAMETERS[n][0]}"] for n in names}
        if k == 0 and len(starts) > 1 and skip_bracketed_starts and _scan_brackets(scan, names, opt):
            messages.append(f"{len(starts) - 1} extra start(s) skipped: the optimum lies inside the start "
                            "scan's refined cell, which the scan searched (and the scanned box around it)")
            break
    mini, res, _, best_out = best
    objective = best_out.objective if best_out is not None else None
    vals = {n: math.exp(res.params[f"p{i}"].value) for i, n in enumerate(names)}
    best_vals = [vals[n] for n in names]
    logv = np.log(best_vals)

    meas = problem.measurements
    if point_only:
        r_all = objective.residuals(best_vals) if objective is not None else problem.residuals(best_vals)
        n_calls = user_problem.model.n_calls - calls0 + (problem.model.n_calls if problem is not user_problem else 0)
        return TissueFit(names=tuple(names), values=vals, stderr={n: None for n in names},
                         intervals={n: None for n in names}, correlation=np.full((len(names),) * 2, np.nan),
                         start=dict(start), bounds={n: tuple(bounds[n]) for n in names},
                         rmse_m=float(np.sqrt(np.mean(r_all**2))), n_points=int(r_all.size),
                         n_calls=n_calls + (scan.n_calls if scan is not None else 0),
                         fit_time_s=time.perf_counter() - t0, starts=pd.DataFrame(rows), guard={},
                         message="; ".join(messages + ["point estimate only (no intervals)"]), residuals_m=r_all,
                         identifiable={n: not on_bound(vals[n], bounds[n]) for n in names},
                         start_rule=rule, minimizer_result=res, interval_method="none (point estimate only)")
    # ---- trial-clustered sandwich (+ propagated upstream uncertainty) --------------------
    if objective is not None:
        Jc = objective.curve_jacobian(best_vals, central=True)
        r_all = objective.residuals(best_vals)
    else:
        Jc = curves_jacobian(problem, names, logv, jacobian_step)
        r_all = problem.residuals(best_vals)
    cuts = np.cumsum([m.depth_m.size for m in meas])[:-1]
    sens = [force_sensitivity(problem, m, best_vals) for m in meas]
    devs = [_trial_deviations(problem, m, best_vals, s) for m, s in zip(meas, sens)]
    sw = trial_sandwich(Jc, devs, np.split(r_all, cuts))
    V = sw.covariance.copy()
    if any(s is not None for s in sens):       # the measured forces' own error, independent per condition
        cols = []
        for k, s in enumerate(sens):
            if s is not None:
                col = [np.zeros(mm.depth_m.size) for mm in meas]
                col[k] = FORCE_SYSTEMATIC_REL_SD * s
                cols.append(np.concatenate(col))
        V = V + propagate(Jc, np.split(np.column_stack(cols), cuts, axis=0), np.eye(len(cols)))
    V_nuis = np.zeros_like(V)
    if nuisance is not None:
        try:
            V_nuis = nuisance_propagation(problem, Jc, best_vals, nuisance, objective)
        except Exception as exc:  # noqa: BLE001 - the simulator refuses e.g. V >= V_l at a perturbed point
            messages.append(f"cutting uncertainty not propagated ({type(exc).__name__}: {exc}); "
                            "the intervals ignore it")
            V_nuis = np.full_like(V, np.nan)
    nuis_finite = bool(np.all(np.isfinite(V_nuis)))
    if nuisance is not None and nuis_finite:
        V = V + V_nuis
    sd = np.sqrt(np.clip(np.diag(V), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = V / np.outer(sd, sd)
    stderr: dict[str, float | None] = {n: float(vals[n] * sd[i]) if np.isfinite(sd[i]) else None
                                       for i, n in enumerate(names)}
    intervals: dict[str, tuple[float, float] | None] = {}
    ident: dict[str, bool] = {}
    notes: dict[str, str] = {}
    for i, n in enumerate(names):
        lo, hi = t_interval(float(logv[i]), float(sd[i]), float(sw.df_eff[i]))
        if not (np.isfinite(lo) and np.isfinite(hi)):
            intervals[n], ident[n] = None, False
            notes[n] = "no interval (singular Jacobian): not identifiable"
            continue
        blo, bhi = bounds[n]
        why = []
        if on_bound(vals[n], bounds[n]):
            why.append(f"FIT ENDED ON A BOUND ({blo:.4g}..{bhi:.4g}); the truth may lie outside")
        if lo <= math.log(blo) or hi >= math.log(bhi):
            why.append("the 95 % interval reaches a bound (one-sided)")
        lo_v, hi_v = math.exp(max(lo, math.log(blo))), math.exp(min(hi, math.log(bhi)))
        if hi_v / lo_v > MAX_INTERVAL_RATIO:
            why.append(f"95 % interval spans a factor {hi_v / lo_v:.3g} (> {MAX_INTERVAL_RATIO:g}): "
                       "weakly determined by these calibration insertions")
        intervals[n] = (lo_v, hi_v)
        ident[n] = not why
        notes[n] = "; ".join(why)
        if why:
            warnings.warn(f"final fit: {FITTABLE_PARAMETERS[n][0]} = {vals[n]:.4g}: {notes[n]}",
                          RuntimeWarning, stacklevel=2)
    uncert = dict(method="trial-clustered sandwich (repeats as clusters), Welch-Satterthwaite t",
                  df=int(sw.df), df_eff=[float(x) for x in sw.df_eff], lack_of_fit=float(sw.lack_of_fit),
                  sd_log=[float(x) for x in sd],
                  sd_log_naive=[float(x) for x in np.sqrt(np.clip(np.diag(sw.naive_covariance), 0, None))],
                  sd_log_cutting=[float(x) for x in np.sqrt(np.clip(np.diag(V_nuis), 0, None))]
                  if nuisance is not None and nuis_finite else None,
                  cutting_propagated=nuisance is not None and nuis_finite)
    if sw.df == 0:
        messages.append("single repeats: no repeat scatter, intervals from independent-point residuals "
                        "(too narrow when residuals are correlated)")
    prof: dict[str, tuple[float, float] | None] = {n: None for n in names}
    if profile_intervals and objective is not None:
        try:
            ends, _ = grid_profile(objective, logv, [tuple(math.log(b) for b in bounds[n]) for n in names])
            prof = {n: (math.exp(e[0]), math.exp(e[1])) if e else None for n, e in zip(names, ends)}
        except Exception as exc:  # noqa: BLE001 - the simulator refuses a profile point
            messages.append(f"profile-likelihood intervals failed: {type(exc).__name__}: {exc}")
    elif profile_intervals and res.covar is not None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ci = lmfit.conf_interval(mini, res, sigmas=[0.95])
            for i, n in enumerate(names):
                lo_hi = [v for p, v in ci[f"p{i}"] if p == 0.95]
                if len(lo_hi) == 2 and all(np.isfinite(lo_hi)):
                    prof[n] = (math.exp(lo_hi[0]), math.exp(lo_hi[1]))
        except Exception as exc:  # lmfit raises several types when a profile leaves the bounds
            messages.append(f"profile-likelihood intervals failed: {exc}")
    # convergence guard at the fitted values
    fine = replace(problem.model.settings, step_m=problem.model.settings.step_m / 2)
    guard_rows = {}
    for m in meas:
        a = problem.model.run(best_vals, m.condition).final_tip_deflection_m
        b = problem.model.run(best_vals, m.condition, settings=fine).final_tip_deflection_m
        guard_rows[m.condition.name] = abs(a - b)
    worst = max(guard_rows.values())
    guard = dict(changes_m=guard_rows, max_change_m=worst, tolerance_m=guard_tolerance_m,
                 converged=bool(worst <= guard_tolerance_m))
    if not guard["converged"]:
        warnings.warn(f"simulator not converged at the fitted values: halving the step changes a final "
                      f"deflection by {1e3 * worst:.3f} mm (> {1e3 * guard_tolerance_m:.3f} mm)",
                      RuntimeWarning, stacklevel=2)
    numerics = dict(stepping=problem.model.settings.stepping, jacobian=jacobian,
                    n_modes=problem.model.settings.n_modes, step_m=problem.model.settings.step_m,
                    frozen_grid_steps=objective.n_steps if objective is not None else None)
    n_calls = user_problem.model.n_calls - calls0 + (problem.model.n_calls if problem is not user_problem else 0)
    return TissueFit(names=tuple(names), values=vals, stderr=stderr, intervals=intervals,
                     correlation=corr, start=dict(start), bounds={n: tuple(bounds[n]) for n in names},
                     rmse_m=float(np.sqrt(np.mean(r_all**2))), n_points=int(r_all.size),
                     n_calls=n_calls + (scan.n_calls if scan is not None else 0),
                     fit_time_s=time.perf_counter() - t0, starts=pd.DataFrame(rows), guard=guard,
                     message="; ".join(messages), residuals_m=r_all, identifiable=ident, notes=notes,
                     uncertainty=uncert, profile_intervals=prof, start_rule=rule, minimizer_result=res,
                     numerics=numerics,
                     sandwich_parts=dict(conditions=[m.condition.name for m in meas], jacobians=list(Jc),
                                         deviations=devs, force_sensitivity=sens,
                                         n_repeats=[int(m.n_repeats) for m in meas],
                                         lack_of_fit=float(sw.lack_of_fit) if math.isfinite(sw.lack_of_fit) else 1.0,
                                         cutting_covariance=V_nuis if nuis_finite
                                         else np.zeros_like(V)))
