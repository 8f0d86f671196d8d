"""Identification of the fracture-mechanics cutting force (paper eqs. 20-22, Fig. 4).

A cutting test inserts a shortened, rigid needle at constant velocity. The base
force sensor measures the **axial** component of the cutting force plus friction
(docs/model.md point 2), so the measured cutting force is
``F_ax(V) = sin(alpha) w_c K_I0^2 / (E' (1 - (V/V_l)^m)^2)``, ``E' = E/(1-nu^2)``,
whereas :func:`needle_id.model.forces.cutting_force_N` gives the magnitude
``F_c = F_ax / sin(alpha)``.

Steady window of a trial: velocity within 5 % of its plateau (median velocity
of the moving part), tip deeper than the bevel length ``l_b`` plus a margin,
and the last ``end_margin_m`` of travel left out. The sensor offset is the median
force before motion. Friction is taken as proportional to the inserted length:
by default (``friction_removal="intercept"`` here, in
:func:`~needle_id.identify.runners.run_cutting` and in ``[cutting]`` of the pipeline
file) the cutting force of a trial is
the intercept at ``L = 0`` of a straight line fitted to its window, so it does
not depend on the (single) friction trial; ``"lugre"`` subtracts ``L q_ss(V)``
with ``q_ss`` the steady LuGre law of the friction fit instead. On seven
virtual-rig datasets the intercept's per-trial error against the trial's own
truth was 0.55-0.97 % (sd) against 0.73-1.45 % with the subtraction
(docs/identification.md, issue 9).

``V_l`` is constrained above the fastest tested velocity by ``V_l = v_max (1 + e^u)``.
The fit is least squares on the *relative* residuals of the per-velocity means
(each trial's own K_I0 scatters its force by a fraction). 95 % intervals are
F-test profile-likelihood intervals (:mod:`~needle_id.identify.cutting_profile`)
with the noise of a mean taken from the larger of the residual and the
trial-to-trial scatter; the covariance (what the final fit propagates) is the
local one with that noise, widened per coordinate to span the profile interval.
A parameter is reported **not identifiable** (no number) when its profile is
open within the plausible range (the interval is then one-sided and the note
names the bound), its relative standard error exceeds 50 %, or the data have
fewer than four distinct velocities (then only the velocity-independent
apparent K_I0 is given, and V_l and m are not identifiable).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import lmfit
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ParameterError
from ..model.forces import lugre_steady_N_m
from ..params import LuGreParams
from .cutting_profile import PLAUSIBLE, ProfileInterval, noise_scale, profile_interval, threshold_sse
from ._fitresult import (
    FitResult,
    ParameterEstimate,
    _check_series,
    _constant_velocity_motion,
    _longest_run,
    _pre_motion_offset,
    correlation_from_covariance,
)
from .chain import u_from_vl, vl_from_u
from .fittable import FRICTION_REMOVALS

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd
    from matplotlib.axes import Axes

__all__ = [
    "CuttingData",
    "CuttingFit",
    "CuttingTrial",
    "axial_cutting_force_N",
    "cutting_force_from_trials",
    "fit_cutting",
]

#: Bevel length of the 18G brachytherapy needle, w_c / tan(20 deg) [m].
DEFAULT_BEVEL_LENGTH_M = 1.26e-3 / math.tan(math.radians(20.0))


@dataclass(frozen=True, eq=False)
class CuttingTrial:
    """One constant-velocity cutting trial (SI units, one time base).

    ``position_m`` is the tip depth below the tissue surface (0 at contact);
    ``axial_force_N`` the sensor ``Fx``; ``velocity_m_s`` the set velocity.
    """

    time_s: NDArray
    position_m: NDArray
    axial_force_N: NDArray
    velocity_m_s: float
    label: str = ""
    needle_length_m: float = math.inf


@dataclass(frozen=True, eq=False)
class CuttingData:
    """Cutting force per velocity (mean, std over trials) and the per-trial values."""

    velocity_m_s: NDArray
    mean_N: NDArray
    std_N: NDArray
    n_trials: NDArray
    trials: tuple[dict, ...]
    friction_method: str

    def to_pandas(self) -> pd.DataFrame:
        """Per-velocity table."""
        import pandas as pd

        return pd.DataFrame({"velocity_m_s": self.velocity_m_s, "mean_N": self.mean_N,
                                 "std_N": self.std_N, "n_trials": self.n_trials})


@dataclass(frozen=True, eq=False, kw_only=True)
class CuttingFit(FitResult):
    """Result of :func:`fit_cutting` (frozen); forces are the measured axial component."""

    data: CuttingData = field(repr=False)
    best_fit: dict = field(repr=False)
    geometry: dict
    #: Covariance of the internal coordinates (K_I0, u, m), V_l = vmax (1 + exp u); None if unknown.
    covariance_internal: NDArray | None = field(default=None, repr=False)
    vmax_m_s: float | None = None

    def predict_axial_N(self, velocity_m_s: ArrayLike) -> NDArray:
        """Axial cutting force of the best fit (also used where parameters are not identifiable)."""
        b = self.best_fit
        return axial_cutting_force_N(velocity_m_s, b["K_I0_Pa_sqrt_m"], b["limiting_crack_speed_m_s"],
                                     b["crack_exponent_m"], **self.geometry)

    def plot(self, ax: Axes | None = None) -> Axes:
        """Mean +- std of the axial cutting force against velocity with the model (cf. Fig. 4)."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(6, 4))
        d = self.data
        ax.errorbar(1e3 * d.velocity_m_s, d.mean_N, yerr=d.std_N, fmt="o", capsize=3,
                    label="experiment (mean +- std over trials)")
        vv = np.linspace(0.0, d.velocity_m_s.max() * 1.05, 300)
        ax.plot(1e3 * vv, self.predict_axial_N(vv), "-", label="fracture model (20)-(22)")
        ax.set_xlabel("insertion velocity [mm/s]")
        ax.set_ylabel("axial cutting force [N]")
        ax.set_title(f"cutting force (RMSE {self.rmse:.3g} N)")
        ax.grid(alpha=0.3)
        ax.legend()
        return ax


