"""Validation of a fitted model against every insertion: Tables III and IV, base forces (Fig. 8a).

Plain functions of measurements and simulations; the validation stage of
``needle-id fit`` and :func:`needle_id.fit` call them.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from .tables import ConditionPrediction, table3, table4

__all__ = ["FORCE_COLUMNS", "measured_forces", "ValidationTables", "validation_tables", "base_forces_figure",
           "rms_of"]

#: Base force/torque columns: (column, label, unit).
FORCE_COLUMNS = (("Fx_N", "axial force", "N"), ("Fy_N", "lateral force", "N"), ("Mz_Nm", "in-plane torque", "N m"))


def measured_forces(exp: Any, grid_m: np.ndarray) -> dict[str, np.ndarray]:
    """Base force/torque of one insertion against tip depth (advancing part), on ``grid_m``."""
    robot, ft = exp.load_robot(), exp.load_ft()
    t = robot["time_s"].to_numpy(float)
    x = 1e-3 * robot["position_mm"].to_numpy(float)
    end = int(np.argmax(x >= x.max() - 2e-4)) + 1
    adv = np.zeros(x.size, bool)
    adv[:end] = True
    adv &= np.concatenate([[False], np.diff(x) > 0])
    out = {}
    for col, _, _ in FORCE_COLUMNS:
        f = np.interp(t, ft["time_s"].to_numpy(float), ft[col].to_numpy(float))
        out[col] = np.interp(grid_m, x[adv], f[adv], left=np.nan, right=np.nan)
    return out


def rms_of(values: Sequence[float]) -> float | None:
    """Root mean square of per-condition RMSEs (``None`` when there are none)."""
    v = np.asarray(list(values), float)
    return float(np.sqrt(np.mean(v**2))) if v.size else None


@dataclass(frozen=True, eq=False)
class ValidationTables:
    """Tables III, IV and the base-force RMSEs, the predictions and the force curves per condition."""

    table3: pd.DataFrame
    table4: pd.DataFrame
    base_forces: pd.DataFrame
    predictions: list[ConditionPrediction]
    curves: dict[str, dict[str, np.ndarray]]

    @property
    def validation_rmse_mm(self) -> float | None:
        """RMS over the validation conditions of their deflection RMSE [mm]."""
        return rms_of(self.table3[self.table3.role == "validation"]["RMSE [mm]"])

    @property
    def calibration_rmse_mm(self) -> float | None:
        """RMS over the calibration conditions of their deflection RMSE [mm] (on the condition grid)."""
        return rms_of(self.table3[self.table3.role == "calibration"]["RMSE [mm]"])


def validation_tables(measurements: Sequence[Any], sims: Mapping[str, Any], roles: Mapping[str, str],
                      experiments: Mapping[str, Sequence[Any]]) -> ValidationTables:
    """Tables III/IV and the base forces of every condition.

    Parameters
    ----------
    measurements : sequence of DeflectionMeasurement
        One per condition.
    sims : mapping
        Condition name -> :class:`SimulationResult` at the fitted values.
    roles : mapping
        Condition name -> ``"calibration"`` or ``"validation"``.
    experiments : mapping
        Condition name -> the insertion experiments averaged (for the base forces).
    """
    preds = [ConditionPrediction(m, sims[m.condition.name].tip_deflection_at_depth(m.depth_m),
                                 roles[m.condition.name]) for m in measurements]
    t3, t4 = table3(preds), table4(measurements, preds)
    rows, curves = [], {}
    for m in measurements:
        c = m.condition
        grid = np.arange(2e-3, c.depth_m - 1e-3, 1e-3)
        rec = [measured_forces(e, grid) for e in experiments.get(c.name, [])]
        sim = sims[c.name]
        adv = np.concatenate([[True], np.diff(sim.depth_m) > 0])
        row: dict[str, Any] = {"condition": c.name, "role": roles[c.name], "repeats": len(rec)}
        curves[c.name] = dict(depth_mm=1e3 * grid)
        for col, _, _ in FORCE_COLUMNS:
            with warnings.catch_warnings():   # depths no repeat reached are NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                meas_mean = np.nanmean(np.array([r[col] for r in rec]), axis=0)
            simv = np.interp(grid, sim.depth_m[adv], getattr(sim, col)[adv])
            ok = np.isfinite(meas_mean)
            row[f"{col} RMSE"] = float(np.sqrt(np.mean((simv[ok] - meas_mean[ok]) ** 2)))
            curves[c.name][f"{col}_measured"] = meas_mean
            curves[c.name][f"{col}_simulated"] = simv
        rows.append(row)
    return ValidationTables(t3, t4, pd.DataFrame(rows), preds, curves)


def base_forces_figure(v: ValidationTables) -> Any:
    """Measured (mean) and simulated base forces of one rotated and one straight condition."""
    import matplotlib.pyplot as plt

    meas = [p.measurement for p in v.predictions]
    pick = [m.condition.name for m in meas if m.condition.rotation_depths_m][:1] + \
           [m.condition.name for m in meas if not m.condition.rotation_depths_m][:1]
    fig, axes = plt.subplots(len(pick) or 1, 3, figsize=(13, 3.2 * max(len(pick), 1)),
                             squeeze=False, constrained_layout=True)
    for r, name in enumerate(pick):
        cv = v.curves[name]
        for k, (col, label, unit) in enumerate(FORCE_COLUMNS):
            ax = axes[r, k]
            ax.plot(cv["depth_mm"], cv[f"{col}_measured"], "k--", label="measured (mean)")
            ax.plot(cv["depth_mm"], cv[f"{col}_simulated"], "C3-", label="model")
            ax.set_title(f"{name}: {label}", fontsize=9)
            ax.set_xlabel("depth [mm]")
            ax.set_ylabel(f"{col.split('_')[0]} [{unit}]")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    return fig
