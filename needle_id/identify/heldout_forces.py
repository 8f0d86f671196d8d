"""Held-out conditions predicted with the cutting law and with their own measured cutting force.

A held-out insertion predicted with the cutting stage's law carries that law's error at
the condition's velocity plus its trials' own cutting-force scatter (each trial has its
own toughness): that is what a user predicting a new insertion gets, and it stays the
headline prediction. Simulated instead with the force its own insertions measured (base
``Fx``, :mod:`~needle_id.identify.insertion_force`), the check tests the tissue model
(K_s, C_s, the rest of the model) rather than the cutting-law scatter. Both RMSEs are
returned, labelled.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import ParameterError
from ..model.forces import cutting_force_N
from .insertion_force import InsertionForceRecord, attach_insertion_forces
from .problem import DeflectionMeasurement, DeflectionProblem, TissueModel

__all__ = ["heldout_force_rows"]


def _rmse_mm(sim: np.ndarray, m: DeflectionMeasurement) -> float:
    return float(1e3 * np.sqrt(np.mean((np.asarray(sim) - m.deflection_m) ** 2)))


def heldout_force_rows(model: TissueModel, values: Sequence[float], measurements: Sequence[DeflectionMeasurement],
                       records: Mapping[str, Sequence[InsertionForceRecord]],
                       spread_mm: Mapping[str, float] | None = None) -> list[dict[str, Any]]:
    """One row per condition: RMSE with the cutting law and with the condition's measured force.

    Parameters
    ----------
    model : TissueModel
        The fitted model (its free parameters set by ``values``).
    values : sequence of float
        Fitted free parameters (the slope correction of the forces is taken there).
    measurements : sequence of DeflectionMeasurement
        The conditions to predict (e.g. the held-out ones); rotated and template
        insertions included.
    records : mapping
        Robot/F-T records per condition name, in repeat order (conditions without them
        get only the law's RMSE and the reason).
    spread_mm : mapping, optional
        Repeat spread per condition: adds both ratios.

    Returns
    -------
    list of dict
        ``condition``, ``rmse_law_mm`` (cutting law: the prediction), ``rmse_measured_force_mm``
        (the condition's measured force; None with ``reason`` when not available),
        ``cutting_force_law_N``, ``cutting_force_measured_N``, ``n_force_trials`` and, with
        ``spread_mm``, ``spread_mm``, ``ratio_law``, ``ratio_measured_force``.
    """
    meas = tuple(measurements)
    if not meas:
        return []
    forced: dict[str, Any] = {}
    reasons: dict[str, str] = {}
    try:
        prob, rows = attach_insertion_forces(DeflectionProblem(model, meas), records, values,
                                             rotations_and_template=True)
        forced = {m.condition.name: m for m in prob.measurements if m.condition.cutting_force_N is not None}
        reasons = {r["condition"]: r.get("reason", "") for r in rows if not r["used"]}
    except (ParameterError, ValueError, FloatingPointError) as exc:   # e.g. the simulator refuses a condition
        reasons = {m.condition.name: f"force extraction failed: {exc}" for m in meas}
    out = []
    for m in meas:
        c = m.condition
        law = _rmse_mm(model.simulate(values, c, m.depth_m), m)
        row: dict[str, Any] = dict(condition=c.name, rmse_law_mm=law, rmse_measured_force_mm=None,
                                   cutting_force_law_N=float(cutting_force_N(c.velocity_m_s, model.tissue, model.needle)),
                                   cutting_force_measured_N=None, n_force_trials=0, reason="")
        fm = forced.get(c.name)
        if fm is not None:
            try:
                row.update(rmse_measured_force_mm=_rmse_mm(model.simulate(values, fm.condition, m.depth_m), m),
                           cutting_force_measured_N=float(fm.condition.cutting_force_N),
                           n_force_trials=int(len(fm.trial_force_N)))
            except (ParameterError, ValueError, FloatingPointError) as exc:
                row["reason"] = f"simulation with the measured force failed: {exc}"
        else:
            row["reason"] = reasons.get(c.name, "no measured force")
        if spread_mm is not None:
            s = spread_mm.get(c.name)
            ok = s is not None and math.isfinite(s) and s > 0
            row.update(spread_mm=s, ratio_law=law / s if ok else None,
                       ratio_measured_force=(row["rmse_measured_force_mm"] / s
                                             if ok and row["rmse_measured_force_mm"] is not None else None))
        out.append(row)
    return out

