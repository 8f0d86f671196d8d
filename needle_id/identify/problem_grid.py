"""Residuals and their Jacobian on frozen time grids: a smooth objective for adaptive stepping.

The adaptive simulator picks its steps from the solution, so the number and
placement of steps change with the parameters: the residuals of separate
adaptive runs are piecewise smooth, with jumps of the order of the
discretisation error where a step decision flips, and finite differences
across them are unreliable (see :mod:`needle_id.model.sensitivity`).
:class:`GridObjective` therefore *freezes* the time grid of every condition at
one parameter point (the adaptive run there) and evaluates the residuals on
those grids (``simulate(..., time_grid=...)``): a smooth function of the
parameters, whose Jacobian in log parameters is a difference quotient on the
same frozen grids (forward with a 1e-5 log step for the optimiser, central
with a 1e-4 log step for the intervals; both far below the scale on which the
curves are nonlinear, far above round-off).  :func:`fit_from_start` runs
lmfit's ``least_squares`` with that Jacobian, re-freezes the grids at the
optimum and polishes until the optimum moves by less than ``tol`` in log
parameters, so the reported optimum is on an adaptive grid of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import lmfit
import numpy as np
from numpy.typing import NDArray

from ..errors import ParameterError
from .problem import DeflectionProblem, TissueModel

__all__ = ["GridObjective", "StartOutcome", "fit_from_start", "log_parameters",
           "OPTIMISER_LOG_STEP", "INTERVAL_LOG_STEP"]

#: Forward-difference step in log parameters of the optimiser's Jacobian.
OPTIMISER_LOG_STEP = 1e-5
#: Central-difference step in log parameters of the interval (sandwich) Jacobian.
INTERVAL_LOG_STEP = 1e-4


def log_parameters(names: Sequence[str], start: dict[str, float],
                   bounds: dict[str, tuple[float, float]]) -> lmfit.Parameters:
    """lmfit parameters ``p0, p1, ...`` = log of the free parameters, with log bounds."""
    p = lmfit.Parameters()
    for i, n in enumerate(names):
        lo, hi = bounds[n]
        p.add(f"p{i}", value=math.log(start[n]), min=math.log(lo), max=math.log(hi))
    return p


class GridObjective:
    """Residuals of a :class:`DeflectionProblem` on time grids frozen by :meth:`freeze`.

    Parameters
    ----------
    problem : DeflectionProblem
        Model (any stepping; adaptive is the point) and measurements.

    Notes
    -----
    The last curves are cached by parameter value, so a Jacobian right after
    the residuals at the same point costs one run per parameter and condition.
    Simulator runs count on ``problem.model.n_calls``.
    """

    def __init__(self, problem: DeflectionProblem) -> None:
        self.problem = problem
        self.model: TissueModel = problem.model
        self.grids: tuple[NDArray, ...] | None = None
        self.frozen_at: tuple[float, ...] | None = None
        self._cache: tuple[tuple[float, ...], list[NDArray]] | None = None

    def freeze(self, values: Sequence[float]) -> None:
        """Run every condition with the model's own stepping at ``values`` and keep its time grid."""
        grids, curves = [], []
        for m in self.problem.measurements:
            r = self.model.run(values, m.condition)
            grids.append(np.asarray(r.time_s))
            curves.append(r.tip_deflection_at_depth(m.depth_m))
        self.grids = tuple(grids)
        self.frozen_at = tuple(float(v) for v in values)
        self._cache = (self.frozen_at, curves)

    def copy(self) -> "GridObjective":
        """A new objective on the same frozen grids (its own cache)."""
        new = GridObjective(self.problem)
        new.grids, new.frozen_at = self.grids, self.frozen_at
        return new

    @property
    def n_steps(self) -> list[int]:
        """Steps of every frozen grid."""
        return [] if self.grids is None else [int(g.size - 1) for g in self.grids]

    def curves(self, values: Sequence[float], model: TissueModel | None = None) -> list[NDArray]:
        """Simulated tip deflection on every condition's depths, on the frozen grids.

        ``model`` (default: the problem's) may carry other fixed parameters, e.g.
        perturbed cutting parameters; only the problem's model is cached.
        """
        if self.grids is None:
            raise ParameterError("GridObjective: freeze() the grids first")
        key = tuple(float(v) for v in values)
        if model is None and self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        mod = model or self.model
        out = [mod.simulate(key, m.condition, m.depth_m, time_grid=g)
               for m, g in zip(self.problem.measurements, self.grids)]
        if model is None:
            self._cache = (key, out)
        return out

    def residuals(self, values: Sequence[float]) -> NDArray:
        """Concatenated residuals [m] (simulated minus measured mean) on the frozen grids."""
        return np.concatenate([c - m.deflection_m for c, m in zip(self.curves(values),
                                                                   self.problem.measurements)])

    def curve_jacobian(self, values: Sequence[float], columns: Sequence[int] | None = None, *,
                       central: bool = False, log_step: float | None = None) -> list[NDArray]:
        """Per condition d(simulated curve)/d(log parameter), shape (L_c, len(columns)).

        Forward differences from the cached curves at ``values`` (``log_step``
        default :data:`OPTIMISER_LOG_STEP`) or central ones (default
        :data:`INTERVAL_LOG_STEP`), all on the frozen grids.
        """
        v = np.asarray(values, float)
        cols = range(v.size) if columns is None else columns
        h = log_step if log_step is not None else (INTERVAL_LOG_STEP if central else OPTIMISER_LOG_STEP)
        base = None if central else self.curves(v)
        saved = self._cache
        out: list[list[NDArray]] = [[] for _ in self.problem.measurements]
        for i in cols:
            up = v.copy()
            up[i] *= math.exp(h)
            cu = self.curves(up, model=self.model)       # not cached: keep the base point cached
            if central:
                dn = v.copy()
                dn[i] *= math.exp(-h)
                cd = self.curves(dn, model=self.model)
                cols_i = [(a - b) / (2 * h) for a, b in zip(cu, cd)]
            else:
                cols_i = [(a - b) / h for a, b in zip(cu, base)]
            for k, c in enumerate(cols_i):
                out[k].append(c)
        self._cache = saved
        return [np.column_stack(c) if c else np.zeros((m.depth_m.size, 0))
                for c, m in zip(out, self.problem.measurements)]

    # ---- lmfit adaptors (parameters p0, p1, ... are log values) -----------------------------
    def _values(self, p: lmfit.Parameters) -> list[float]:
        return [math.exp(p[f"p{i}"].value) for i in range(self.model.n_parameters)]

    def lmfit_residual(self, p: lmfit.Parameters, **_: object) -> NDArray:
        """Residual function for :class:`lmfit.Minimizer`."""
        return self.residuals(self._values(p))

    def lmfit_jacobian(self, p: lmfit.Parameters, **_: object) -> NDArray:
        """``Dfun`` for :class:`lmfit.Minimizer`: columns of the varying parameters only
        (profile likelihood fixes one), rows the residuals."""
        cols = [i for i in range(self.model.n_parameters) if p[f"p{i}"].vary]
        return np.vstack(self.curve_jacobian(self._values(p), cols))