def axial_cutting_force_N(velocity_m_s: ArrayLike, K_I0: float, V_l: float, m: float, *,
                          youngs_modulus_Pa: float, poisson_ratio: float, cutting_width_m: float,
                          bevel_angle_deg: float) -> NDArray:
    """Axial component ``sin(alpha) F_c(V)`` of the cutting force of (20)-(22) [N]."""
    v = np.abs(np.asarray(velocity_m_s, dtype=float))
    e_prime = youngs_modulus_Pa / (1.0 - poisson_ratio**2)
    kid = K_I0 / (1.0 - (v / V_l) ** m)
    return math.sin(math.radians(bevel_angle_deg)) * cutting_width_m * kid**2 / e_prime


# ---- trials -> cutting force per velocity ---------------------------------------------

def _trial_force(tr: CuttingTrial, friction: LuGreParams | None, bevel_length_m: float,
                 end_margin_m: float, min_window_s: float, tolerance: float, subtract: bool) -> dict:
    name = f"cutting trial {tr.label or '?'}"
    t, x, F = _check_series(name, 20, time_s=tr.time_s, position_m=tr.position_m,
                            axial_force_N=tr.axial_force_N)
    dt, v, moving, plateau = _constant_velocity_motion(name, t, x, tr.velocity_m_s)
    ok = (np.abs(v - plateau) <= tolerance * plateau) & (x >= bevel_length_m + 0.5e-3) \
        & (x <= x.max() - end_margin_m)
    run = _longest_run(ok)
    if run is None:
        raise ParameterError(f"{name}: no steady window (velocity within {100 * tolerance:g} % of "
                             f"the plateau beyond the bevel length {1e3 * bevel_length_m:.3g} mm)")
    i0, i1 = run
    if (i1 - i0) * dt < min_window_s:
        raise ParameterError(f"{name}: the steady window lasts {(i1 - i0) * dt:.3g} s, shorter than "
                             f"{min_window_s:g} s: the trial is too short (depth "
                             f"{1e3 * x.max():.3g} mm at {1e3 * plateau:.3g} mm/s)")
    offset, from_pre = _pre_motion_offset(F, v, x, plateau, moving)
    w = slice(i0, i1)
    L = np.clip(np.minimum(x[w], tr.needle_length_m), 0.0, None)
    fw = F[w] - offset
    # friction slope of this trial: force against inserted length (its own friction level)
    A = np.column_stack([np.ones_like(L), L])
    coef, *_ = np.linalg.lstsq(A, fw, rcond=None)
    r_ls = fw - A @ coef
    dof = max(L.size - 2, 1)
    sxx = float(np.sum((L - L.mean()) ** 2))
    slope_se = float(np.sqrt(np.sum(r_ls**2) / dof / sxx)) if sxx > 0 else math.inf
    q_model = lugre_steady_N_m(v[w], friction) if friction is not None else None
    q_ref = float(np.mean(q_model)) if q_model is not None else math.nan
    if subtract and q_model is not None:
        fc = fw - L * q_model
        force, spread = float(np.mean(fc)), float(np.std(fc))
    else:
        force, spread = float(coef[0]), float(np.std(r_ls))
    return {"label": tr.label, "velocity_setting_m_s": float(tr.velocity_m_s),
            "friction_slope_N_m": float(coef[1]), "friction_slope_se_N_m": slope_se,
            "friction_model_N_m": q_ref,
                "plateau_velocity_m_s": plateau, "cutting_force_N": force, "window_std_N": spread,
                "window_start_s": float(t[i0]), "window_end_s": float(t[i1 - 1]), "n_samples": int(i1 - i0),
                "offset_N": offset, "offset_from_pre_contact": from_pre}


