"""Identification of LuGre needle-tissue friction from a sinusoidal friction test.

Protocol (paper IV.B, MODEL-NOTES 10): the needle, already inserted, is moved
back and forth sinusoidally with a frequency sweep (0.05 to 0.2 Hz over 250 s).
With the carrier force ``F`` (sensor x, pushing in), carrier position ``X`` and
inserted length ``L``, the friction force per unit inserted length is
``q = (F - m_c a - F_0) / L`` (``F_0`` the sensor offset, ``m_c a`` the carrier
inertia, as in the simulator's eq. 12a).

Method
------
1. Velocity and acceleration from the encoder by Savitzky-Golay filters (the
   encoder is quantised, plain differences are useless).
2. Velocity reversals are located; samples closer than ``exclude_m`` (travel)
   to the last reversal are pre-sliding and are left out of the steady map.
3. Steady part: ``F = F_0 + L (sign(v) g(v) + sigma2 v)``,
   ``g = F_C + (F_S - F_C) exp(-(v/v_S)^2)``, fitted (lmfit, Levenberg-Marquardt)
   to the steady samples with the offset ``F_0`` as a parameter (it is even in v,
   friction is odd, so both are identifiable) unless ``offset_N`` is given.
4. Pre-sliding: the full LuGre ODE, integrated exactly for the piecewise-linear
   smoothed position and started in steady sliding, is fitted for
   ``sigma0, sigma1`` over short windows around every reversal, with the steady
   part held fixed.
5. Joint fit (``dynamic=True``, default): all parameters together against the
   whole record, the bristle ODE integrated along it (compiled,
   :mod:`._lugre_record`), started from stages 3 and 4. The steady map alone is
   biased: near every reversal the bristle state lags the Stribeck curve (its
   relaxation length ``g / sigma0`` is ~0.1 mm and the Stribeck range is crossed
   within a few of them), and those samples are not steady; the steady map read the
   static level 5-10 % low on the virtual rig (issue 11g).
6. RMSE [N]: the whole record simulated with the identified model.

Standard errors: the joint fit's covariance with Newey-West (Bartlett) weights over
``hac_lag_s`` of residual autocorrelation, never below the white-noise errors (the
encoder's jitter and quantisation enter through the bristle ODE, the sensor drifts).
With ``dynamic=False`` the steady and pre-sliding stages are fitted separately,
their white-noise errors are reported, and correlations between the two groups are
not available (NaN).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import lmfit
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ParameterError
from ..params import LuGreParams
from ._fitresult import (
    FitResult,
    ParameterEstimate,
    _check_series,
    _savgol,
    _uniform_dt,
    correlation_from_covariance,
)
from ._lugre_record import lugre_record

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes

__all__ = ["FrictionFit", "fit_lugre", "simulate_lugre_N"]

_STEADY = (("coulomb_N_m", "N/m"), ("static_N_m", "N/m"), ("stribeck_velocity_m_s", "m/s"),
           ("viscous_Ns_m2", "N s/m^2"), ("offset_N", "N"))
_PRESLIDING = (("bristle_stiffness_N_m2", "N/m^2"), ("bristle_damping_Ns_m2", "N s/m^2"))


@dataclass(frozen=True, eq=False, kw_only=True)
class FrictionFit(FitResult):
    """Result of :func:`fit_lugre` (frozen).

    Besides the :class:`FitResult` fields it holds the friction-velocity map
    (bin centres, mean and std of the steady friction per unit length) used for
    :meth:`plot`, the RMSE of the two stages and the number of reversal windows.
    """

    map_velocity_m_s: NDArray = field(repr=False)
    map_friction_N_m: NDArray = field(repr=False)
    map_std_N_m: NDArray = field(repr=False)
    steady_rmse_N: float
    presliding_rmse_N: float
    n_reversal_windows: int

    def lugre_params(self) -> LuGreParams:
        """The identified friction as :class:`~needle_id.params.LuGreParams`."""
        return _to_lugre({p.name: p.value for p in self.parameters})

    def plot(self, ax: Axes | None = None) -> Axes:
        """Friction-velocity map (mean +- std per velocity bin) with the fitted steady law."""
        import matplotlib.pyplot as plt

        from ..model.forces import lugre_steady_N_m

        if ax is None:
            _, ax = plt.subplots(figsize=(6, 4))
        v = self.map_velocity_m_s
        ax.errorbar(1e3 * v, self.map_friction_N_m, yerr=self.map_std_N_m, fmt="o", ms=3,
                    capsize=2, label="measured (steady samples)")
        vv = np.linspace(v.min(), v.max(), 400)
        ax.plot(1e3 * vv, lugre_steady_N_m(vv, self.lugre_params()), "-", label="LuGre steady fit")
        ax.set_xlabel("velocity [mm/s]")
        ax.set_ylabel("friction per inserted length [N/m]")
        ax.set_title(f"friction-velocity map (RMSE {self.rmse:.3g} N)")
        ax.legend()
        ax.grid(alpha=0.3)
        return ax


def _to_lugre(v: dict) -> LuGreParams:
    fc = max(float(v["coulomb_N_m"]), 0.0)
    return LuGreParams(coulomb_N_m=fc, static_N_m=max(float(v["static_N_m"]), fc),
                       stribeck_velocity_m_s=float(v["stribeck_velocity_m_s"]),
                       viscous_Ns_m2=max(float(v["viscous_Ns_m2"]), 0.0),
                       bristle_stiffness_N_m2=float(v["bristle_stiffness_N_m2"]),
                       bristle_damping_Ns_m2=max(float(v["bristle_damping_Ns_m2"]), 0.0))


# ---- LuGre pieces --------------------------------------------------------------------

def _g(v: NDArray, fc: float, fs: float, vs: float) -> NDArray:
    return np.maximum(fc + (fs - fc) * np.exp(-(v / vs) ** 2), 1e-12)


def _simulate_windows(xs: NDArray, v: NDArray, dt: float, fc: float, fs: float, vs: float,
                      s2: float, s0: float, s1: float) -> NDArray:
    """LuGre friction per length for padded windows (rows), started in steady sliding."""
    vseg = np.diff(xs, axis=1) / dt
    gseg = _g(vseg, fc, fs, vs)
    zss = np.sign(vseg) * gseg / s0
    decay = np.exp(-s0 * np.abs(vseg) * dt / gseg)
    gs = _g(v, fc, fs, vs)
    z = np.empty_like(xs)
    z[:, 0] = np.sign(v[:, 0]) * gs[:, 0] / s0
    for k in range(vseg.shape[1]):
        z[:, k + 1] = zss[:, k] + (z[:, k] - zss[:, k]) * decay[:, k]
    zdot = v - s0 * np.abs(v) * z / gs
    return s0 * z + s1 * zdot + s2 * v


def simulate_lugre_N(time_s: ArrayLike, position_m: ArrayLike, inserted_length_m: ArrayLike,
                     params: LuGreParams) -> NDArray:
    """Friction force [N] of a LuGre law along a sampled (uniform) position record.

    The bristle state starts in steady sliding at the first sample's velocity; the
    position is taken as piecewise linear between samples and the bristle ODE is
    integrated exactly on each piece (as :func:`needle_id.model.forces.lugre_response`).
    """
    t, x, L = _check_series("simulate_lugre_N", 3, time_s=time_s, position_m=position_m,
                            inserted_length_m=inserted_length_m)
    dt = _uniform_dt("simulate_lugre_N", t)
    v = np.gradient(x, dt)
    p = params
    q = _simulate_windows(x[None, :], v[None, :], dt, p.coulomb_N_m, p.static_N_m,
                          p.stribeck_velocity_m_s, p.viscous_Ns_m2, p.bristle_stiffness_N_m2,
                          p.bristle_damping_Ns_m2)[0]
    return L * q


def _reversals(xs: NDArray, v: NDArray, thr: float) -> NDArray:
    """Indices of velocity reversals (position extrema between +-thr velocity excursions)."""
    state = np.where(v > thr, 1, np.where(v < -thr, -1, 0))
    idx = np.flatnonzero(state)
    if idx.size == 0:
        return np.array([], dtype=int)
    s = state[idx]
    change = np.flatnonzero(s[1:] != s[:-1])
    out = []
    for c in change:
        i0, i1 = idx[c], idx[c + 1]
        seg = s[c] * xs[i0:i1 + 1]
        out.append(i0 + int(np.argmax(seg)))
    return np.asarray(out, dtype=int)


# ---- the fit -------------------------------------------------------------------------

def fit_lugre(time_s: ArrayLike, position_m: ArrayLike, axial_force_N: ArrayLike,
              inserted_length_m: ArrayLike, *, carrier_mass_kg: float = 0.045,
              offset_N: float | None = None, velocity_window_s: float = 0.1,
              exclude_m: float = 1.0e-3, presliding_pre_m: float = 0.5e-3,
              presliding_post_m: float = 1.5e-3, min_inserted_m: float = 5e-3,
              n_bins: int = 40, max_points: int = 20000, dynamic: bool = True,
              hac_lag_s: float = 1.0) -> FrictionFit:
    """Identify LuGre friction per unit inserted length from a friction test.

    Parameters
    ----------
    time_s, position_m, axial_force_N, inserted_length_m : array_like
        Uniformly sampled series on one time base: carrier time [s], carrier
        (encoder) position [m], carrier axial force ``Fx`` [N] (positive pushing in)
        and inserted needle length [m].
    carrier_mass_kg : float
        Carrier mass whose inertia ``m a`` is removed from the force.
    offset_N : float, optional
        Known sensor offset; by default it is a parameter of the steady fit.
    velocity_window_s : float
        Savitzky-Golay window for velocity (twice it for acceleration).
    exclude_m : float
        Travel after a reversal treated as pre-sliding (excluded from the steady map).
    presliding_pre_m, presliding_post_m : float
        Travel before / after each reversal covered by the pre-sliding windows.
    min_inserted_m : float
        Samples with less inserted length are ignored.
    n_bins : int
        Velocity bins of the friction-velocity map (plot only).
    max_points : int
        The steady fit (stage 3, start values) uses at most this many (evenly strided) samples.
    dynamic : bool
        Refit all parameters together against the whole record with the bristle ODE
        (stage 5, default). ``False`` keeps the two separate stages' values, whose
        static level is biased low by the bristle lag near the reversals (issue 11g).
    hac_lag_s : float
        Correlation length [s] of the Newey-West standard errors of the joint fit (the
        residuals carry the encoder's jitter and quantisation through the bristle ODE and
        the sensor's drift; the white-noise errors of the static level were half its
        scatter on the rig). ``0`` keeps the white-noise errors.

    Returns
    -------
    FrictionFit

    Raises
    ------
    ParameterError
        Bad input (length mismatch, NaN, non-uniform sampling, no motion, no reversal).
    """
    what = "fit_lugre"
    t, x, F, L = _check_series(what, 200, time_s=time_s, position_m=position_m,
                               axial_force_N=axial_force_N, inserted_length_m=inserted_length_m)
    if carrier_mass_kg < 0:
        raise ParameterError(f"{what}: carrier_mass_kg = {carrier_mass_kg!r} must be >= 0")
    dt = _uniform_dt(what, t)
    xs = _savgol(x, dt, velocity_window_s, 0)
    v = _savgol(x, dt, velocity_window_s, 1)
    a = _savgol(x, dt, 2 * velocity_window_s, 2)
    y = F - carrier_mass_kg * a
    vmax = float(np.max(np.abs(v)))
    if vmax < 1e-5:
        raise ParameterError(f"{what}: the carrier does not move (max |v| = {vmax:.3g} m/s)")
    rev = _reversals(xs, v, max(0.05 * vmax, 2e-4))
    if rev.size < 2:
        raise ParameterError(f"{what}: found {rev.size} velocity reversal(s); a friction test "
                             "needs a back-and-forth motion with several reversals")
    last = np.zeros(t.size, dtype=int)
    last[rev] = rev
    last = np.maximum.accumulate(last)
    travel = np.abs(xs - xs[last])
    steady = (travel >= exclude_m) & (np.abs(v) >= 0.02 * vmax) & (L >= min_inserted_m)
    idx = np.flatnonzero(steady)
    if idx.size < 50:
        raise ParameterError(f"{what}: only {idx.size} steady-sliding samples (travel >= "
                             f"{1e3 * exclude_m:g} mm after a reversal); the stroke is too short")
    idx = idx[:: max(1, idx.size // max_points)]
    vi, Li, yi = v[idx], L[idx], y[idx]

    # start values by linear least squares on [1, L sign v, L v]
    A = np.column_stack([np.ones_like(vi), Li * np.sign(vi), Li * vi])
    c0, *_ = np.linalg.lstsq(A, yi, rcond=None)
    pars = lmfit.Parameters()
    pars.add("coulomb_N_m", value=max(c0[1], 1e-3), min=0.0)
    pars.add("dstatic_N_m", value=0.2 * max(c0[1], 1e-3), min=0.0)
    pars.add("static_N_m", expr="coulomb_N_m + dstatic_N_m")
    pars.add("stribeck_velocity_m_s", value=0.2 * vmax, min=1e-6, max=10 * vmax)
    # never start on the bound: a bounded lmfit parameter cannot leave it
    pars.add("viscous_Ns_m2", value=max(c0[2], 0.05 * max(c0[1], 1e-3) / vmax), min=0.0)
    pars.add("offset_N", value=c0[0] if offset_N is None else offset_N, vary=offset_N is None)

    def steady_res(p: lmfit.Parameters) -> NDArray:
        g = _g(vi, p["coulomb_N_m"].value, p["static_N_m"].value, p["stribeck_velocity_m_s"].value)
        return p["offset_N"].value + Li * (np.sign(vi) * g + p["viscous_Ns_m2"].value * vi) - yi

    r1 = lmfit.Minimizer(steady_res, pars).minimize(method="leastsq")
    P = r1.params
    fc, fs, vs = P["coulomb_N_m"].value, P["static_N_m"].value, P["stribeck_velocity_m_s"].value
    s2, off = P["viscous_Ns_m2"].value, P["offset_N"].value
    yo = y - off

    # pre-sliding windows around each reversal
    wins = []
    for r in rev:
        i0 = r
        while i0 > 0 and abs(xs[i0] - xs[r]) < presliding_pre_m:
            i0 -= 1
        i1 = r
        while i1 < t.size - 1 and abs(xs[i1] - xs[r]) < presliding_post_m:
            i1 += 1
        if abs(xs[i0] - xs[r]) >= presliding_pre_m and abs(xs[i1] - xs[r]) >= presliding_post_m \
                and L[i0:i1 + 1].min() >= min_inserted_m:
            wins.append((i0, i1))
    if not wins:
        raise ParameterError(f"{what}: no complete pre-sliding window around any reversal")
    n = max(i1 - i0 + 1 for i0, i1 in wins)
    W = len(wins)
    Xw, Vw, Lw, Yw = (np.zeros((W, n)) for _ in range(4))
    M = np.zeros((W, n), dtype=bool)
    for j, (i0, i1) in enumerate(wins):
        k = i1 - i0 + 1
        Xw[j, :k], Vw[j, :k], Lw[j, :k], Yw[j, :k] = xs[i0:i1 + 1], v[i0:i1 + 1], L[i0:i1 + 1], yo[i0:i1 + 1]
        Xw[j, k:], Lw[j, k:] = xs[i1], L[i1]
        M[j, :k] = True

    def pre_res(p: lmfit.Parameters) -> NDArray:
        q = _simulate_windows(Xw, Vw, dt, fc, fs, vs, s2, p["bristle_stiffness_N_m2"].value,
                              p["bristle_damping_Ns_m2"].value)
        return (Lw * q - Yw)[M]

    grid = np.geomspace(1e2, 1e8, 13) * max(fc, 1e-3)
    sse = []
    for s0 in grid:
        pg = lmfit.Parameters()
        pg.add("bristle_stiffness_N_m2", value=s0)
        pg.add("bristle_damping_Ns_m2", value=0.0)
        sse.append(float(np.sum(pre_res(pg) ** 2)))
    s0_start = float(grid[int(np.argmin(sse))])
    pars2 = lmfit.Parameters()
    pars2.add("bristle_stiffness_N_m2", value=s0_start, min=1e-6)
    pars2.add("bristle_damping_Ns_m2", value=1e-3 * s0_start, min=0.0)
    r2 = lmfit.Minimizer(pre_res, pars2).minimize(method="leastsq")
    use = L >= min_inserted_m

    if dynamic:
        # 5. all parameters together against the whole record, the bristle ODE integrated
        # along it: near every reversal the bristle state lags the Stribeck curve, which
        # the steady map of stage 3 takes for steady friction (its static level reads low)
        moved = np.abs(xs - xs[0]) >= exclude_m
        fit_mask = use & (np.maximum.accumulate(moved) if moved.any() else moved)
        s0_2 = r2.params["bristle_stiffness_N_m2"].value
        pars3 = lmfit.Parameters()
        # never start on a bound (stage 1 may end on one)
        floor = {"coulomb_N_m": 1e-3, "dstatic_N_m": 0.01 * max(fc, 1e-3),
                 "viscous_Ns_m2": 0.01 * max(fc, 1e-3) / vmax}
        for name in ("coulomb_N_m", "dstatic_N_m", "stribeck_velocity_m_s", "viscous_Ns_m2", "offset_N"):
            q0 = P[name]
            pars3.add(name, value=max(q0.value, floor[name]) if name in floor else q0.value,
                      min=q0.min, max=q0.max, vary=q0.vary)
        pars3.add("static_N_m", expr="coulomb_N_m + dstatic_N_m")
        pars3.add("bristle_stiffness_N_m2", value=s0_2, min=1e-6)
        pars3.add("bristle_damping_Ns_m2", value=max(r2.params["bristle_damping_Ns_m2"].value, 1e-3 * s0_2),
                  min=0.0)
        Lm, ym = L[fit_mask], y[fit_mask]

        def dyn_res(p: lmfit.Parameters) -> NDArray:
            q = lugre_record(xs, v, dt, p["coulomb_N_m"].value, p["static_N_m"].value,
                             p["stribeck_velocity_m_s"].value, p["viscous_Ns_m2"].value,
                             p["bristle_stiffness_N_m2"].value, p["bristle_damping_Ns_m2"].value)
            return p["offset_N"].value + Lm * q[fit_mask] - ym

        r3 = lmfit.Minimizer(dyn_res, pars3).minimize(method="leastsq")
        runs = np.flatnonzero(np.diff(np.flatnonzero(fit_mask)) > 1) + 1   # where a contiguous run starts
        hac_note = _hac_covariance(r3, dyn_res, int(round(hac_lag_s / dt)), runs)
        params = _estimates(r3, _STEADY + _PRESLIDING, offset_N is None)
        results = (r3,)
    else:
        params = _estimates(r1, _STEADY, offset_N is None) + _estimates(r2, _PRESLIDING, True)
        results = (r1, r2)
    names = [p.name for p in params if p.vary]
    corr = np.full((len(names), len(names)), np.nan)
    for res in results:
        c = correlation_from_covariance(res.covar, len(res.var_names))
        vn = ["static_N_m" if s == "dstatic_N_m" else s for s in res.var_names]
        ix = [names.index(s) for s in vn]
        corr[np.ix_(ix, ix)] = c
    lp = _to_lugre({p.name: p.value for p in params})
    off = next(p.value for p in params if p.name == "offset_N")
    yo = y - off
    q_all = lugre_record(xs, v, dt, lp.coulomb_N_m, lp.static_N_m, lp.stribeck_velocity_m_s,
                         lp.viscous_Ns_m2, lp.bristle_stiffness_N_m2, lp.bristle_damping_Ns_m2)
    rmse = float(np.sqrt(np.mean((L * q_all - yo)[use] ** 2)))
    # friction-velocity map of the steady samples
    qs = yo[steady] / L[steady]
    vst = v[steady]
    edges = np.linspace(vst.min(), vst.max(), n_bins + 1)
    b = np.clip(np.digitize(vst, edges) - 1, 0, n_bins - 1)
    cnt = np.bincount(b, minlength=n_bins)
    ok = cnt >= 5
    mean = np.bincount(b, qs, n_bins)[ok] / cnt[ok]
    var = np.bincount(b, qs**2, n_bins)[ok] / cnt[ok] - mean**2
    vc = np.bincount(b, vst, n_bins)[ok] / cnt[ok]
    notes = [(f"{W} pre-sliding windows around {rev.size} reversals; steady map from "
             f"{int(steady.sum())} samples (travel >= {1e3 * exclude_m:g} mm after a reversal)"),
             (f"stage RMSE: steady {np.sqrt(np.mean(r1.residual ** 2)):.3g} N, "
             f"pre-sliding {np.sqrt(np.mean(r2.residual ** 2)):.3g} N")]
    if dynamic:
        notes.append(f"values from the joint fit of the whole record with the bristle ODE "
                     f"({int(fit_mask.sum())} samples, RMSE {np.sqrt(np.mean(r3.residual ** 2)):.3g} N); "
                     f"the steady and pre-sliding stages give its start values")
        if hac_note:
            notes.append(hac_note)
    notes += [f"{p.name} is poorly identified ({p.note})" for p in params if not p.identifiable]
    return FrictionFit(model="LuGre (per unit inserted length)", parameters=tuple(params),
                       correlation_names=tuple(names), correlation=corr, rmse=rmse,
                       rmse_unit="N", n_points=int(use.sum()),
                       success=bool(r1.success and r2.success and (r3.success if dynamic else True)),
                       message=f"steady: {r1.message}; pre-sliding: {r2.message}"
                               + (f"; joint: {r3.message}" if dynamic else ""),
                       notes=tuple(notes), map_velocity_m_s=vc, map_friction_N_m=mean,
                       map_std_N_m=np.sqrt(np.clip(var, 0, None)),
                       steady_rmse_N=float(np.sqrt(np.mean(r1.residual ** 2))),
                       presliding_rmse_N=float(np.sqrt(np.mean(r2.residual ** 2))),
                       n_reversal_windows=W)


def _hac_covariance(res: lmfit.minimizer.MinimizerResult, fun, lag: int,
                    breaks: np.ndarray | None = None) -> str:
    """Replace ``res``'s covariance and standard errors by a Newey-West (Bartlett) sandwich.

    The force residuals of a friction record are not white: the encoder's quantisation
    and servo jitter enter the bristle ODE through the position, and the sensor drifts.
    ``Cov = A^-1 Omega A^-1`` with ``A = J'J``, ``Omega = sum_|l|<=lag w_l sum_t s_t s_{t+l}'``,
    ``s_t = J_t r_t``, ``w_l = 1 - |l| / (lag + 1)``; per parameter the larger of it and the
    white-noise variance is kept (a correlation never makes a parameter better known).
    ``breaks``: indices of the residual vector where a new contiguous run of samples starts
    (lags never pair samples across a gap). Returns a note (the largest inflation of a
    standard error).
    """
    if res.covar is None or lag < 1:
        return ""
    names = list(res.var_names)
    pv = res.params
    r0 = fun(pv)
    J = np.empty((r0.size, len(names)))
    white_sd = np.sqrt(np.clip(np.diag(np.asarray(res.covar, dtype=float)), 0, None))
    for j, n in enumerate(names):
        q = pv.copy()
        # relative step, floored at a fraction of the parameter's own error (a value near 0: the offset)
        h = max(1e-6 * abs(q[n].value), 1e-3 * float(white_sd[j]), 1e-12)
        q[n].set(value=q[n].value + h)
        q.update_constraints()
        J[:, j] = (fun(q) - r0) / h
    S_all = J * r0[:, None]
    p = S_all.shape[1]
    w_all = 1.0 - np.arange(lag + 1) / (lag + 1.0)
    omega = np.zeros((p, p))
    for S in np.split(S_all, np.asarray(breaks if breaks is not None else [], dtype=int)):
        n_s = S.shape[0]
        if n_s == 0:
            continue
        lg = min(lag, n_s - 1)
        w = w_all[:lg + 1]
        m = 1 << int(np.ceil(np.log2(2 * n_s)))
        Fs = np.fft.rfft(S, m, axis=0)
        for a in range(p):
            for b in range(a, p):
                c = np.fft.irfft(Fs[:, a] * np.conj(Fs[:, b]), m)   # c[l] = sum_t S_{t+l,a} S_{t,b}
                o = w[0] * c[0] + (np.sum(w[1:] * (c[1:lg + 1] + c[m - lg:][::-1])) if lg else 0.0)
                omega[a, b] += o
                if b != a:
                    omega[b, a] += o
    Ainv = np.linalg.pinv(J.T @ J)
    hac = Ainv @ omega @ Ainv
    white = np.asarray(res.covar, dtype=float)
    sd_w, sd_h = np.sqrt(np.clip(np.diag(white), 0, None)), np.sqrt(np.clip(np.diag(hac), 0, None))
    scale = np.where(sd_w > 0, np.maximum(sd_h / np.where(sd_w > 0, sd_w, 1.0), 1.0), 1.0)
    cov = white * np.outer(scale, scale)
    # the sandwich's correlations, the white-noise fit's where it has none
    corr_h = hac / np.outer(np.where(sd_h > 0, sd_h, 1.0), np.where(sd_h > 0, sd_h, 1.0))
    ok = np.outer(sd_h > 0, sd_h > 0)
    sd = np.sqrt(np.diag(cov))
    cov = np.where(ok, corr_h * np.outer(sd, sd), cov)
    res.covar = cov
    for j, n in enumerate(names):
        pv[n].stderr = float(sd[j])
    for n, par in pv.items():
        if par.expr and n == "static_N_m" and {"coulomb_N_m", "dstatic_N_m"} <= set(names):
            ia, ib = names.index("coulomb_N_m"), names.index("dstatic_N_m")
            par.stderr = float(np.sqrt(max(cov[ia, ia] + cov[ib, ib] + 2 * cov[ia, ib], 0.0)))
    k = int(np.argmax(scale))
    return (f"standard errors from the residuals' autocorrelation over {lag} samples (Newey-West); "
            f"largest inflation x{scale[k]:.2f} ({names[k]})")


def _estimates(res: lmfit.minimizer.MinimizerResult, spec: tuple[tuple[str, str], ...],
               vary_offset: bool) -> list[ParameterEstimate]:
    out = []
    for name, unit in spec:
        p = res.params[name]
        vary = p.vary or bool(p.expr)
        if name == "offset_N":
            vary = vary_offset
        se = float(p.stderr) if p.stderr is not None and np.isfinite(p.stderr) else None
        ok = se is not None and (p.value == 0 or se <= abs(p.value))
        note = "" if ok or not vary else ("no standard error" if se is None
                                          else f"relative stderr {100 * se / abs(p.value):.0f} %")
        out.append(ParameterEstimate(name=name, value=float(p.value), stderr=se, unit=unit,
                                     identifiable=ok or not vary, vary=vary,
                                     note=note if vary else "fixed (given)"))
    return out
