"""Nonlinear least-squares fit of tissue parameters through the forward simulator.

lmfit (on SciPy's ``least_squares``) fits the logarithms of the free
parameters, so K_s ~ 1e5 and C_s ~ 1e4 are equally well scaled and stay
positive; values, standard errors (delta method from the Jacobian covariance),
correlations and profile-likelihood intervals (lmfit ``conf_interval``, which is
invariant to the log reparametrisation) are reported in the natural units.
A multi-start from points inside the bounds reports the spread of the optima,
and a convergence guard re-simulates the calibration conditions at the fitted
values with half the step.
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
from .problem import FITTABLE_PARAMETERS, DeflectionProblem

__all__ = ["TissueFit", "fit_tissue"]


@dataclass(frozen=True, eq=False)
class TissueFit:
    """Result of :func:`fit_tissue`: one object with everything a report needs.

    Attributes
    ----------
    names : tuple of str
        Free tissue fields.
    values, stderr : dict
        Best-fit values and standard errors (natural units; stderr None if unavailable).
    intervals : dict
        95 % profile-likelihood intervals ``(lo, hi)``; ``None`` where it failed.
    correlation : ndarray
        Correlation matrix of the fitted (log) parameters.
    start, bounds : dict
        Start values and bounds used.
    rmse_m : float
        RMS of the residuals over all calibration points.
    n_points, n_calls : int
        Residual count and simulator runs (including multi-start and intervals).
    fit_time_s : float
        Wall time of the whole fit.
    starts : pandas.DataFrame
        One row per start: start point, optimum, cost; the spread of the optima.
    guard : dict
        Convergence guard: per-condition change of the final deflection [m] at half step.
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

    def to_pandas(self) -> pd.DataFrame:
        """Parameter table: value, stderr, 95 % interval, unit, bounds."""
        rows = []
        for n in self.names:
            short, unit = FITTABLE_PARAMETERS[n]
            ci = self.intervals.get(n)
            rows.append(dict(parameter=short, field=n, value=self.values[n], stderr=self.stderr[n],
                             ci95_low=ci[0] if ci else None, ci95_high=ci[1] if ci else None,
                             unit=unit, start=self.start[n], lower_bound=self.bounds[n][0],
                             upper_bound=self.bounds[n][1]))
        return pd.DataFrame(rows)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return dict(parameters=self.to_pandas().to_dict(orient="records"),
                    correlation=self.correlation.tolist(), rmse_m=self.rmse_m,
                    n_points=self.n_points, n_calls=self.n_calls, fit_time_s=self.fit_time_s,
                    multistart=self.starts.to_dict(orient="records"), guard=self.guard,
                    message=self.message)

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


def _log_params(names, start, bounds) -> lmfit.Parameters:
    p = lmfit.Parameters()
    for i, n in enumerate(names):
        lo, hi = bounds[n]
        p.add(f"p{i}", value=math.log(start[n]), min=math.log(lo), max=math.log(hi))
    return p