def cutting_force_from_trials(trials: Sequence[CuttingTrial], friction: LuGreParams | None, *,
                              bevel_length_m: float = DEFAULT_BEVEL_LENGTH_M,
                              end_margin_m: float = 1e-3, min_window_s: float = 0.2,
                              velocity_tolerance: float = 0.05,
                              friction_removal: str = "intercept") -> CuttingData:
    """Axial cutting force per tested velocity from constant-velocity trials.

    Parameters
    ----------
    trials : sequence of CuttingTrial
        The trials; trials with the same velocity setting (to 1 um/s) are grouped.
    friction : LuGreParams or None
        Friction per unit length from :func:`~needle_id.identify.fit_lugre`; ``None``
        removes friction by the intercept method whatever ``friction_removal`` says.
    friction_removal : {"intercept", "lugre"}
        ``"intercept"`` (default, as the cutting stage's): each trial's cutting force is
        the intercept at ``L = 0`` of its own force-length line, independent of the
        friction test (``friction``, if given, is then only the reference for each
        trial's ``friction_model_N_m``); it measured closer to each trial's own truth
        than the subtraction (module docstring).  ``"lugre"``: subtract ``L q_ss(V)``
        of ``friction``.
    bevel_length_m : float
        Bevel length ``l_b``; the window starts 0.5 mm deeper.
    end_margin_m : float
        Travel left out at the end of a trial.
    min_window_s : float
        Shortest acceptable steady window.
    velocity_tolerance : float
        Relative velocity band around the plateau (0.05 = 5 %).

    Returns
    -------
    CuttingData

    Raises
    ------
    ParameterError
        No trials, bad series, or a trial without a long enough steady window.
    """
    if len(trials) == 0:
        raise ParameterError("cutting_force_from_trials: no trials given")
    if friction_removal not in FRICTION_REMOVALS:
        raise ParameterError(f"cutting_force_from_trials: friction_removal {friction_removal!r} is not "
                             f"one of {', '.join(map(repr, FRICTION_REMOVALS))}")
    subtract = friction_removal == "lugre" and friction is not None
    rows = [_trial_force(tr, friction, bevel_length_m, end_margin_m, min_window_s,
                         velocity_tolerance, subtract) for tr in trials]
    keys = np.round(np.array([r["velocity_setting_m_s"] for r in rows]) * 1e6).astype(np.int64)
    vel, mean, std, n = [], [], [], []
    for k in np.unique(keys):
        f = np.array([r["cutting_force_N"] for r, kk in zip(rows, keys) if kk == k])
        vp = np.array([r["plateau_velocity_m_s"] for r, kk in zip(rows, keys) if kk == k])
        vel.append(float(vp.mean()))
        mean.append(float(f.mean()))
        std.append(float(f.std(ddof=1)) if f.size > 1 else math.nan)
        n.append(int(f.size))
    return CuttingData(velocity_m_s=np.array(vel), mean_N=np.array(mean), std_N=np.array(std),
                       n_trials=np.array(n), trials=tuple(rows),
                       friction_method="steady LuGre x inserted length" if subtract
                       else "intercept at zero inserted length")


# ---- the fit ---------------------------------------------------------------------------