@dataclass(frozen=True, eq=False)
class StartOutcome:
    """One start of :func:`fit_from_start`: the objective on its last grids, lmfit's objects, rounds."""

    objective: GridObjective
    minimizer: lmfit.Minimizer
    result: lmfit.minimizer.MinimizerResult
    rounds: int
    last_shift_log: float
    nfev: int


def fit_from_start(problem: DeflectionProblem, names: Sequence[str], start: dict[str, float],
                   bounds: dict[str, tuple[float, float]], *, max_nfev: int = 200, max_rounds: int = 3,
                   tol_log: float = 1e-3, grids_from: GridObjective | None = None) -> StartOutcome:
    """Least squares with the frozen-grid Jacobian from ``start``, re-freezing at each optimum.

    Round k freezes the grids at the current point and minimises on them; it
    stops when an optimum moves less than ``tol_log`` (in log parameters, i.e.
    0.1 %: far below any standard error) from the point its grids were frozen
    at, or after ``max_rounds``.  With ``grids_from`` (e.g. the objective of an
    earlier start, frozen at its optimum) the first round uses those grids: a
    start that reaches the same optimum needs no second round.
    """
    obj = GridObjective(problem) if grids_from is None else grids_from.copy()
    x = {n: float(start[n]) for n in names}
    mini = res = None
    shift, nfev, k = math.inf, 0, 0
    for k in range(1, max_rounds + 1):
        if k > 1 or grids_from is None:
            obj.freeze([x[n] for n in names])
        ref = dict(zip(names, obj.frozen_at))
        mini = lmfit.Minimizer(obj.lmfit_residual, log_parameters(names, x, bounds), Dfun=obj.lmfit_jacobian)
        res = mini.minimize(method="least_squares", max_nfev=max_nfev)
        nfev += int(res.nfev)
        x = {n: math.exp(res.params[f"p{i}"].value) for i, n in enumerate(names)}
        shift = max(abs(math.log(x[n] / ref[n])) for n in names)
        if shift < tol_log:
            break
    return StartOutcome(objective=obj, minimizer=mini, result=res, rounds=k, last_shift_log=shift, nfev=nfev)