def fit_tissue(problem: DeflectionProblem, start: Mapping[str, float],
               bounds: Mapping[str, tuple[float, float]], *, n_starts: int = 3, seed: int = 0,
               profile_intervals: bool = True, guard_tolerance_m: float = 5e-5,
               max_nfev: int = 200) -> TissueFit:
    """Fit the free tissue parameters of ``problem.model`` to the measurements.

    Parameters
    ----------
    problem : DeflectionProblem
        Model plus calibration measurements.
    start, bounds : mapping
        Start value and ``(lower, upper)`` bounds for every free parameter (natural units).
    n_starts : int
        Number of starts: the given start plus ``n_starts - 1`` points drawn
        log-uniformly inside the bounds (seeded).
    seed : int
        Seed of the multi-start draw.
    profile_intervals : bool
        Compute 95 % profile-likelihood intervals with lmfit ``conf_interval``.
    guard_tolerance_m : float
        Largest accepted change of a final deflection when the step is halved.
    max_nfev : int
        Function-evaluation budget per start.
    """
    names = problem.model.free
    for n in names:
        if n not in start or n not in bounds:
            raise ParameterError(f"fit_tissue: start and bounds must be given for {n!r}")
        lo, hi = bounds[n]
        if not (0 < lo < hi) or not (lo <= start[n] <= hi):
            raise ParameterError(f"fit_tissue: need 0 < lower <= start <= upper for {n!r}, "
                                 f"got start {start[n]!r}, bounds {bounds[n]!r}")
    t0 = time.perf_counter()
    calls0 = problem.model.n_calls

    def resid(p: lmfit.Parameters) -> np.ndarray:
        vals = [math.exp(p[f"p{i}"].value) for i in range(len(names))]
        return problem.residuals(vals)

    rng = np.random.default_rng(seed)
    starts = [dict(start)]
    for _ in range(max(n_starts, 1) - 1):
        starts.append({n: float(math.exp(rng.uniform(math.log(bounds[n][0]), math.log(bounds[n][1]))))
                       for n in names})
    rows, best = [], None
    for k, s in enumerate(starts):
        mini = lmfit.Minimizer(resid, _log_params(names, s, bounds))
        res = mini.minimize(method="least_squares", max_nfev=max_nfev)
        row = {"start": k}
        row.update({f"start_{FITTABLE_PARAMETERS[n][0]}": s[n] for n in names})
        row.update({f"opt_{FITTABLE_PARAMETERS[n][0]}": math.exp(res.params[f"p{i}"].value)
                    for i, n in enumerate(names)})
        row["cost"] = float(np.sum(res.residual**2))
        row["success"] = bool(res.success)
        rows.append(row)
        if best is None or row["cost"] < best[2]["cost"]:
            best = (mini, res, row)
    mini, res, _ = best
    vals = {n: math.exp(res.params[f"p{i}"].value) for i, n in enumerate(names)}
    stderr: dict[str, float | None] = {}
    for i, n in enumerate(names):
        se = res.params[f"p{i}"].stderr
        stderr[n] = float(vals[n] * se) if se is not None and np.isfinite(se) else None
    if res.covar is not None:
        sd = np.sqrt(np.diag(res.covar))
        corr = res.covar / np.outer(sd, sd)
    else:
        corr = np.full((len(names), len(names)), np.nan)
    intervals: dict[str, tuple[float, float] | None] = {n: None for n in names}
    message = ""
    if profile_intervals and res.covar is not None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ci = lmfit.conf_interval(mini, res, sigmas=[0.95])
            for i, n in enumerate(names):
                lo_hi = [v for p, v in ci[f"p{i}"] if p == 0.95]
                if len(lo_hi) == 2 and all(np.isfinite(lo_hi)):
                    intervals[n] = (math.exp(lo_hi[0]), math.exp(lo_hi[1]))
        except Exception as exc:  # lmfit raises several types when a profile leaves the bounds
            message = f"profile-likelihood intervals failed: {exc}"
    elif profile_intervals:
        message = "no covariance at the optimum (singular Jacobian): parameters not identifiable"
    # convergence guard at the fitted values
    best_vals = [vals[n] for n in names]
    fine = replace(problem.model.settings, step_m=problem.model.settings.step_m / 2)
    guard_rows = {}
    for m in problem.measurements:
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
    r = np.asarray(res.residual)
    return TissueFit(names=tuple(names), values=vals, stderr=stderr, intervals=intervals,
                     correlation=corr, start=dict(start), bounds={n: tuple(bounds[n]) for n in names},
                     rmse_m=float(np.sqrt(np.mean(r**2))), n_points=int(r.size),
                     n_calls=problem.model.n_calls - calls0, fit_time_s=time.perf_counter() - t0,
                     starts=pd.DataFrame(rows), guard=guard, message=message, residuals_m=r)