_UNITS = {"K_I0_Pa_sqrt_m": "Pa sqrt(m)", "limiting_crack_speed_m_s": "m/s", "crack_exponent_m": "-"}


def fit_cutting(data: CuttingData, youngs_modulus_Pa: float, poisson_ratio: float,
                cutting_width_m: float, bevel_angle_deg: float, *,
                youngs_modulus_rel_sd: float = 0.0) -> CuttingFit:
    """Fit K_I0, V_l and m of (20)-(22) to the mean axial cutting force per velocity.

    Least squares on the relative residuals of the per-velocity means (the
    reported RMSE is the absolute one, the paper's); standard errors from the
    covariance scaled to the larger of the residual and the trial scatter and
    widened to the profile intervals; 95 % intervals by F-test profile
    likelihood (open ones one-sided, the parameter flagged; module docstring).
    ``youngs_modulus_rel_sd``: relative sd of E (e.g. from the relaxation fits).
    The force depends on K_I0^2 / E only, so E's uncertainty adds
    ``K_I0 sd_E / 2`` to K_I0's standard error and widens its interval
    (in log space, in quadrature); ``covariance_internal`` (what the final fit
    propagates) stays that of the force, which E does not change.

    Returns
    -------
    CuttingFit
        Parameters not identifiable from the tested velocity range have ``value=None``.
    """
    geom = {"youngs_modulus_Pa": float(youngs_modulus_Pa), "poisson_ratio": float(poisson_ratio),
                "cutting_width_m": float(cutting_width_m), "bevel_angle_deg": float(bevel_angle_deg)}
    if youngs_modulus_Pa <= 0 or not 0 <= poisson_ratio < 0.5 or cutting_width_m <= 0 \
            or not 0 < bevel_angle_deg < 90:
        raise ParameterError(f"fit_cutting: invalid geometry/material {geom}")
    V, Fm = np.asarray(data.velocity_m_s, float), np.asarray(data.mean_N, float)
    if np.any(Fm <= 0):
        raise ParameterError("fit_cutting: non-positive mean cutting force at "
                             f"{1e3 * V[Fm <= 0]} mm/s; check the friction removal")
    scale = axial_cutting_force_N(0.0, 1.0, 1.0, 1.0, **geom)  # F = scale * K_ID^2
    vmax = float(V.max())
    notes = [(f"{V.size} velocities {1e3 * V.min():.3g}..{1e3 * vmax:.3g} mm/s, "
             f"{int(np.sum(data.n_trials))} trials; friction removed by {data.friction_method}"),
             "forces are the axial component sin(alpha) F_c measured at the base"]
    if V.size < 4:
        k0 = float(np.sqrt(np.mean(Fm) / scale))
        rmse = float(np.sqrt(np.mean((Fm - scale * k0**2) ** 2)))
        why = f"only {V.size} distinct velocit{'y' if V.size == 1 else 'ies'} tested"
        params = (ParameterEstimate("K_I0_Pa_sqrt_m", k0, None, _UNITS["K_I0_Pa_sqrt_m"],
                                    identifiable=False,
                                    note=f"apparent velocity-independent value (upper bound of K_I0); {why}"),
                  ParameterEstimate("limiting_crack_speed_m_s", None, None, "m/s", identifiable=False,
                                    note=f"not identifiable: {why}"),
                  ParameterEstimate("crack_exponent_m", None, None, "-", identifiable=False,
                                    note=f"not identifiable: {why}"))
        return CuttingFit(model="fracture cutting force (20)-(22), axial component",
                          parameters=params, correlation_names=(), correlation=np.zeros((0, 0)),
                          rmse=rmse, rmse_unit="N", n_points=int(V.size), success=True,
                          message="velocity-independent fallback",
                          notes=tuple(notes + [f"V_l and m are not identifiable: {why}"]),
                          data=data, best_fit={"K_I0_Pa_sqrt_m": k0, "limiting_crack_speed_m_s": math.inf,
                                                   "crack_exponent_m": 1.0}, geometry=geom)

    def kid2(vl: float, m: float) -> NDArray:
        return 1.0 / (1.0 - (V / vl) ** m) ** 2

    # relative residuals: each trial's own K_I0 scatters its force by a constant fraction
    # (F ~ K_I0^2), so the noise of a mean is relative, not absolute (issue 9)
    w = 1.0 / Fm
    # start: grid over (V_l, m) with K_I0 in closed form
    best = (math.inf, 0.0, 0.0, 0.0)
    for vl in vmax * (1.0 + np.geomspace(1e-2, 1e2, 41)):
        for m in np.linspace(0.3, 4.0, 38):
            h = scale * kid2(vl, m) * w
            k2 = float(np.sum(h) / (h @ h))
            sse = float(np.sum((k2 * h - 1.0) ** 2))
            if sse < best[0]:
                best = (sse, math.sqrt(k2), vl, m)
    pars = lmfit.Parameters()
    pars.add("K_I0_Pa_sqrt_m", value=best[1], min=0.0)
    pars.add("u", value=u_from_vl(best[2], vmax), min=-30.0, max=30.0)
    pars.add("crack_exponent_m", value=best[3], min=0.05, max=20.0)

    def res(p: lmfit.Parameters) -> NDArray:
        vl = vl_from_u(p["u"].value, vmax)
        return (scale * p["K_I0_Pa_sqrt_m"].value**2 * kid2(vl, p["crack_exponent_m"].value) - Fm) * w

    mini = lmfit.Minimizer(res, pars)
    r = mini.minimize(method="leastsq")
    k0, u, m = (r.params[n].value for n in ("K_I0_Pa_sqrt_m", "u", "crack_exponent_m"))
    vl = vl_from_u(u, vmax)
    rmse = float(np.sqrt(np.mean((r.residual / w) ** 2)))
    # covariance in physical parameters: J = d(K, V_l, m)/d(K, u, m)
    order = [r.var_names.index(n) for n in ("K_I0_Pa_sqrt_m", "u", "crack_exponent_m")]
    x_hat = np.array([k0, u, m])
    sse = float(np.sum(r.residual**2))
    # the residual scale has only n - 3 degrees of freedom: never let it claim less noise
    # than the trial-to-trial scatter of the per-velocity means shows
    s2, dof, noise_src = noise_scale(sse, int(V.size), np.asarray(data.std_N, float) * w, data.n_trials)
    thr = threshold_sse(s2, dof)
    tq = math.sqrt(thr / s2) if s2 > 0 else 1.96
    cov = cov_int = None
    if r.covar is not None and r.redchi > 0:
        cov_int = np.asarray(r.covar[np.ix_(order, order)], float) * (s2 / float(r.redchi))

    def res_x(x: NDArray) -> NDArray:
        return (scale * x[0] ** 2 * kid2(vl_from_u(x[1], vmax), float(x[2])) - Fm) * w

    u_top = u_from_vl(PLAUSIBLE["limiting_crack_speed_m_s"][1], vmax) \
        if PLAUSIBLE["limiting_crack_speed_m_s"][1] > 2 * vmax else 30.0
    limits = [(0.0, 100.0 * k0), (-30.0, min(u_top, 30.0)), PLAUSIBLE["crack_exponent_m"]]
    bounds = (np.array([0.0, -30.0, 0.05]), np.array([np.inf, 30.0, 20.0]))
    prof: list[ProfileInterval | None] = [None, None, None]
    if s2 > 0:
        for j in range(3):
            se_j = math.sqrt(cov_int[j, j]) if cov_int is not None and cov_int[j, j] > 0 else math.nan
            try:
                prof[j] = profile_interval(res_x, x_hat, j, se_j, bounds, limits[j], thr)
            except (ValueError, RuntimeError) as exc:
                notes.append(f"profile likelihood of coordinate {j} failed: {type(exc).__name__}: {exc}")
    notes.append(f"95 % intervals: F-test profile likelihood (t = {tq:.3g}) with the noise of a mean "
                 f"from the {noise_src} ({dof:.0f} degrees of freedom)")
    if cov_int is not None:
        # a curved ridge: widen the linear covariance (correlations kept) so that it spans the
        # closed profile intervals; this is the covariance the final fit propagates
        widen = np.ones(3)
        for j, pj in enumerate(prof):
            if pj is None or cov_int[j, j] <= 0:
                continue
            half = [abs(e - x_hat[j]) for e, o in ((pj.low, pj.open_low), (pj.high, pj.open_high)) if not o]
            if half:
                widen[j] = max(1.0, max(half) / (tq * math.sqrt(cov_int[j, j])))
        cov_int = cov_int * np.outer(widen, widen)
        J = np.diag([1.0, vmax * math.exp(u), 1.0])
        cov = J @ cov_int @ J.T
    else:
        notes.append("covariance not available (singular Jacobian): stderr unknown")

    to_phys = (lambda z: z, lambda z: vl_from_u(z, vmax), lambda z: z)
    limit_txt = (None, f"V_l = {PLAUSIBLE['limiting_crack_speed_m_s'][1]:g} m/s",
                 f"m = {PLAUSIBLE['crack_exponent_m'][0]:g}..{PLAUSIBLE['crack_exponent_m'][1]:g}")
    params = []
    for j, (name, val) in enumerate((("K_I0_Pa_sqrt_m", k0), ("limiting_crack_speed_m_s", vl),
                                     ("crack_exponent_m", m))):
        se = float(math.sqrt(cov[j, j])) if cov is not None and cov[j, j] >= 0 else None
        lo = hi = None
        reasons = []
        pj = prof[j]
        if pj is not None:
            lo, hi = to_phys[j](pj.low), to_phys[j](pj.high)
            if pj.open_low:
                lo = -math.inf      # one-sided: the note names the bound (K_I0, m > 0; V_l > vmax)
            if pj.open_high:
                hi = math.inf
            if pj.open_low or pj.open_high:
                side = ("above" if pj.open_high else "") + (" and " if pj.open_low and pj.open_high else "") \
                    + ("below" if pj.open_low else "")
                short = ("K_I0", "V_l", "m")[j]
                bound = (f"{short} > {lo:.3g}" if pj.open_high and not pj.open_low else
                         f"{short} < {hi:.3g}" if pj.open_low and not pj.open_high else "no bound")
                reasons.append(f"95 % profile-likelihood interval open {side} within the plausible range"
                               f"{' (' + limit_txt[j] + ')' if limit_txt[j] else ''}: one-sided, {bound}")
        else:
            reasons.append("no profile-likelihood interval")
        if se is None or not math.isfinite(se):
            reasons.append("no standard error")
        elif 2 * se > abs(val):
            reasons.append(f"relative stderr {100 * se / abs(val):.0f} % > 50 %")
        ok = not reasons
        params.append(ParameterEstimate(
            name, float(val) if ok else None, se if ok else None, _UNITS[name],
            ci95=(lo, hi), identifiable=ok,
            note="" if ok else "not identifiable from the tested velocity range: " + "; ".join(reasons)))
    if youngs_modulus_rel_sd > 0:
        k = params[0]
        if k.identifiable and k.value:
            h = 0.5 * float(youngs_modulus_rel_sd)
            se = math.hypot(k.stderr or 0.0, h * k.value)
            lo, hi = k.ci95 if k.ci95 and None not in k.ci95 else (k.value - tq * (k.stderr or 0.0),
                                                                   k.value + tq * (k.stderr or 0.0))
            wl = math.hypot(math.log(k.value / lo) if lo and lo > 0 else 0.0, tq * h)
            wh = math.hypot(math.log(hi / k.value) if hi and hi > 0 else 0.0, tq * h)
            params[0] = ParameterEstimate(k.name, k.value, se, k.unit, ci95=(k.value * math.exp(-wl),
                                                                              k.value * math.exp(wh)),
                                          identifiable=True, note=k.note)
        notes.append(f"K_I0 includes E's relative sd {100 * youngs_modulus_rel_sd:.2g} % (K_I0 ~ sqrt(E))")
    bad = [p.name for p in params if not p.identifiable]
    if bad:
        notes.append(f"not identifiable from {1e3 * V.min():.3g}..{1e3 * vmax:.3g} mm/s: {', '.join(bad)}")
    return CuttingFit(model="fracture cutting force (20)-(22), axial component",
                      parameters=tuple(params),
                      correlation_names=("K_I0_Pa_sqrt_m", "limiting_crack_speed_m_s", "crack_exponent_m"),
                      correlation=correlation_from_covariance(cov, 3), rmse=rmse, rmse_unit="N",
                      n_points=int(V.size), success=bool(r.success), message=str(r.message),
                      notes=tuple(notes), data=data,
                      best_fit={"K_I0_Pa_sqrt_m": k0, "limiting_crack_speed_m_s": vl, "crack_exponent_m": m},
                      geometry=geom, covariance_internal=cov_int, vmax_m_s=vmax)
