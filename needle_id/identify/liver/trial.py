"""Per-trial analysis: friction (retraction), cutting force and punctures (insertion), relaxation (hold)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from ...errors import DatasetError
from .._fitresult import _longest_run
from .punctures import _odd, detect_punctures
from .settings import LiverSettings

if TYPE_CHECKING:  # pragma: no cover
    from ...data.adapters.liver import LiverTrial


__all__ = ["analyse_liver_trial"]


def _velocity(x_m: np.ndarray, dt: float, window_s: float = 0.301) -> np.ndarray:
    win = min(_odd(round(window_s / dt)), x_m.size - (1 - x_m.size % 2))
    return savgol_filter(x_m, max(win, 5), 2, deriv=1, delta=dt, mode="interp")


def _steady(v: np.ndarray, tol: float) -> np.ndarray:
    """Mask of the longest run with the speed within ``tol`` of the median speed."""
    cruise = float(np.median(v))
    ok = np.abs(v - cruise) <= tol * abs(cruise)
    mask = np.zeros_like(ok)
    run = _longest_run(ok)
    if run is not None:
        mask[run[0]:run[1]] = True
    return mask


def _robust_line(x: np.ndarray, y: np.ndarray, f_scale: float = 0.05) -> tuple[float, float, float]:
    """Soft-L1 fit ``y = a + b x``; returns (a, b, plain RMSE)."""
    b0, a0 = np.polyfit(x, y, 1)
    r = least_squares(lambda p: p[0] + p[1] * x - y, [a0, b0], loss="soft_l1", f_scale=f_scale)
    a, b = (float(v) for v in r.x)
    return a, b, float(np.sqrt(np.mean((a + b * x - y) ** 2)))


def _bin(t: np.ndarray, f: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    dt = float(np.median(np.diff(t)))
    k = max(1, round(width / dt))
    n = (t.size // k) * k
    return t[:n].reshape(-1, k).mean(axis=1), f[:n].reshape(-1, k).mean(axis=1)


def _design_steps(t: np.ndarray, steps: list[float]) -> np.ndarray:
    return np.column_stack([(t >= s).astype(float) for s in steps]) if steps else np.zeros((t.size, 0))


def _fit_hold(t: np.ndarray, f: np.ndarray, steps: list[float], n_exp: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """Robust fit ``F = c + sum A_i exp(-t/tau_i) + sum s_j H(t - t_j)``; returns (params, model)."""
    S = _design_steps(t, steps)
    span = float(t[-1] - t[0])
    dt = float(t[1] - t[0])

    def model(p: np.ndarray) -> np.ndarray:
        out = np.full(t.size, p[0])
        for i in range(n_exp):
            out = out + p[1 + 2 * i] * np.exp(-t / p[2 + 2 * i])
        return out + (S @ p[1 + 2 * n_exp:] if S.shape[1] else 0.0)

    if n_exp == 0:
        p0 = np.concatenate(([np.median(f)], np.zeros(S.shape[1])))
        lo, hi = np.full(p0.size, -np.inf), np.full(p0.size, np.inf)
    else:
        # start: grid over tau with the linear parameters by least squares
        best = None
        taus = np.geomspace(max(dt, 0.05), span, 16)
        grid = [(a,) for a in taus] if n_exp == 1 else \
            [(a, b) for a in taus[::2] for b in taus[::2] if b > 3 * a]
        for tt in grid:
            X = np.column_stack([np.ones(t.size)] + [np.exp(-t / ti) for ti in tt] + [S])
            coef, *_ = np.linalg.lstsq(X, f, rcond=None)
            res = float(np.sum((X @ coef - f) ** 2))
            if best is None or res < best[0]:
                best = (res, tt, coef)
        _, tt, coef = best
        p0 = [coef[0]]
        for i in range(n_exp):
            p0 += [max(coef[1 + i], 1e-6), tt[i]]
        p0 = np.concatenate((p0, coef[1 + n_exp:]))
        lo = np.full(p0.size, -np.inf)
        hi = np.full(p0.size, np.inf)
        for i in range(n_exp):
            lo[1 + 2 * i], lo[2 + 2 * i], hi[2 + 2 * i] = 0.0, dt / 2, 50 * span
        p0 = np.clip(p0, lo + 1e-12, hi - 1e-12)
    r = least_squares(lambda p: model(p) - f, p0, bounds=(lo, hi), loss="soft_l1", f_scale=0.02)
    return r.x, model(r.x)


def _find_steps(t: np.ndarray, resid: np.ndarray, dt: float, cfg: LiverSettings) -> list[float]:
    w = max(2, round(cfg.step_window_s / dt))
    n = resid.size
    if n < 4 * w:
        return []
    sigma = 1.4826 * float(np.median(np.abs(np.diff(resid)))) / math.sqrt(2)
    thr = max(cfg.min_step_N, 6 * sigma)
    med = np.median(np.lib.stride_tricks.sliding_window_view(resid, w), axis=1)  # med[j]: j..j+w-1
    D = np.zeros(n)
    D[w:n - w + 1] = med[w:] - med[:n - 2 * w + 1]  # after minus before sample i
    steps: list[float] = []
    used = np.zeros(n, bool)
    order = np.argsort(-np.abs(D))
    for i in order:
        if abs(D[i]) < thr:
            break
        if t[i] - t[0] < cfg.step_skip_s or used[i]:
            continue
        steps.append(float(t[i]))
        used[max(0, i - 2 * w):i + 2 * w] = True
    return sorted(steps)


def analyse_liver_trial(trial: LiverTrial, settings: LiverSettings | None = None,
                        *, keep_traces: bool = False) -> tuple[dict[str, Any], pd.DataFrame, dict | None]:
    """Analyse one sampled trial.

    Returns
    -------
    row : dict
        The trial's quantities (keys of :data:`QUANTITIES` and a few more).
    punctures : pandas.DataFrame
        Its punctures (:func:`detect_punctures` columns plus ``trial`` and ``liver``).
    traces : dict or None
        Arrays for the example plot when ``keep_traces``.

    Raises
    ------
    NeedleIdError, ValueError, ...
        Whatever goes wrong; :func:`analyse_liver` records it as a failed trial.
    """
    cfg = settings or LiverSettings()
    df = trial.load()
    ph = trial.phases()
    t = df["time_s"].to_numpy()
    x = df["position_mm"].to_numpy() * 1e-3
    f_raw = df["force_N"].to_numpy()
    dt = float(np.median(np.diff(t)))
    i0 = ph.insertion.start_index
    f_pre = float(np.median(f_raw[max(0, i0 - 500):i0])) if i0 >= 50 else 0.0
    f = f_raw - f_pre
    x0 = float(np.median(x[max(0, i0 - 500):i0 + 1])) if i0 > 0 else float(x[0])
    L = x - x0
    row: dict[str, Any] = {"sensor_zero_N": f_pre, "depth_mm": ph.max_depth_m * 1e3,
                           "insertion_speed_mm_s": ph.insertion.velocity_m_s * 1e3,
                           "retraction_speed_mm_s": ph.retraction.velocity_m_s * 1e3,
                           "hold_duration_s": ph.hold.duration_s}

    # --- friction from the retraction
    rs = ph.retraction.slice
    tr_, Lr, fr = t[rs], L[rs], f[rs]
    vr = _velocity(x[rs], dt)
    travel = Lr[0] - Lr
    keep = _steady(vr, cfg.steady_tolerance) & (travel >= cfg.retraction_skip_m) & (Lr > 0)
    if keep.sum() < 200:
        raise DatasetError(f"steady retraction too short ({keep.sum()} samples)", path=trial.folder)
    f0, q, rmse_fr = _robust_line(Lr[keep], -fr[keep])
    if not q > 0:
        raise DatasetError(f"non-positive friction slope {q:.3g} N/m in the retraction",
                           path=trial.folder)
    far = keep & (Lr >= cfg.origin_min_length_m)
    q_origin = float(np.median(-fr[far] / Lr[far])) if far.sum() > 50 else math.nan
    post = f[ph.retraction.end_index + 200:]
    row.update(friction_N_per_m=q, friction_offset_N=f0, friction_origin_N_per_m=q_origin,
               friction_rmse_N=rmse_fr, friction_fit_L_mm=(float(Lr[keep].min() * 1e3),
                                                          float(Lr[keep].max() * 1e3)),
               post_retraction_force_N=float(np.median(post)) if post.size > 100 else math.nan)

    # --- insertion: punctures and cutting force
    ins = ph.insertion.slice
    ti, Li, fi = t[ins], L[ins], f[ins]
    steady_i = _steady(_velocity(x[ins], dt), cfg.steady_tolerance)
    if steady_i.sum() < 1000:
        raise DatasetError(f"steady insertion too short ({steady_i.sum()} samples)", path=trial.folder)
    punct = detect_punctures(ti, fi, Li, detector=cfg.punctures, mask=steady_i)
    fcut = fi - q * Li
    between = steady_i.copy()
    for _, p in punct.iterrows():
        a = np.searchsorted(ti, p.time_s - cfg.pre_puncture_s)
        b = np.searchsorted(ti, ti[int(p.min_index)] + cfg.post_puncture_s)
        between[a:b + 1] = False
    if between.sum() < 500:
        raise DatasetError("too little insertion between punctures for a cutting baseline",
                           path=trial.folder)
    base = float(np.median(fcut[between]))
    _, trend, _ = _robust_line(Li[between], fcut[between])
    wc, alpha = cfg.cutting_width_m, math.radians(cfg.tip_angle_deg)
    row.update(max_insertion_force_N=float(fi.max()), cutting_baseline_N=base,
               cutting_trend_N_per_m=trend, n_punctures=len(punct),
               puncture_drop_median_N=float(punct.drop_N.median()) if len(punct) else math.nan,
               puncture_drop_max_N=float(punct.drop_N.max()) if len(punct) else math.nan,
               puncture_depth_first_mm=float(punct.depth_mm.iloc[0]) if len(punct) else math.nan,
               puncture_threshold_N=float(punct.attrs["threshold_N"]),
               K_I0_over_sqrtE_sqrtN_m=math.sqrt(base / (math.sin(alpha) * wc)) if base > 0 else math.nan,
               cutting_energy_J_m2=base / wc)

    # --- relaxation from the hold
    hs = ph.hold.slice
    th_full = t[hs] - t[hs][0]
    tb, fb = _bin(th_full, f[hs], cfg.hold_bin_s)
    tb = tb - tb[0]
    dtb = float(tb[1] - tb[0])
    p_sls, m_sls = _fit_hold(tb, fb, [], 1)
    steps = _find_steps(tb, fb - m_sls, dtb, cfg)
    if steps:
        p_sls, m_sls = _fit_hold(tb, fb, steps, 1)
    _p_kv, m_kv = _fit_hold(tb, fb, steps, 0)
    p_p2, m_p2 = _fit_hold(tb, fb, steps, 2)
    rm = {k: float(np.sqrt(np.mean((mm - fb) ** 2))) for k, mm in
          (("kv", m_kv), ("sls", m_sls), ("p2", m_p2))}
    finf, amp, tau = (float(v) for v in p_sls[:3])
    step_sizes = [float(s) for s in p_sls[3:]]
    row.update(hold_start_force_N=finf + amp, sls_F_inf_N=finf, sls_tau_s=tau,
               relaxed_fraction=amp / (finf + amp) if finf + amp > 0 else math.nan,
               kv_rmse_N=rm["kv"], sls_rmse_N=rm["sls"], prony2_rmse_N=rm["p2"],
               kv_over_sls_rmse=rm["kv"] / max(rm["sls"], 1e-300),
               prony2_tau_s=(float(p_p2[2]), float(p_p2[4])),
               n_hold_steps=len(steps),
               hold_steps=[(round(s, 3), round(z, 4)) for s, z in zip(steps, step_sizes)])

    punct = punct.assign(trial=trial.name, liver=trial.liver)
    traces = None
    if keep_traces:
        traces = {"t": t, "L": L, "f": f, "phases": ph, "q": q, "f0": f0, "keep_ret": (tr_[keep][[0, -1]]),
                      "ins": (ti, Li, fcut, steady_i, between), "base": base, "punct": punct,
                      "hold": (tb + t[hs][0], fb, m_kv, m_sls, m_p2, steps)}
    return row, punct, traces
