"""The uncertainty of the upstream sub-model values a candidate rescales.

Some candidates do not add physics: they rescale a sub-model an earlier stage identified
(``insertion_friction`` scales the friction stage's LuGre force levels by ``k``, null
``k = 1``).  Their null value is then not exact: it is the upstream stage's estimate, with
its own uncertainty.  A candidate value that differs from the null by no more than that
uncertainty is the upstream stage's error, not an unmodelled effect, so the decision rule
(:func:`~needle_id.diagnose.decision.compare`) tests the candidate's fitted value against
the null with the *combined* standard deviation, the candidate's own and the upstream
stage's (docs/diagnosis.md, section 3, "Decision rule").

:class:`FrictionLevel` is the friction stage's steady friction per unit length at the
insertion velocities, ``q(V) = F_C + sigma_2 V`` (beyond the Stribeck velocity), with the
honest standard deviation of :func:`~needle_id.identify.trial_friction.friction_interval_sd`:
the friction fit's noise error (with its F_C-sigma_2 correlation), the trial-to-trial scatter
of the phantom's friction seen in the cutting trials (one friction trial cannot show how far
its own level is from the phantom's mean; a common factor of every level) and the
disagreement with the cutting trials' own friction line that the standard errors do not
explain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from ..identify.trial_friction import ONE_TRIAL_NOTE, friction_interval_sd

__all__ = ["FrictionLevel", "upstream_rel_sd"]


@dataclass(frozen=True)
class FrictionLevel:
    """The friction stage's steady friction level and its uncertainty against the phantom's mean.

    Attributes
    ----------
    coulomb_N_m, viscous_Ns_m2 : float
        Identified Coulomb level ``F_C`` [N/m] and viscous coefficient ``sigma_2`` [N s/m^2].
    noise_cov : ((float, float), (float, float))
        Covariance of the friction fit's noise errors of ``(F_C, sigma_2)``.
    scatter_rel_sd : float
        Trial-to-trial relative sd of the friction levels (a common factor of all of them);
        0 when the friction stage already averages several trials (their spread is in its errors).
    excess_sd : (float, float)
        Model-discrepancy sd of ``F_C`` and ``sigma_2`` (their disagreement with the cutting
        trials' line beyond both standard errors).
    source : str
        What the uncertainty contains (for the report).
    """

    coulomb_N_m: float
    viscous_Ns_m2: float
    noise_cov: tuple[tuple[float, float], tuple[float, float]]
    scatter_rel_sd: float
    excess_sd: tuple[float, float]
    source: str

    def rel_sd(self, velocity_m_s: float | Sequence[float]) -> float:
        """Relative sd of ``q(V)``, RMS over the velocities ``velocity_m_s`` [m/s].

        ``var q = noise (with correlation) + (scatter_rel_sd q)^2 + excess_C^2 + V^2 excess_v^2``.
        """
        v = np.atleast_1d(np.asarray(velocity_m_s, float))
        q = self.coulomb_N_m + self.viscous_Ns_m2 * v
        (c00, c01), (_, c11) = self.noise_cov
        var = (c00 + 2 * v * c01 + v**2 * c11 + (self.scatter_rel_sd * q) ** 2
               + self.excess_sd[0] ** 2 + (v * self.excess_sd[1]) ** 2)
        if np.any(q <= 0):
            return math.inf
        return float(np.sqrt(np.mean(var / q**2)))

    @classmethod
    def from_stage(cls, table: Mapping[str, Any], between: Mapping[str, float] | None) -> FrictionLevel | None:
        """From the friction fit's table (``FrictionFit.to_dict()``: ``parameters`` and ``correlation``)
        and the cutting trials' friction (:func:`~needle_id.identify.trial_friction.friction_between_trials`).

        ``None`` when the uncertainty is not known: a parameter without a value or standard
        error, or a single friction trial without cutting trials to show its trial-to-trial
        scatter (its own noise error is then far too small: one trial's level is one draw of it).
        """
        pars = table.get("parameters") or {}
        rows = [pars.get(k) or {} for k in ("coulomb_N_m", "viscous_Ns_m2")]
        vals = [r.get("value") for r in rows]
        ses = [r.get("stderr") for r in rows]
        if any(x is None or not math.isfinite(x) for x in (*vals, *ses)):
            return None
        one_trial = any(ONE_TRIAL_NOTE in (r.get("note") or "") for r in rows)
        if one_trial and not (between and "rel_sd" in between):
            return None
        names = list((table.get("correlation") or {}).get("names") or [])
        mat = (table.get("correlation") or {}).get("matrix")
        rho = 0.0
        if mat is not None and "coulomb_N_m" in names and "viscous_Ns_m2" in names:
            r_ = mat[names.index("coulomb_N_m")][names.index("viscous_Ns_m2")]
            rho = float(r_) if r_ is not None and math.isfinite(r_) else 0.0
        if between and one_trial and not float(between.get("rel_sd", 0.0)) > 0 and between.get("raw_rel_sd"):
            # the slopes' own noise explained the whole between-trial spread (the estimate truncated to 0,
            # easily so from a few trials): the scatter is not shown to be 0, and the raw spread bounds it
            between = {**between, "rel_sd": float(between["raw_rel_sd"])}
        scatter = float(between.get("rel_sd", 0.0)) if between and one_trial else 0.0
        excess = []
        for k, v, se in zip(("coulomb_N_m", "viscous_Ns_m2"), vals, ses):
            sd = friction_interval_sd(v, se, between if one_trial else None, k) or 0.0
            # friction_interval_sd = sqrt(se^2 + (rel_sd v)^2 + excess^2): the excess part alone
            ex2 = sd**2 - se**2 - (scatter * v) ** 2 if one_trial else 0.0
            excess.append(math.sqrt(max(ex2, 0.0)))
        cov = ((ses[0] ** 2, rho * ses[0] * ses[1]), (rho * ses[0] * ses[1], ses[1] ** 2))
        src = ("the friction fit's noise error, the trial-to-trial friction scatter and the disagreement with "
               f"the friction of the {int(between['n'])} cutting trials" if one_trial else
               "the friction fit's standard errors (mean of several friction trials)")
        return cls(float(vals[0]), float(vals[1]), cov, scatter, (excess[0], excess[1]), src)


def upstream_rel_sd(upstream: Mapping[str, Any] | None, stage: str,
                    velocities_m_s: Sequence[float]) -> tuple[float | None, str]:
    """``(relative sd, source)`` of upstream stage ``stage`` at the insertion velocities; ``(None, why)``
    when it is not known."""
    u = (upstream or {}).get(stage)
    if u is None:
        return None, f"the {stage} stage's uncertainty is not known"
    sd = u.rel_sd(velocities_m_s)
    if not math.isfinite(sd):
        return None, f"the {stage} stage's uncertainty is not finite"
    return sd, u.source
