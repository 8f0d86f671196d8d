"""Friction as the cutting trials see it: between-trial scatter and a steady-law check (issue 9).

The friction test is a single trial; its white-noise standard errors cannot
show how far that trial's friction is from the phantom's mean. Every cutting
trial measures its own friction per unit length as the slope of force against
inserted length (:func:`~needle_id.identify.cutting.cutting_force_from_trials`
stores it per trial); these functions turn the slopes into a between-trial
scatter, an independent steady-law estimate and an honest interval.
"""

from __future__ import annotations

import math

import numpy as np

from ..params import LuGreParams
from .cutting import CuttingData

__all__ = ["ONE_TRIAL_NOTE", "friction_between_trials", "friction_interval_sd"]

#: note on each parameter of a friction result from a single friction trial
ONE_TRIAL_NOTE = ("one friction trial: the standard error is this trial's own fit and omits the "
                  "trial-to-trial scatter of the phantom's friction (record more friction trials)")


def friction_between_trials(data: CuttingData, friction: LuGreParams | None = None) -> dict[str, float] | None:
    """Friction as the cutting trials see it: trial-to-trial scatter and a steady-law check.

    Each cutting trial's steady window gives its friction per unit length as the
    slope of force against inserted length (the cutting force is constant at
    constant velocity), with a standard error from the regression.

    * Relative to the steady LuGre law of the friction fit at the trial's
      velocity, ``ratio_i = slope_i / q_ss(V_i)``: ``mean_ratio`` and ``rel_sd`` =
      sqrt(max(0, var(ratio) - mean(se_i^2))), the between-trial relative sd with
      the slopes' own noise taken out. One friction trial cannot show its own
      deviation from the phantom's mean friction; this is that scatter.
    * A straight line ``q = F_C + sigma_2 V`` through the slopes of the trials
      faster than 3 Stribeck velocities (the Stribeck term is < 1e-3 of the
      static excess there): ``coulomb_N_m``, ``viscous_Ns_m2`` with standard errors
      from the residual scatter (which contains the between-trial variation),
      an independent estimate over the cutting velocities, typically far beyond
      the friction test's; ``line_corr`` is the correlation of the line's two
      estimates (intercept and slope: ``-mean(V) / sqrt(mean(V^2))``).

    ``None`` with fewer than 3 usable trials; the ratio entries are absent
    without a friction fit, the line entries with fewer than 3 distinct velocities.
    """
    rows = [t for t in data.trials if math.isfinite(t.get("friction_slope_se_N_m", math.inf))]
    if len(rows) < 3:
        return None
    out: dict[str, float] = {"n": float(len(rows))}
    with_model = [t for t in rows if math.isfinite(t.get("friction_model_N_m", math.nan))
                  and t["friction_model_N_m"] > 0]
    if len(with_model) >= 3:
        r = np.array([t["friction_slope_N_m"] / t["friction_model_N_m"] for t in with_model])
        se = np.array([t["friction_slope_se_N_m"] / t["friction_model_N_m"] for t in with_model])
        var = float(np.var(r, ddof=1)) - float(np.mean(se**2))
        out.update(mean_ratio=float(np.mean(r)), rel_sd=math.sqrt(max(var, 0.0)),
                   raw_rel_sd=float(np.std(r, ddof=1)), slope_rel_se=float(np.sqrt(np.mean(se**2))))
    vs = friction.stribeck_velocity_m_s if friction is not None else 0.0
    fast = [t for t in rows if t["plateau_velocity_m_s"] > 3.0 * vs]
    V = np.array([t["plateau_velocity_m_s"] for t in fast])
    if V.size >= 4 and np.unique(np.round(V, 5)).size >= 3:
        q = np.array([t["friction_slope_N_m"] for t in fast])
        A = np.column_stack([np.ones_like(V), V])
        coef, *_ = np.linalg.lstsq(A, q, rcond=None)
        res = q - A @ coef
        s2 = float(res @ res) / (V.size - 2)
        cov = s2 * np.linalg.inv(A.T @ A)
        out.update(coulomb_N_m=float(coef[0]), coulomb_se_N_m=float(math.sqrt(cov[0, 0])),
                   viscous_Ns_m2=float(coef[1]), viscous_se_Ns_m2=float(math.sqrt(cov[1, 1])),
                   line_corr=float(cov[0, 1] / math.sqrt(cov[0, 0] * cov[1, 1])) if cov[0, 0] * cov[1, 1] > 0
                   else 0.0,
                   line_dof=float(V.size - 2), line_v_min_m_s=float(V.min()), line_v_max_m_s=float(V.max()))
    return out


def friction_interval_sd(value: float | None, stderr: float | None, between: dict[str, float] | None,
                         key: str, *, coulomb: tuple[float, float | None] | None = None) -> float | None:
    """Standard deviation of a friction-test parameter against the phantom's mean friction.

    ``sqrt(se^2 + (rel_sd value)^2 + excess^2)``: the friction fit's noise standard
    error, the between-trial scatter of :func:`friction_between_trials` (the
    test is one trial), and, for ``coulomb_N_m`` / ``viscous_Ns_m2``, the part of
    the disagreement with the cutting trials' line ``d`` that the two
    standard errors do not explain, ``excess^2 = max(0, d^2 - se_a^2 - se_b^2)``
    (a model-discrepancy term, as in a Birge-ratio combination). ``static_N_m`` has
    no line to check it against; with ``coulomb`` (the friction test's Coulomb value
    and standard error) it takes the Coulomb level's relative excess: one friction
    trial's draw is a common factor of all its levels (issue 11g). ``None``
    without a value.
    """
    if value is None:
        return None
    se_a2 = (stderr or 0.0) ** 2
    if between:
        se_a2 += (between.get("rel_sd", 0.0) * value) ** 2
    var = se_a2
    se_key = {"coulomb_N_m": "coulomb_se_N_m", "viscous_Ns_m2": "viscous_se_Ns_m2"}.get(key)
    if between and key in between and se_key in between:
        b, se_b = between[key], between[se_key]
        var += max(0.0, (value - b) ** 2 - se_a2 - se_b**2)
    elif key == "static_N_m" and coulomb is not None and coulomb[0]:
        fc = float(coulomb[0])
        ex = friction_interval_sd(fc, coulomb[1], between, "coulomb_N_m")
        base = friction_interval_sd(fc, coulomb[1], {k: v for k, v in (between or {}).items()
                                                     if k not in ("coulomb_N_m", "coulomb_se_N_m")},
                                    "coulomb_N_m")
        excess2 = max(0.0, (ex or 0.0) ** 2 - (base or 0.0) ** 2)
        var += excess2 * (value / fc) ** 2
    return math.sqrt(var) if var > 0 else None
