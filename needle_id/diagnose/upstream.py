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
honest covariance of its two levels: the friction fit's noise error (with its F_C-sigma_2
correlation), the trial-to-trial scatter of the phantom's friction seen in the cutting
trials (one friction trial cannot show how far its own level is from the phantom's mean; a
common factor of every level) and the disagreement with the cutting trials' own friction line
that the standard errors do not explain (one disagreement of two lines: the Coulomb and viscous
parts are correlated, :func:`excess_covariance`).

What the check needs is the sd of the ``k`` the refit would fit with no effect present.  The
refit fits ``k`` mainly in the insertions' base force, ``Fx(L) = F_ax(V) + k q(V) L`` over the
inserted lengths ``L`` of the Fx window at each calibration velocity, by least squares with one
weight per stream, so an error ``e_i`` of the friction stage's ``q(V_i)`` and an error ``dF_i``
of the cutting stage's axial cutting force ``F_ax(V_i)`` move it by (first order)

``dk = (sum_i q_i (dF_i S1 - e_i S2)) / (sum_i q_i^2 S2)``,  ``S1 = mean(L)``, ``S2 = mean(L^2)``,

with ``e_i`` the stage's ``q`` minus the truth and ``dF_i`` the truth minus the stage's ``F_ax``
(a cutting force read low raises ``k``; a friction level read high lowers it; only the sd is used).
The cutting law's error moves the transverse tip force's share of Fx too, ``F_eta w'(l)`` (twice with
the tissue held: the tip slope follows the transverse force; an upper bound once K_s and C_s are refitted,
:func:`transverse_share_N`), so ``F_ax`` stands for ``F_ax + 2 mean(L F_eta w'(l)) / mean(L)`` when that
share is given (from the base's simulation).

:meth:`FrictionLevel.rel_sd` is the sd of that ``dk``: the friction part (a weighted mean of the
relative errors ``e_i / q_i``, weights ``q_i^2``) and, with a :class:`CuttingLevel` and the Fx
window, the cutting part (the cutting law's covariance carried to ``F_ax(V_i)``), taken as
independent (the friction test and the cutting trials are separate records; with the cutting
stage's ``friction_removal = "lugre"`` the cutting force is the trials' force minus the friction
stage's ``L q``, so the two errors are correlated and that independence is an approximation).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..identify.trial_friction import ONE_TRIAL_NOTE, friction_interval_sd

__all__ = ["CuttingLevel", "FrictionLevel", "excess_covariance", "model_axial_at_rest_N", "transverse_share_N",
           "upstream_rel_sd"]

Matrix2 = tuple[tuple[float, float], tuple[float, float]]


def _mat(a: Any) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(x) for x in row) for row in np.asarray(a, float))


def excess_covariance(diff: tuple[float, float], noise: Matrix2, excess_sd: tuple[float, float]) -> Matrix2:
    """Covariance of the (Coulomb, viscous) model discrepancy from one disagreement of two friction lines.

    ``diff = (d_C, d_v)`` is the friction test's line minus the cutting trials' line, ``noise`` the
    covariance of ``diff`` the standard errors explain (both fits' noise, the trial-to-trial scatter),
    ``excess_sd`` the per-level excess ``sqrt(max(0, d^2 - noise_kk))`` (Birge-type, as
    :func:`~needle_id.identify.trial_friction.friction_interval_sd`).  The off-diagonal term is the
    same moment estimate, ``d_C d_v - noise_Cv`` (``E[d d^T] = Delta Delta^T + noise`` for a fixed
    discrepancy ``Delta``), as a correlation clipped to [-1, 1] so that the matrix is positive
    semi-definite; 0 when either excess is 0.  A single discrepancy is one direction, so the
    correlation is +-1: two lines that cross inside the velocity range disagree little there,
    which independent excesses would not see.  With ``excess_sd`` the excesses of this ``noise``
    (``ex_k^2 = d_k^2 - noise_kk``, both positive) and ``noise`` positive semi-definite it is
    exactly ``sign(d_C d_v)``, whatever ``noise_Cv``: ``|noise_Cv| <= sqrt(noise_CC noise_vv) <
    |d_C d_v|`` fixes the sign, and ``(d_C d_v - noise_Cv)^2 - ex_C^2 ex_v^2 = det(noise)
    (d^T noise^-1 d - 1) >= 0`` (as ``d^T noise^-1 d >= d_C^2 / noise_CC > 1``) the clipping;
    for a singular ``noise`` by continuity.  This needs ``noise_kk`` to be exactly the variances the
    excesses were taken against (as :meth:`FrictionLevel.from_stage` builds them).

    Parameters
    ----------
    diff : (float, float)
        ``(d_C, d_v)``: friction-test line minus cutting-trials line [N/m, N s/m^2].
    noise : ((float, float), (float, float))
        Covariance of ``diff`` that the standard errors explain.
    excess_sd : (float, float)
        Per-level excess sds (the diagonal's square roots).

    Returns
    -------
    ((float, float), (float, float))
        The excess covariance, positive semi-definite.
    """
    ec, ev = (float(x) for x in excess_sd)
    rho = 0.0
    if ec > 0 and ev > 0:
        rho = min(1.0, max(-1.0, (float(diff[0]) * float(diff[1]) - float(noise[0][1])) / (ec * ev)))
    c = rho * ec * ev
    return ((ec * ec, c), (c, ev * ev))


def model_axial_at_rest_N(tissue: Any, needle: Any) -> float:
    """``F_0``: the insertion model's axial cutting force ``sin(alpha) F_c(V -> 0)`` of ``tissue`` and
    ``needle`` [N] (:func:`~needle_id.model.forces.cutting_force_N`)."""
    from ..model.forces import cutting_force_N

    return float(cutting_force_N(0.0, tissue, needle)) * math.sin(needle.bevel_angle_rad)


@dataclass(frozen=True)
class CuttingLevel:
    """The cutting stage's axial cutting force law and the covariance of its coordinates.

    ``F_ax(V) = F_0 / (1 - (V / V_l)^m)^2`` (paper eqs. 20-22, axial component), with the
    cutting fit's covariance of ``(K_I0, u, m)``, ``V_l = v_max (1 + e^u)``
    (:class:`~needle_id.identify.cutting.CuttingFit`, ``covariance_internal``: the mean force's
    error, widened to the profile intervals).

    Attributes
    ----------
    K_I0_Pa_sqrt_m, limiting_crack_speed_m_s, crack_exponent_m : float
        The cutting fit's best values.
    covariance_internal : 3 x 3 tuple
        Covariance of ``(K_I0, u, m)``.
    vmax_m_s : float
        Fastest cutting-trial velocity (``v_max`` of ``u``).
    axial_N_at_rest : float
        ``F_0``: the insertion model's axial cutting force as ``V -> 0`` [N] (``sin(alpha) w_c K_I0^2 / E'``
        of the tissue and needle the refit simulates).
    """

    K_I0_Pa_sqrt_m: float
    limiting_crack_speed_m_s: float
    crack_exponent_m: float
    covariance_internal: tuple[tuple[float, ...], ...]
    vmax_m_s: float
    axial_N_at_rest: float

    def axial_N(self, velocity_m_s: float | Sequence[float]) -> NDArray:
        """Axial cutting force ``F_ax(V)`` [N]."""
        v = np.abs(np.atleast_1d(np.asarray(velocity_m_s, float)))
        r = (v / self.limiting_crack_speed_m_s) ** self.crack_exponent_m
        return self.axial_N_at_rest / (1.0 - r) ** 2

    def log_gradient(self, velocity_m_s: float | Sequence[float]) -> NDArray:
        """``d ln F_ax(V) / d(K_I0, u, m)``, one row per velocity.

        ``2 / K_I0``; ``-2 m r (1 - v_max / V_l) / (1 - r)``; ``2 r ln(V / V_l) / (1 - r)``, ``r = (V / V_l)^m``.
        """
        v = np.abs(np.atleast_1d(np.asarray(velocity_m_s, float)))
        vl, m = self.limiting_crack_speed_m_s, self.crack_exponent_m
        r = (v / vl) ** m
        with np.errstate(divide="ignore", invalid="ignore"):
            dm = np.where(v > 0, 2.0 * r * np.log(np.where(v > 0, v, 1.0) / vl) / (1.0 - r), 0.0)
        du = -2.0 * m * r * (1.0 - self.vmax_m_s / vl) / (1.0 - r)
        return np.column_stack([np.full_like(v, 2.0 / self.K_I0_Pa_sqrt_m), du, dm])

    def rel_cov(self, velocity_m_s: float | Sequence[float]) -> NDArray:
        """Covariance of the relative errors ``dF_ax(V_i) / F_ax(V_i)`` (linear in the coordinates)."""
        g = self.log_gradient(velocity_m_s)
        return g @ np.asarray(self.covariance_internal, float) @ g.T

    @classmethod
    def from_stage(cls, cutting: Mapping[str, Any] | None, axial_N_at_rest: float | None) -> CuttingLevel | None:
        """From the cutting stage's result (``best_fit``, ``covariance_internal``, ``vmax_m_s``; the
        ``cutting`` stage's stored result or a :class:`~needle_id.identify.cutting.CuttingFit`'s fields) and
        the insertion model's ``F_0``.  ``None`` when any is missing or not finite (a fit without a
        velocity-dependent law: ``V_l`` infinite, or no covariance).

        Parameters
        ----------
        cutting : mapping or None
            The cutting stage's result.
        axial_N_at_rest : float or None
            The insertion model's axial cutting force at rest ``F_0`` [N].

        Returns
        -------
        CuttingLevel or None
        """
        if not cutting or axial_N_at_rest is None or not math.isfinite(axial_N_at_rest) or axial_N_at_rest <= 0:
            return None
        bf, cov, vmax = cutting.get("best_fit") or {}, cutting.get("covariance_internal"), cutting.get("vmax_m_s")
        try:
            k0, vl, m = (float(bf[k]) for k in ("K_I0_Pa_sqrt_m", "limiting_crack_speed_m_s", "crack_exponent_m"))
        except (KeyError, TypeError, ValueError):
            return None
        if cov is None or vmax is None:
            return None
        c = np.asarray(cov, float)
        if c.shape != (3, 3) or not np.all(np.isfinite(c)) or not all(math.isfinite(x) and x > 0
                                                                       for x in (k0, vl, m, float(vmax))):
            return None
        return cls(k0, vl, m, _mat(c), float(vmax), float(axial_N_at_rest))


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
    excess_cov : ((float, float), (float, float))
        Model-discrepancy covariance of ``(F_C, sigma_2)``: their disagreement with the cutting trials'
        line beyond both standard errors (:func:`excess_covariance`).
    source : str
        What the uncertainty contains (for the report).
    cutting : CuttingLevel or None
        The cutting stage's law and covariance: its error is absorbed by ``k`` in ``Fx`` (``None``: not
        known, the part is left out and ``source`` says so).
    fx_window_m : (float, float) or None
        Inserted lengths ``[L_0, L_1]`` over which the refit fits the calibration insertions' ``Fx``
        (needed for the cutting part).
    """

    coulomb_N_m: float
    viscous_Ns_m2: float
    noise_cov: Matrix2
    scatter_rel_sd: float
    excess_cov: Matrix2
    source: str
    cutting: CuttingLevel | None = None
    fx_window_m: tuple[float, float] | None = None

    @property
    def excess_sd(self) -> tuple[float, float]:
        """Model-discrepancy sd of ``F_C`` and ``sigma_2`` (the diagonal of ``excess_cov``)."""
        return math.sqrt(self.excess_cov[0][0]), math.sqrt(self.excess_cov[1][1])

    def level_cov(self) -> NDArray:
        """Covariance of ``(F_C, sigma_2)``: noise + common scatter factor + excess."""
        th = np.array([self.coulomb_N_m, self.viscous_Ns_m2])
        return (np.asarray(self.noise_cov, float) + self.scatter_rel_sd**2 * np.outer(th, th)
                + np.asarray(self.excess_cov, float))

    def q_N_m(self, velocity_m_s: float | Sequence[float]) -> NDArray:
        """Steady friction per unit length ``q(V) = F_C + sigma_2 V`` [N/m]."""
        return self.coulomb_N_m + self.viscous_Ns_m2 * np.atleast_1d(np.asarray(velocity_m_s, float))

    def q_cov(self, velocity_m_s: float | Sequence[float]) -> NDArray:
        """Covariance of ``q(V_i)`` between the velocities [N^2/m^2]."""
        v = np.atleast_1d(np.asarray(velocity_m_s, float))
        g = np.column_stack([np.ones_like(v), v])
        return g @ self.level_cov() @ g.T

    def _weights(self, velocity_m_s: float | Sequence[float]) -> NDArray | None:
        q = self.q_N_m(velocity_m_s)
        return None if np.any(q <= 0) else q / float(q @ q)

    def friction_sd(self, velocity_m_s: float | Sequence[float]) -> float:
        """Sd of the ``k`` a refit fits from the friction stage's error alone (``inf`` when ``q <= 0``).

        ``sum_i a_i e_i / q_i`` with weights ``a_i = q_i^2 / sum q^2``: the least-squares scale of
        ``q`` over equal Fx windows (one velocity: the relative sd of ``q(V)``; a common factor: itself).
        """
        a = self._weights(velocity_m_s)
        if a is None:
            return math.inf
        return float(math.sqrt(max(float(a @ self.q_cov(velocity_m_s) @ a), 0.0)))

    def window_lever_1_m(self) -> float | None:
        """``S1 / S2 = mean(L) / mean(L^2)`` of the Fx window (uniform in ``L``) [1/m]; ``None`` without one."""
        if self.fx_window_m is None:
            return None
        a, b = (float(x) for x in self.fx_window_m)
        if not (0 <= a < b):
            return None
        return 0.5 * (a + b) / ((a * a + a * b + b * b) / 3.0)

    def cutting_sd(self, velocity_m_s: float | Sequence[float],
                   from_law: Sequence[bool] | None = None,
                   transverse_N: Sequence[float] | None = None) -> float | None:
        """Sd of the ``k`` a refit fits from the cutting stage's error of the cutting force alone.

        ``dk = (S1 / S2) sum_i q_i dF_i / sum q^2`` (module docstring); ``None`` without the cutting
        level or the Fx window; ``inf`` at a velocity at or beyond the law's ``V_l``.  ``from_law``:
        per velocity, whether that condition's cutting force comes from the law (default all); a
        condition with a measured cutting force carries none of the law's error (its own measurement
        error is left out).  ``transverse_N``: per velocity, the transverse cutting force's share of
        that condition's Fx as an equivalent axial force (:func:`transverse_share_N`; the law's relative
        error moves ``F_ax + T`` in the fit of ``k``); default none (``dF_i`` of ``F_ax`` alone, which
        reads the sd low by the share: 4.8 % with a 20 degree bevel, ``tests/test_diagnose_upstream.py``).

        Raises
        ------
        ValueError
            ``from_law`` or ``transverse_N`` does not hold one entry per velocity, or a transverse share is
            not finite (the diagnosis then falls back to the sd without the share, and says so).
        """
        lever, a = self.window_lever_1_m(), self._weights(velocity_m_s)
        if self.cutting is None or lever is None or a is None:
            return None
        v = np.atleast_1d(np.asarray(velocity_m_s, float))
        mask = np.ones(v.size, bool) if from_law is None else np.asarray(from_law, bool).reshape(-1)
        if mask.size != v.size:
            raise ValueError(f"cutting_sd: {mask.size} from_law flags for {v.size} velocities")
        tr = np.zeros(v.size) if transverse_N is None else np.asarray(transverse_N, float).reshape(-1)
        if tr.size != v.size:
            raise ValueError(f"cutting_sd: {tr.size} transverse shares for {v.size} velocities")
        if not np.all(np.isfinite(tr)):
            raise ValueError(f"cutting_sd: a transverse share is not finite ({tr.tolist()})")
        if not mask.any():
            return 0.0
        if np.any(np.abs(v[mask]) >= self.cutting.limiting_crack_speed_m_s):
            return math.inf                                      # the law is singular there
        vl = np.where(mask, v, 0.0)                              # masked entries: any valid velocity (zeroed below)
        b = lever * a * (self.cutting.axial_N(vl) + tr) * mask   # dk = b . (dF / F)
        return float(math.sqrt(max(float(b @ self.cutting.rel_cov(vl) @ b), 0.0)))

    def rel_sd(self, velocity_m_s: float | Sequence[float], cutting: bool | Sequence[bool] = True,
               transverse_N: Sequence[float] | None = None) -> float:
        """Sd of the friction scale ``k`` the refit fits at the calibration velocities ``velocity_m_s`` [m/s]
        with no effect present: the friction and (when known) the cutting parts in quadrature.

        ``cutting``: ``False`` leaves the cutting part out (``k`` is not fitted in Fx, so the law's
        error does not reach it); a sequence gives, per velocity, whether that condition's cutting
        force comes from the law (:meth:`cutting_sd`, as ``transverse_N``)."""
        f = self.friction_sd(velocity_m_s)
        if cutting is False:
            return f
        c = self.cutting_sd(velocity_m_s, None if cutting is True else cutting, transverse_N)
        return math.hypot(f, c) if c is not None else f

    def with_cutting(self, cutting: CuttingLevel | None, fx_window_m: tuple[float, float] | None) -> FrictionLevel:
        """This level with the cutting stage's law and the Fx window (the ``source`` text updated)."""
        base = self.source.split(_SEP)[0]
        if cutting is None or fx_window_m is None:
            return dataclasses.replace(self, cutting=None, fx_window_m=None,
                                       source=base + _SEP + _NO_CUTTING)
        lo, hi = (1e3 * float(x) for x in fx_window_m)
        src = (base + _SEP + f"and the cutting law's standard error, which k absorbs in Fx "
               f"(projected through the refit's Fx fit over {lo:.3g}-{hi:.3g} mm inserted)")
        return dataclasses.replace(self, cutting=cutting, fx_window_m=(float(fx_window_m[0]), float(fx_window_m[1])),
                                   source=src)

    @classmethod
    def from_stage(cls, table: Mapping[str, Any], between: Mapping[str, float] | None) -> FrictionLevel | None:
        """From the friction fit's table (``FrictionFit.to_dict()``: ``parameters`` and ``correlation``)
        and the cutting trials' friction (:func:`~needle_id.identify.trial_friction.friction_between_trials`).

        ``None`` when the uncertainty is not known: a parameter without a value or standard
        error, or a single friction trial without cutting trials to show its trial-to-trial
        scatter (its own noise error is then far too small: one trial's level is one draw of it).
        Without the cutting stage's law (:meth:`with_cutting`).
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
        ex_cov: Matrix2 = ((0.0, 0.0), (0.0, 0.0))
        if one_trial and between and all(k in between for k in ("coulomb_N_m", "coulomb_se_N_m", "viscous_Ns_m2",
                                                                 "viscous_se_Ns_m2")):
            # the noise the standard errors explain in the difference of the two lines (its off-diagonal):
            # the test's noise (with its correlation), the common scatter factor and the line's own errors
            se_b = (float(between["coulomb_se_N_m"]), float(between["viscous_se_Ns_m2"]))
            # the line's own intercept-slope correlation (friction_between_trials' line_corr) enters only the
            # noise's off-diagonal, which cannot change the excess covariance (excess_covariance: with both
            # excesses positive the correlation is sign(d_C d_v) whatever that off-diagonal), so a cutting stage
            # stored before line_corr existed gives the same level: read when present (kept for the record, in
            # the noise matrix), else 0, with no warning
            line_c = float(between["line_corr"]) * se_b[0] * se_b[1] if "line_corr" in between else 0.0
            n01 = cov[0][1] + scatter**2 * vals[0] * vals[1] + line_c
            noise: Matrix2 = ((ses[0] ** 2 + (scatter * vals[0]) ** 2 + se_b[0] ** 2, n01),
                              (n01, ses[1] ** 2 + (scatter * vals[1]) ** 2 + se_b[1] ** 2))
            ex_cov = excess_covariance((vals[0] - between["coulomb_N_m"], vals[1] - between["viscous_Ns_m2"]),
                                       noise, (excess[0], excess[1]))
        src = ("the friction fit's noise error, the trial-to-trial friction scatter and the disagreement with "
               f"the friction of the {int(between['n'])} cutting trials (Coulomb and viscous parts correlated)"
               if one_trial else "the friction fit's standard errors (mean of several friction trials)")
        return cls(float(vals[0]), float(vals[1]), cov, scatter, ex_cov, src + _SEP + _NO_CUTTING)


_SEP = "; "     # between the friction stage's part of ``source`` and the cutting stage's
_NO_CUTTING = "the cutting law's uncertainty (absorbed by k in Fx) is not known: left out"


def transverse_share_N(result: Any, fx_window_m: tuple[float, float]) -> float:
    """The transverse cutting force's share of a simulated insertion's Fx, as the equivalent axial force the
    cutting law's error moves in the fit of ``k`` [N].

    The carrier's Fx holds the tip force's axial component ``F_xi + F_eta w'(l)``
    (:func:`~needle_id.model.base_forces.base_forces`; MODEL-NOTES point 3).  The law's relative error
    ``eps`` moves ``F_xi`` and ``F_eta`` by ``eps`` and, with the tissue's K_s and C_s held, the tip slope
    ``w'(l)`` by about ``eps`` too (to first order), so the share ``T(L) = F_eta w'(l)`` moves by
    ``2 eps T(L)`` and Fx by ``eps (F_ax + 2 T(L))``.  The diagnosis refits K_s and C_s to the deflection,
    which takes back part of the slope's move (a check with them refitted found a factor about 1.4, not 2):
    the doubled share is an upper bound, so the sd errs on the safe side (by about 1 % there;
    docs/diagnosis.md).  In the least-squares ``k`` over the Fx
    window (uniform in ``L``; module docstring) that is ``F_ax + 2 mean(L T) / mean(L)``: returned is
    ``2 mean(L T) / mean(L)``, the values at ``L`` read from the simulation at the tip's first arrival
    (held beyond its final depth).

    Parameters
    ----------
    result : SimulationResult
        The base model's simulation of one calibration condition (``depth_m``, ``cutting_transverse_N``,
        ``tip_slope_rad``).
    fx_window_m : (float, float)
        Inserted lengths ``[L_0, L_1]`` of the Fx fit [m].

    Returns
    -------
    float
        The equivalent axial force [N] (0 for a straight needle); not finite when the simulation's tip
        slope or transverse force is (the caller checks: ``cutting_sd`` refuses it).

    Raises
    ------
    ValueError
        The window is not ``0 <= L_0 < L_1``.
    """
    a, b = (float(x) for x in fx_window_m)
    if not (0 <= a < b):
        raise ValueError(f"transverse_share_N: the Fx window {fx_window_m!r} must have 0 <= L_0 < L_1")
    x = np.maximum.accumulate(np.asarray(result.depth_m, float))
    keep = np.concatenate([[True], np.diff(x) > 0])
    share = np.asarray(result.cutting_transverse_N, float) * np.asarray(result.tip_slope_rad, float)
    L = np.linspace(a, b, 401)
    t = np.interp(L, x[keep], share[keep])
    return float(2.0 * np.mean(L * t) / np.mean(L))


def upstream_rel_sd(upstream: Mapping[str, Any] | None, stage: str, velocities_m_s: Sequence[float],
                    cutting: bool | Sequence[bool] = True,
                    transverse_N: Sequence[float] | None = None) -> tuple[float | None, str]:
    """``(relative sd, source)`` of upstream stage ``stage`` at the calibration velocities (one per
    calibration condition); ``(None, why)`` when it is not known.  With a cutting part the source
    names the two parts' sds.  ``cutting`` (the friction stage): whether the refit fits the scale in
    Fx (``False``: the cutting law's error does not reach it) or, per condition, whether its
    cutting force comes from the law (:meth:`FrictionLevel.rel_sd`); ``transverse_N``: per condition,
    the transverse cutting force's share of its Fx (:func:`transverse_share_N`; default left out, and
    the source says so)."""
    u = (upstream or {}).get(stage)
    if u is None:
        return None, f"the {stage} stage's uncertainty is not known"
    if not hasattr(u, "cutting_sd"):
        sd = u.rel_sd(velocities_m_s)
        return (sd, u.source) if math.isfinite(sd) else (None, f"the {stage} stage's uncertainty is not finite")
    sd = u.rel_sd(velocities_m_s, cutting, transverse_N)
    if not math.isfinite(sd):
        return None, f"the {stage} stage's uncertainty is not finite"
    if cutting is False:
        return sd, (f"{u.source.split(_SEP)[0]}{_SEP}the cutting law's error left out: the scale is not fitted "
                    f"in Fx (no Fx stream scored)")
    cut = u.cutting_sd(velocities_m_s, None if cutting is True else cutting, transverse_N)
    if cut is not None:
        note = ("" if cutting is True or all(cutting) else
                "; conditions with a measured cutting force carry none of the law's error")
        note += ("; with the transverse cutting force's share of Fx" if transverse_N is not None else
                 "; without the transverse cutting force's share of Fx (reads it low)")
        return sd, f"{u.source} (sd {u.friction_sd(velocities_m_s):.3g} friction, {cut:.3g} cutting{note})"
    return sd, u.source
