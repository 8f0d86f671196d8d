"""Tables in the style of the paper: Table III (validation), Table IV (bicycle), Table I."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from ..identify.problem import DeflectionMeasurement, TissueModel
from ..model.bicycle import fit_bicycle

__all__ = ["ConditionPrediction", "predict_conditions", "table3", "table4", "table1"]


@dataclass(frozen=True, eq=False)
class ConditionPrediction:
    """Measured and simulated deflection of one condition on the measurement grid."""

    measurement: DeflectionMeasurement
    simulated_m: np.ndarray
    role: str  # "calibration" or "validation"

    @property
    def errors_m(self) -> np.ndarray:
        """Simulated minus mean measured deflection."""
        return self.simulated_m - self.measurement.deflection_m

    @property
    def rmse_m(self) -> float:
        """RMSE over depth [m]."""
        return float(np.sqrt(np.mean(self.errors_m**2)))


def predict_conditions(model: TissueModel, values: Sequence[float],
                       measurements: Sequence[DeflectionMeasurement],
                       roles: Mapping[str, str] | None = None) -> list[ConditionPrediction]:
    """Simulate every condition at the fitted values."""
    roles = roles or {}
    return [ConditionPrediction(m, model.simulate(values, m.condition, m.depth_m),
                                roles.get(m.condition.name, "validation")) for m in measurements]


def _rot_text(m: DeflectionMeasurement) -> str:
    r = m.condition.rotation_depths_m
    return " & ".join(f"{1e3 * d:g} mm" for d in r) if r else "–"


def table3(predictions: Sequence[ConditionPrediction]) -> pd.DataFrame:
    """Paper's Table III per condition, in mm.

    Columns: V [mm/s], rotation depth(s), template, role, repeats, w_exp(l) (mean
    measured final tip deflection), w_sim(l), e_max (largest |sim - mean| over
    depth), sigma(l) (std of the repeats' final deflection) and RMSE over depth.
    """
    rows = []
    for p in predictions:
        m = p.measurement
        rows.append({
            "condition": m.condition.name,
            "V [mm/s]": 1e3 * m.condition.velocity_m_s,
            "rotation depth(s)": _rot_text(m),
            "template": m.condition.template,
            "role": p.role,
            "repeats": m.n_repeats,
            "w_exp(l) [mm]": 1e3 * float(m.deflection_m[-1]),
            "w_sim(l) [mm]": 1e3 * float(p.simulated_m[-1]),
            "e_max [mm]": 1e3 * float(np.abs(p.errors_m).max()),
            "sigma(l) [mm]": 1e3 * float(m.std_m[-1]),
            "RMSE [mm]": 1e3 * p.rmse_m,
        })
    return pd.DataFrame(rows)


def table4(measurements: Sequence[DeflectionMeasurement],
           dynamic: Sequence[ConditionPrediction] | None = None) -> pd.DataFrame:
    """Paper's Table IV: the bicycle model fitted per condition, beside the dynamic model.

    The bicycle curvature is fitted to each condition's mean curve (as the paper
    does, one fit per condition), so it has an advantage the dynamic model,
    fitted once, does not.
    """
    dyn = {p.measurement.condition.name: p for p in (dynamic or [])}
    rows = []
    for m in measurements:
        f = fit_bicycle(m.depth_m, m.deflection_m, m.condition.rotation_depths_m)
        row = {"condition": m.condition.name, "V [mm/s]": 1e3 * m.condition.velocity_m_s,
               "rotation depth(s)": _rot_text(m),
               "kappa [1/m]": f.curvature_1_m,
               "bicycle w_sim(l) [mm]": 1e3 * f.final_deflection_m,
               "bicycle e_max [mm]": 1e3 * f.max_error_m,
               "bicycle RMSE [mm]": 1e3 * f.rmse_m}
        if m.condition.name in dyn:
            p = dyn[m.condition.name]
            row["dynamic RMSE [mm]"] = 1e3 * p.rmse_m
            row["dynamic e_max [mm]"] = 1e3 * float(np.abs(p.errors_m).max())
        rows.append(row)
    return pd.DataFrame(rows)


def table1(entries: Sequence[Mapping[str, object]]) -> pd.DataFrame:
    """Paper's Table I across phantoms.

    Each entry is a mapping with keys ``tissue``, ``V_l_m_s``, ``K_I0_Pa_sqrt_m``,
    ``m``, ``cutting_rmse_N``, ``E_Pa``, ``K_s_N_m2``, ``C_s_Ns_m2``,
    ``deflection_rmse_m`` (missing keys become empty cells; a parameter the
    data cannot identify should be given as the string ``"not identifiable"``).
    """
    def g(e, k, scale=1.0):
        v = e.get(k)
        return v * scale if isinstance(v, (int, float)) and not isinstance(v, bool) else v

    rows = [{
        "tissue": e.get("tissue"),
        "V_l [m/s]": g(e, "V_l_m_s"),
        "K_I0 [Pa sqrt(m)]": g(e, "K_I0_Pa_sqrt_m"),
        "m": g(e, "m"),
        "cutting RMSE [N]": g(e, "cutting_rmse_N"),
        "E [kPa]": g(e, "E_Pa", 1e-3),
        "K_s [N/m^2]": g(e, "K_s_N_m2"),
        "C_s [N s/m^2]": g(e, "C_s_Ns_m2"),
        "deflection RMSE [mm]": g(e, "deflection_rmse_m", 1e3),
    } for e in entries]
    return pd.DataFrame(rows)
