"""Pieces of the trial-clustered sandwich of :func:`~needle_id.identify.final_fit.fit_tissue`.

The per-condition curve Jacobian of the finite-difference path, the measured cutting
forces' sensitivity and their trial deviations, and the upstream (cutting) covariance
propagated along its eigen-directions. See ``docs/identification.md`` ("Intervals",
"Third pass").
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..errors import ParameterError
from .chain import Nuisance
from .problem import DeflectionMeasurement, DeflectionProblem, InsertionCondition, TissueModel
from .problem_grid import GridObjective
from .uncertainty import finite_jacobian, propagate

__all__ = ["FORCE_SYSTEMATIC_REL_SD", "condition_force_sensitivity", "curves_jacobian", "force_sensitivity",
           "nuisance_propagation", "trial_deviations"]


def curves_jacobian(problem: DeflectionProblem, names, log_vals: np.ndarray, h: float) -> list[np.ndarray]:
    """Per-condition d(simulated curve)/d(log parameter), central differences."""
    def f(x: np.ndarray) -> np.ndarray:
        return problem.residuals(np.exp(x))
    J = finite_jacobian(f, log_vals, h)
    cuts = np.cumsum([m.depth_m.size for m in problem.measurements])[:-1]
    return np.split(J, cuts, axis=0)


#: Relative sd of a condition's measured cutting force beyond its trials' scatter (the tip-slope
#: correction; -2.1..+0.6 % on the benchmark's phantoms), propagated into the intervals.
FORCE_SYSTEMATIC_REL_SD = 0.01


def condition_force_sensitivity(model: TissueModel, condition: InsertionCondition, vals: list[float],
                                depth_m: np.ndarray, h: float = 0.02) -> np.ndarray:
    """d(simulated curve)/d(log cutting force) of ``condition`` at its ``cutting_force_N`` [m].

    Central difference in ``log F`` with step ``h`` (2 runs of ``model`` at ``depth_m``).
    """
    f = condition.cutting_force_N
    if f is None:
        raise ParameterError(f"condition {condition.name!r}: no cutting_force_N to perturb")
    up = model.simulate(vals, replace(condition, cutting_force_N=f * (1 + h)), depth_m)
    dn = model.simulate(vals, replace(condition, cutting_force_N=f * (1 - h)), depth_m)
    return (up - dn) / (2 * h)


def force_sensitivity(problem: DeflectionProblem, m: DeflectionMeasurement, vals: list[float],
                       h: float = 0.02) -> np.ndarray | None:
    """d(simulated curve)/d(log measured force) of a condition with measured forces (2 runs), else None."""
    if m.trial_force_N is None or m.condition.cutting_force_N is None:
        return None
    return condition_force_sensitivity(problem.model, m.condition, vals, m.depth_m, h)


def trial_deviations(problem: DeflectionProblem, m: DeflectionMeasurement, vals: list[float],
                      sensitivity: np.ndarray | None = None) -> np.ndarray:
    """Each repeat's deviation from the condition mean, less the part its own cutting force explains.

    With measured per-trial forces ``F_j`` (``m.trial_force_N``) the fit simulates the
    condition at their mean; a repeat's curve differs from the mean partly because its
    force did: ``(w_j - w_mean) - dw/dlogF (F_j / F_mean - 1)`` (``dw/dlogF`` from
    :func:`force_sensitivity` unless given). Without trial forces: ``w_j - w_mean``.
    """
    dev = m.repeats_m - m.deflection_m
    if m.trial_force_N is None or m.condition.cutting_force_N is None or m.n_repeats < 2:
        return dev
    s = sensitivity if sensitivity is not None else force_sensitivity(problem, m, vals)
    rel = np.asarray(m.trial_force_N, float) / m.condition.cutting_force_N - 1.0
    return dev - rel[:, None] * s[None, :]


def nuisance_propagation(problem: DeflectionProblem, Jc: list[np.ndarray], vals: list[float],
                          nuis: Nuisance, objective: GridObjective | None = None) -> np.ndarray:
    """Covariance added by the upstream parameters (delta method along their covariance's eigen-directions).

    For every eigenvector ``e_k`` (variance ``lambda_k``) of the upstream covariance the
    calibration curves are re-simulated at ``z -+ h e_k`` with ``h = 0.05 sqrt(lambda_k)``
    (halved if the simulator refuses a point): a local derivative, consistent with
    the cutting fit's own linearised covariance. Along the V_l-m ridge F_c(V) over
    the tested velocities hardly changes, and the directional derivative sees that
    directly instead of relying on cancelling derivatives along u and m. With an
    ``objective`` the curves are simulated on its frozen grids (smooth in the
    cutting parameters as well).
    """
    m0 = problem.model
    lam, vec = np.linalg.eigh(np.asarray(nuis.covariance, float))
    cuts = np.cumsum([m.depth_m.size for m in problem.measurements])[:-1]

    def curves(z: np.ndarray) -> np.ndarray:
        mod = TissueModel(m0.needle, nuis.tissue(m0.tissue, z), free=m0.free, template=m0.template,
                          carrier=m0.carrier, settings=m0.settings)
        if objective is not None:
            r = np.concatenate(objective.curves(vals, model=mod))
        else:
            r = DeflectionProblem(mod, problem.measurements).residuals(vals)
        m0.n_calls += mod.n_calls
        return r
    cols = []
    for k in range(lam.size):
        if not lam[k] > 0:
            continue
        h = 0.05 * math.sqrt(lam[k])
        for _ in range(5):
            zp, zm = nuis.z + h * vec[:, k], nuis.z - h * vec[:, k]
            if zp[0] > 0 and zm[0] > 0 and zp[2] > 0 and zm[2] > 0:
                try:
                    d = (curves(zp) - curves(zm)) / (2 * h)
                    break
                except Exception:  # noqa: BLE001 - e.g. insertion faster than V_l at the perturbed point
                    pass
            h /= 2
        else:
            raise ParameterError("cutting uncertainty: the simulator refuses every perturbed point")
        cols.append(d * math.sqrt(lam[k]))        # unit-variance coordinate along e_k
    if not cols:
        return np.zeros((len(vals), len(vals)))
    Jn = np.split(np.column_stack(cols), cuts, axis=0)
    return propagate(Jc, Jn, np.eye(len(cols)))
