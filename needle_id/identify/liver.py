"""What the 39 ex-vivo human liver recordings allow: friction, cutting, punctures, relaxation.

Data: T. L. de Jong and J. Dankelman (2017), read through
:mod:`needle_id.data.adapters.liver` (``Data0``-``Data19`` liver 1,
``Data20``-``Data38`` liver 2; 18G trocar needle; insertion at 5 mm/s to about
85 mm, hold of about a minute, retraction at 5 mm/s).  The folder is only read.

Every force is taken relative to the **sensor zero** ``F_pre`` = median force before
the insertion starts.  ``L`` is the stage position [m]; the force rises from the
first millimetre, so the needle starts at the surface and ``L`` is the inserted
length.  "Steady" means: speed within ``steady_tolerance`` (10 %) of the phase's
median speed (Savitzky-Golay velocity of the position, 0.3 s window).

Friction per unit length (retraction = friction only)
------------------------------------------------------
Over the steady retraction, leaving out the first ``retraction_skip_m`` (5 mm) of
travel (the force reverses from the relaxed hold value to friction over 2-3 mm, with
a stick-slip overshoot), the model ``-F = f_0 + q L`` is fitted by robust least
squares (soft-L1 loss, scale 0.05 N).  ``q`` [N/m] is the friction per unit inserted
length.  The intercept ``f_0`` (0.17-0.53 N) is reported separately: a negative force of
the same order also remains **after** the needle has left (-0.10 to -0.28 N, tissue
drag at the entry or sensor hysteresis); it does not scale with the inserted length.  A through-origin
estimator, the median of ``-F/L`` over ``L >= 20 mm``, is given for comparison.
The speed is constant (~5 mm/s), so only the level ``q = F_C + sigma_2 |v|`` at
5 mm/s is identifiable: Coulomb and viscous parts (and the LuGre bristle
parameters) cannot be separated.

Cutting force (insertion minus friction)
----------------------------------------
``F_cut(t) = F(t) - F_pre - q L(t)`` over the steady insertion, with ``q`` from the
same trial's retraction (friction assumed equal in both directions).  The baseline
cutting force is the median of ``F_cut`` between punctures: samples from
``pre_puncture_s`` (0.5 s) before each puncture peak to ``post_puncture_s``
(0.1 s) after the end of its drop are left out.  The slope of a robust line
``F_cut`` vs ``L`` is reported as a diagnostic (``cutting_trend_N_per_m``): a non-zero
slope means friction during insertion differs from friction during retraction.

Puncture detector (:func:`detect_punctures`)
--------------------------------------------
1. The force is smoothed with a running median of ``smooth_s`` (15 ms), which
   removes the sensor's noise bursts; the noise level ``sigma`` is 1.4826 MAD of
   the raw minus the smoothed force.
2. Candidates are local maxima of the smoothed force that are the maximum over the
   preceding ``window_s`` (200 ms).
3. A candidate is a puncture when the smoothed force falls by at least
   ``threshold = max(min_drop_N, noise_factor sigma)`` (0.05 N, 5 sigma) within
   ``window_s`` after the peak.  The drop is peak minus the minimum of the window.
4. Overlapping events (a peak inside the drop of a larger one) keep the larger
   drop.  Only the steady insertion is searched (the stage deceleration at the end
   makes the force fall without any puncture).
Reported per puncture: time, depth (stage position at the peak), peak force, drop
size and drop duration (peak to minimum; a drop that lasts longer than ``window_s``
is measured over ``window_s`` only, so slow drops are under-estimated).

Relaxation (hold phase)
-----------------------
The hold is fitted directly (block means of 50 ms, time from the hold start):

* Kelvin-Voigt: with ``x`` constant and ``dx/dt = 0`` the model force is constant,
  ``F = c_0`` -- it cannot relax (MODEL-NOTES 11).
* Standard linear solid (one Maxwell arm): ``F = F_inf + A exp(-t/tau)``, ``A >= 0``.
* 2-term Prony (diagnostic): ``F = F_inf + A_1 exp(-t/tau_1) + A_2 exp(-t/tau_2)``.

Some holds show sudden force steps (slips).  They are found in the residual of a
first SLS fit (difference of the medians over 100 ms before and after, at least
``min_step_N`` = 0.05 N and 6 sigma, not in the first second) and every model is
then refitted with one free Heaviside step per event, so the steps bias none of the
models; the steps are counted and reported.  All fits use soft-L1 robust loss; the
RMSE is the plain RMSE of the residual.  :func:`~needle_id.identify.fit_relaxation`
is not used: it models an indenter ramp, whereas the insertion ramp here is cutting
+ friction + punctures.

Fracture model
--------------
With a single velocity, ``V_l`` and ``m`` of (20)-(22) are **not identifiable** (no
number is given).  ``K_I0`` needs ``E``, which is unknown: only the apparent
``K_I0 / sqrt(E')`` at 5 mm/s is reported,
``sqrt(F_cut / (sin(alpha) w_c))``, assuming ``V << V_l`` (so ``K_ID = K_I0``; an
upper bound), ``w_c`` = 1.26 mm (18G outer diameter, the project's 18G preset) and
``alpha`` = 20 deg (the project's bevel angle; the trocar's tip angle is not
reported in the JSON, which says 0).  ``K_I0 = value x sqrt(E / (1 - nu^2))``.
The axial cutting energy per area ``F_cut / w_c`` [J/m^2] needs only ``w_c``.

Robustness: every trial is analysed inside ``try``; a failure is recorded (status
``"failed"`` and the reason) and the summary is made of the other trials.
"""

from __future__ import annotations

import math
import os
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from scipy.ndimage import median_filter
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from ..errors import DatasetError, ParameterError
from ..io import atomic_output_dir, provenance, write_json
from ._fitresult import ParameterEstimate

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

    from ..data.adapters.liver import LiverTrial

__all__ = [
    "DEFAULT_OUT",
    "QUANTITIES",
    "LiverAnalysis",
    "LiverSettings",
    "PunctureDetector",
    "analyse_liver",
    "analyse_liver_trial",
    "detect_punctures",
]

DEFAULT_OUT = Path("reports/liver-axial-force")
"""Default result folder."""

#: 18G outer diameter used as the cutting width w_c [m] (project 18G preset).
CUTTING_WIDTH_M = 1.26e-3
#: Assumed tip angle alpha [deg] (project default bevel angle; not reported for the trocar).
TIP_ANGLE_DEG = 20.0

#: Quantities summarised across trials: column -> (unit, description).
QUANTITIES: dict[str, tuple[str, str]] = {
    "friction_N_per_m": ("N/m", "friction per unit inserted length q at 5 mm/s (retraction slope)"),
    "friction_offset_N": ("N", "intercept f_0 of the retraction line (-F = f_0 + q L)"),
    "friction_origin_N_per_m": ("N/m", "through-origin estimate median(-F/L), L >= 20 mm"),
    "friction_rmse_N": ("N", "RMSE of the retraction line"),
    "post_retraction_force_N": ("N", "force left after the retraction (needle out)"),
    "max_insertion_force_N": ("N", "maximum insertion force"),
    "cutting_baseline_N": ("N", "median insertion-minus-friction force between punctures"),
    "cutting_trend_N_per_m": ("N/m", "slope of insertion-minus-friction force vs depth"),
    "n_punctures": ("-", "punctures detected in the steady insertion"),
    "puncture_drop_median_N": ("N", "median drop size of the trial's punctures"),
    "puncture_depth_first_mm": ("mm", "depth of the first puncture"),
    "K_I0_over_sqrtE_sqrtN_m": ("sqrt(N/m)", ("apparent K_I0/sqrt(E') at 5 mm/s (V << V_l, "
                                "w_c 1.26 mm, alpha 20 deg)")),
    "cutting_energy_J_m2": ("J/m^2", "axial cutting energy per area F_cut / w_c"),
    "hold_start_force_N": ("N", "force at the start of the hold (SLS fit at t = 0)"),
    "sls_F_inf_N": ("N", "SLS relaxed force F_inf"),
    "sls_tau_s": ("s", "SLS relaxation time tau"),
    "relaxed_fraction": ("-", "A / (F_inf + A): fraction of the hold force that relaxes"),
    "kv_rmse_N": ("N", "Kelvin-Voigt RMSE over the hold"),
    "sls_rmse_N": ("N", "SLS RMSE over the hold"),
    "prony2_rmse_N": ("N", "2-term Prony RMSE over the hold"),
    "kv_over_sls_rmse": ("-", "RMSE(KV) / RMSE(SLS)"),
    "n_hold_steps": ("-", "sudden force steps found in the hold (fitted as steps)"),
}


# ---------------------------------------------------------------------------
# settings
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PunctureDetector:
    """Settings of :func:`detect_punctures` (see the module docstring).

    Parameters
    ----------
    min_drop_N : float
        Smallest force drop counted as a puncture [N].
    window_s : float
        The drop must happen within this time after the peak, and the peak must be
        the maximum over this time before it [s].
    smooth_s : float
        Running-median window [s].
    noise_factor : float
        The threshold is at least this many noise standard deviations.
    """

    min_drop_N: float = 0.05
    window_s: float = 0.2
    smooth_s: float = 0.015
    noise_factor: float = 5.0

    def __post_init__(self) -> None:
        for name in ("min_drop_N", "window_s", "smooth_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"PunctureDetector.{name} must be a finite number > 0, got {v!r}")
        if not self.noise_factor >= 0:
            raise ParameterError(f"PunctureDetector.noise_factor must be >= 0, got {self.noise_factor!r}")


@dataclass(frozen=True)
class LiverSettings:
    """Settings of the liver analysis (see the module docstring)."""

    punctures: PunctureDetector = field(default_factory=PunctureDetector)
    steady_tolerance: float = 0.10
    retraction_skip_m: float = 5e-3
    origin_min_length_m: float = 20e-3
    pre_puncture_s: float = 0.5
    post_puncture_s: float = 0.1
    hold_bin_s: float = 0.05
    min_step_N: float = 0.05
    step_window_s: float = 0.1
    step_skip_s: float = 1.0
    cutting_width_m: float = CUTTING_WIDTH_M
    tip_angle_deg: float = TIP_ANGLE_DEG


# ---------------------------------------------------------------------------
# puncture detector
# ---------------------------------------------------------------------------
_PUNCTURE_COLUMNS = ["time_s", "depth_mm", "peak_force_N", "drop_N", "drop_duration_s",
                     "peak_index", "min_index"]


def _odd(n: int) -> int:
    return max(1, int(n) | 1)


def detect_punctures(time_s: Any, force_N: Any, position_m: Any = None, *,
                     detector: PunctureDetector | None = None, mask: Any = None) -> pd.DataFrame:
    """Detect punctures (sudden force drops after a local peak) in an insertion force.

    Parameters
    ----------
    time_s, force_N : array_like
        Uniformly sampled time [s] and force [N].
    position_m : array_like, optional
        Needle position [m] (gives the puncture depth); NaN depths without it.
    detector : PunctureDetector, optional
        Settings (module docstring).
    mask : array_like of bool, optional
        Samples that may hold a peak and its drop (e.g. the steady insertion).

    Returns
    -------
    pandas.DataFrame
        One row per puncture, sorted by time: ``time_s, depth_mm, peak_force_N,
        drop_N, drop_duration_s, peak_index, min_index``; ``attrs["threshold_N"]``
        and ``attrs["noise_N"]`` hold the threshold and noise level used.

    Raises
    ------
    ParameterError
        Bad series (not 1-D, unequal lengths, non-finite, too short).
    """
    d = detector or PunctureDetector()
    t = np.asarray(time_s, dtype=float)
    f = np.asarray(force_N, dtype=float)
    if t.ndim != 1 or f.shape != t.shape:
        raise ParameterError(f"detect_punctures: time and force must be 1-D of equal length, "
                             f"got {t.shape} and {f.shape}")
    if t.size < 10 or not (np.all(np.isfinite(t)) and np.all(np.isfinite(f))):
        raise ParameterError("detect_punctures: need >= 10 finite samples")
    x = None if position_m is None else np.asarray(position_m, dtype=float)
    m = np.ones(t.size, bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != t.shape or (x is not None and x.shape != t.shape):
        raise ParameterError("detect_punctures: mask/position must match the time series")
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise ParameterError("detect_punctures: time must be increasing")
    fs = median_filter(f, size=_odd(round(d.smooth_s / dt)), mode="nearest")
    noise = float(1.4826 * np.median(np.abs(f - fs)))
    thr = max(d.min_drop_N, d.noise_factor * noise)
    w = max(2, 2 * round(d.window_s / (2 * dt)))  # even: the filters below need it
    n = t.size
    # peak must be the running maximum over the preceding window (inclusive)
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    back_max = maximum_filter1d(fs, size=w + 1, origin=w // 2, mode="nearest")
    fwd_min = minimum_filter1d(fs, size=w + 1, origin=-(w // 2), mode="nearest")
    # back_max[i] = max(fs[i-w..i]); fwd_min[i] = min(fs[i..i+w]) (up to edge handling)
    cand = np.flatnonzero((fs >= back_max) & (fs - fwd_min >= thr) & m)
    events: list[tuple[float, int, int]] = []
    for i in cand:
        j_end = min(n, i + w + 1)
        if not m[i:j_end].all() or i < w or not m[i - w:i + 1].all():
            continue
        seg = fs[i:j_end]
        k = i + int(np.argmin(seg))
        events.append((float(fs[i] - fs[k]), int(i), k))
    # non-maximum suppression: overlapping events keep the largest drop
    events.sort(key=lambda e: -e[0])
    kept: list[tuple[float, int, int]] = []
    for ev in events:
        if all(ev[1] > k1 or ev[2] < p1 - w for _, p1, k1 in kept):
            kept.append(ev)
    kept.sort(key=lambda e: e[1])
    rows = [{"time_s": float(t[p]), "depth_mm": float(x[p] * 1e3) if x is not None else math.nan,
             "peak_force_N": float(fs[p]), "drop_N": drop,
             "drop_duration_s": float(t[k] - t[p]), "peak_index": p, "min_index": k}
            for drop, p, k in kept]
    out = pd.DataFrame(rows, columns=_PUNCTURE_COLUMNS)
    out.attrs.update(threshold_N=thr, noise_N=noise)
    return out


# ---------------------------------------------------------------------------
# per-trial analysis
# ---------------------------------------------------------------------------
def _velocity(x_m: np.ndarray, dt: float, window_s: float = 0.301) -> np.ndarray:
    win = min(_odd(round(window_s / dt)), x_m.size - (1 - x_m.size % 2))
    return savgol_filter(x_m, max(win, 5), 2, deriv=1, delta=dt, mode="interp")


def _steady(v: np.ndarray, tol: float) -> np.ndarray:
    """Mask of the longest run with the speed within ``tol`` of the median speed."""
    cruise = float(np.median(v))
    ok = np.abs(v - cruise) <= tol * abs(cruise)
    mask = np.zeros_like(ok)
    if not ok.any():
        return mask
    e = np.diff(np.concatenate(([0], ok.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(e == 1), np.flatnonzero(e == -1)
    j = int(np.argmax(ends - starts))
    mask[starts[j]:ends[j]] = True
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


# ---------------------------------------------------------------------------
# dataset-level analysis
# ---------------------------------------------------------------------------
def _list_trials(root: Path) -> tuple[list[Any], list[dict[str, Any]]]:
    """Sampled trials of the dataset; a trial whose metadata cannot be read is a failure."""
    from ..data.adapters.liver import N_SAMPLED, LiverTrial, open_liver_dataset

    try:
        return list(open_liver_dataset(root).trials("sampled")), []
    except DatasetError:
        if not Path(root).is_dir():
            raise
    # a sampled trial's JSON is unreadable: list the folders one by one
    from ..data.adapters import liver as adapter

    trials, failed = [], []
    for idx in range(N_SAMPLED):
        folder = Path(root) / f"Data{idx}"
        if not folder.is_dir():
            continue
        liver = 1 if idx <= 19 else 2
        try:
            meta = adapter._read_metadata(folder)
        except DatasetError as exc:
            failed.append({"trial": folder.name, "index": idx, "liver": liver,
                           "status": "failed", "reason": f"DatasetError: {exc}"})
            continue
        trials.append(LiverTrial(name=folder.name, index=idx, kind="sampled", liver=liver,
                                 folder=folder, metadata=meta))
    if not trials and not failed:
        raise DatasetError("no sampled DataN trial folders", path=root)
    return trials, failed


def _iqr_table(frame: pd.DataFrame, by: str | None) -> pd.DataFrame:
    ok = frame[frame["status"] == "ok"]
    groups: list[tuple[Any, pd.DataFrame, pd.DataFrame]] = []
    if by == "liver":
        for lv in (1, 2):
            groups.append((lv, ok[ok["liver"] == lv], frame[frame["liver"] == lv]))
    else:
        groups.append(("all", ok, frame))
    rows = []
    for key, g, allg in groups:
        r: dict[str, Any] = {"liver": key, "n_trials": len(allg), "n_ok": len(g),
                             "n_failed": int(len(allg) - len(g))}
        for q in QUANTITIES:
            v = pd.to_numeric(g[q], errors="coerce").dropna() if q in g else pd.Series(dtype=float)
            q25, med, q75 = (v.quantile([0.25, 0.5, 0.75]).tolist() if len(v) else [math.nan] * 3)
            r.update({f"{q}_median": med, f"{q}_q25": q25, f"{q}_q75": q75, f"{q}_iqr": q75 - q25})
        rows.append(r)
    return pd.DataFrame(rows).set_index("liver")


def _not_identifiable() -> tuple[ParameterEstimate, ...]:
    why = "single insertion velocity (5 mm/s) in every trial"
    return (
        ParameterEstimate("limiting_crack_speed_m_s", None, None, "m/s", identifiable=False,
                          note=f"V_l not identifiable: {why}"),
        ParameterEstimate("crack_exponent_m", None, None, "-", identifiable=False,
                          note=f"m not identifiable: {why}"),
        ParameterEstimate("K_I0_Pa_sqrt_m", None, None, "Pa sqrt(m)", identifiable=False,
                          note="E unknown: only K_I0/sqrt(E') at 5 mm/s is reported "
                               "(column K_I0_over_sqrtE_sqrtN_m; V << V_l, w_c = 1.26 mm, alpha = 20 deg)"),
        ParameterEstimate("coulomb_N_m", None, None, "N/m", identifiable=False,
                          note="Coulomb and viscous friction cannot be separated at one speed: only "
                               "q = F_C + sigma_2 |v| at 5 mm/s (friction_N_per_m)"),
        ParameterEstimate("viscous_Ns_m2", None, None, "N s/m^2", identifiable=False,
                          note="see coulomb_N_m"),
    )


@dataclass(frozen=True, eq=False)
class LiverAnalysis:
    """Result of :func:`analyse_liver` (frozen).

    Attributes
    ----------
    root : pathlib.Path
        Dataset folder.
    out_dir : pathlib.Path or None
        Where the results were written.
    not_identifiable : tuple of ParameterEstimate
        Parameters this single-velocity protocol cannot identify (``value=None``).
    runtime_s : float
        Wall time of the analysis.
    settings : LiverSettings
        Settings used.
    """

    root: Path
    out_dir: Path | None
    _trials: pd.DataFrame = field(repr=False)
    _punctures: pd.DataFrame = field(repr=False)
    not_identifiable: tuple[ParameterEstimate, ...]
    runtime_s: float
    settings: LiverSettings = field(repr=False)
    _example: dict | None = field(default=None, repr=False)

    def to_pandas(self) -> pd.DataFrame:
        """Per-trial table (one row per trial, ``status`` ``ok`` or ``failed`` with ``reason``)."""
        return self._trials.copy()

    def punctures(self) -> pd.DataFrame:
        """All detected punctures (one row each)."""
        return self._punctures.copy()

    def failures(self) -> pd.DataFrame:
        """The failed trials and the reasons."""
        df = self._trials
        return df.loc[df["status"] != "ok", ["liver", "reason"]].copy()

    @property
    def n_ok(self) -> int:
        """Number of trials analysed successfully."""
        return int((self._trials["status"] == "ok").sum())

    def summary(self, by: str | None = "liver") -> pd.DataFrame:
        """Median, quartiles and IQR of each quantity of :data:`QUANTITIES`.

        Parameters
        ----------
        by : {"liver", None}
            ``"liver"``: one row per liver (1, 2); ``None``: one row ``"all"``.
        """
        if by not in ("liver", None):
            raise ParameterError(f"summary(by=...) must be 'liver' or None, got {by!r}")
        return _iqr_table(self._trials, by)

    def summary_long(self) -> pd.DataFrame:
        """Tidy summary: one row per quantity and group (liver 1, liver 2, all)."""
        both = pd.concat([self.summary("liver"), self.summary(None)])
        rows = []
        for q, (unit, text) in QUANTITIES.items():
            for g, r in both.iterrows():
                rows.append({"quantity": q, "unit": unit, "group": f"liver {g}" if g != "all" else "all",
                             "n": int(r["n_ok"]), "median": r[f"{q}_median"], "q25": r[f"{q}_q25"],
                             "q75": r[f"{q}_q75"], "iqr": r[f"{q}_iqr"], "description": text})
        return pd.DataFrame(rows)

    def plot(self, kind: str = "summary") -> Figure:
        """``"summary"``: box + strip plots per liver; ``"example"``: the example trial."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        if kind == "summary":
            return _plot_summary(self._trials)
        if kind == "example":
            if self._example is None:
                raise ParameterError("no example trial was kept (it failed or was not analysed)")
            return _plot_example(self._example)
        if kind == "punctures":
            return _plot_punctures(self._punctures)
        raise ParameterError(f"plot kind must be 'summary', 'example' or 'punctures', got {kind!r}")

    def markdown(self) -> str:
        """The Markdown report."""
        return _report_md(self)


# ---------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------
_PLOTTED = ("friction_N_per_m", "cutting_baseline_N", "n_punctures", "puncture_drop_median_N",
            "sls_tau_s", "relaxed_fraction", "kv_over_sls_rmse", "K_I0_over_sqrtE_sqrtN_m")


def _plot_summary(trials: pd.DataFrame) -> Figure:
    import matplotlib.pyplot as plt

    ok = trials[trials["status"] == "ok"]
    fig, axs = plt.subplots(2, 4, figsize=(14, 6.5))
    rng = np.random.default_rng(0)
    for ax, q in zip(axs.flat, _PLOTTED):
        data = [pd.to_numeric(ok.loc[ok["liver"] == lv, q], errors="coerce").dropna().to_numpy()
                for lv in (1, 2)]
        ax.boxplot(data, widths=0.5, showfliers=False)
        ax.set_xticks([1, 2], ["liver 1", "liver 2"])
        for k, d in enumerate(data, start=1):
            ax.plot(k + rng.uniform(-0.12, 0.12, d.size), d, "o", ms=3, alpha=0.7)
        ax.set_title(f"{q} [{QUANTITIES[q][0]}]", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"ex-vivo human liver, 18G trocar, 5 mm/s: {len(ok)} trials")
    fig.tight_layout()
    return fig


def _plot_punctures(p: pd.DataFrame) -> Figure:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for lv in (1, 2):
        s = p[p["liver"] == lv]
        ax.scatter(s["depth_mm"], s["drop_N"], s=10, label=f"liver {lv} ({len(s)} punctures)")
    ax.set_xlabel("depth at the puncture peak [mm]")
    ax.set_ylabel("force drop [N]")
    ax.set_title("punctures (sudden force drops) of all trials")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def _plot_example(ex: dict) -> Figure:
    import matplotlib.pyplot as plt

    t, L, f, ph = ex["t"], ex["L"], ex["f"], ex["phases"]
    fig, axs = plt.subplots(3, 1, figsize=(10, 11))
    ax = axs[0]
    step = 5
    ax.plot(t[::step], f[::step], lw=0.5, color="0.3", label="force (sensor zero removed)")
    for p, c in zip(ph, ("tab:blue", "tab:orange", "tab:green")):
        ax.axvspan(p.start_s, p.end_s, color=c, alpha=0.12, label=f"{p.name}")
    pu = ex["punct"]
    ax.plot(pu["time_s"], pu["peak_force_N"], "rv", ms=6, label=f"punctures ({len(pu)})")
    rs = ph.retraction.slice
    ax.plot(t[rs], -(ex["f0"] + ex["q"] * L[rs]), "m-", lw=1.2,
            label=f"friction line -(f0 + qL), q = {ex['q']:.3g} N/m")
    ins = ph.insertion.slice
    ax.plot(t[ins], ex["q"] * L[ins], "m--", lw=1, label="friction qL during insertion")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"{ph.trial}: phases, punctures, friction")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    ax = axs[1]
    _ti, Li, fcut, _steady_i, _between = ex["ins"]
    ax.plot(Li[::step] * 1e3, f[ins][::step], lw=0.5, color="0.5", label="insertion force")
    ax.plot(Li[::step] * 1e3, fcut[::step], lw=0.5, color="tab:blue", label="insertion minus friction qL")
    ax.axhline(ex["base"], color="k", ls=":", label=f"baseline cutting force {ex['base']:.3g} N")
    ax.plot(pu["depth_mm"], pu["peak_force_N"] - ex["q"] * pu["depth_mm"] * 1e-3, "rv", ms=6,
            label="punctures")
    ax.set_xlabel("inserted length [mm]")
    ax.set_ylabel("force [N]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axs[2]
    tb, fb, mk, ms, m2, steps = ex["hold"]
    ax.plot(tb, fb, ".", ms=2, color="0.5", label="hold force (50 ms means)")
    ax.plot(tb, mk, "-", label=f"Kelvin-Voigt (RMSE {np.sqrt(np.mean((mk - fb) ** 2)):.3g} N)")
    ax.plot(tb, ms, "--", label=f"SLS (RMSE {np.sqrt(np.mean((ms - fb) ** 2)):.3g} N)")
    ax.plot(tb, m2, ":", label=f"2-term Prony (RMSE {np.sqrt(np.mean((m2 - fb) ** 2)):.3g} N)")
    for s in steps:
        ax.axvline(tb[0] + s, color="r", lw=0.8, alpha=0.6)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"hold: relaxation fits ({len(steps)} force step(s) fitted, red lines)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------
def _f(x: Any, d: int = 3) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "-"
    return "-" if not math.isfinite(x) else f"{x:.{d}g}"


def _summary_md(a: LiverAnalysis) -> str:
    s = a.summary_long()
    out = [("| quantity | unit | liver 1: median [q25, q75] | liver 2: median [q25, q75] | "
           "all: median [q25, q75] |"), "|---|---|---|---|---|"]
    for q, (unit, text) in QUANTITIES.items():
        cells = []
        for g in ("liver 1", "liver 2", "all"):
            r = s[(s.quantity == q) & (s.group == g)].iloc[0]
            cells.append(f"{_f(r['median'])} [{_f(r['q25'])}, {_f(r['q75'])}] (n={r['n']})")
        out.append(f"| {q} | {unit} | " + " | ".join(cells) + " |")
    out += ["", "| parameter | value | note |", "|---|---|---|"]
    out += [f"| {p.name} | not identifiable | {p.note} |" for p in a.not_identifiable]
    return "\n".join(out) + "\n"


def _report_md(a: LiverAnalysis) -> str:
    df = a._trials
    ok = df[df["status"] == "ok"]
    pu = a._punctures
    n = ok["n_punctures"].astype(int) if len(ok) else pd.Series(dtype=int)
    counts = n.value_counts().sort_index()
    sls_better = int((ok["sls_rmse_N"] < ok["kv_rmse_N"]).sum()) if len(ok) else 0
    lines = [
        "# Ex-vivo human liver (de Jong & Dankelman 2017): friction, cutting, punctures, relaxation",
        "",
        (f"Dataset `{a.root}`: {len(df)} sampled trials, {len(ok)} analysed, {len(df) - len(ok)} failed; "
        f"runtime {a.runtime_s:.1f} s. Methods: module docstring of `needle_id.identify.liver`."),
        "",
        "## Summary (median and interquartile range per liver)", "", _summary_md(a),
        "## Findings", "",
        (f"- Friction per unit length at 5 mm/s (slope of -F = f0 + qL over the steady retraction): "
        f"median {_f(ok['friction_N_per_m'].median())} N/m, range {_f(ok['friction_N_per_m'].min())}"
        f"-{_f(ok['friction_N_per_m'].max())} N/m. Only this level q = F_C + sigma_2|v| is identifiable "
        "(one speed); Coulomb and viscous parts are not."),
        (f"- The retraction line does not pass through zero: it extrapolates to -f0 (median "
        f"{_f(-ok['friction_offset_N'].median())} N) at L = 0, and a force of median "
        f"{_f(ok['post_retraction_force_N'].median())} N remains after the needle is out (tissue drag "
        "at the entry or sensor hysteresis). This part does not scale with the inserted length, so it "
        "is kept out of q; the through-origin estimate median(-F/L) is therefore higher (median "
        f"{_f(ok['friction_origin_N_per_m'].median())} N/m)."),
        (f"- Punctures: {len(pu)} in total; per trial {dict(counts.items())} "
        f"(count: trials); {int((n >= 1).sum())}/{len(ok)} trials have at least one. Drop sizes: "
        f"median {_f(pu['drop_N'].median()) if len(pu) else '-'} N, "
        f"max {_f(pu['drop_N'].max()) if len(pu) else '-'} N."),
        (f"- Cutting force trend with depth (insertion minus qL vs L): median "
        f"{_f(ok['cutting_trend_N_per_m'].median())} N/m -- a non-zero trend means friction while "
        "inserting differs from friction while retracting (or the cutting force changes with depth)."),
        (f"- Relaxation: SLS RMSE below Kelvin-Voigt in {sls_better}/{len(ok)} trials (Kelvin-Voigt is a "
        f"constant during a hold and cannot relax); median RMSE ratio KV/SLS "
        f"{_f(ok['kv_over_sls_rmse'].median())}; the 2-term Prony fit is better still (median RMSE "
        f"{_f(ok['prony2_rmse_N'].median())} N vs SLS {_f(ok['sls_rmse_N'].median())} N)."),
        (f"- Hold force steps (sudden slips, fitted as Heaviside steps): "
        f"{int((ok['n_hold_steps'] > 0).sum())}/{len(ok)} trials, {int(ok['n_hold_steps'].sum())} in total."),
        ("- V_l and m of the fracture model: **not identifiable** (one velocity). K_I0: not given; "
        "only K_I0/sqrt(E') at 5 mm/s assuming V << V_l, w_c = 1.26 mm and alpha = 20 deg."),
        "",
    ]
    fails = df[df["status"] != "ok"]
    if len(fails):
        lines += ["## Failed trials", "", "| trial | reason |", "|---|---|"]
        lines += [f"| {k} | {str(r['reason']).replace('|', '/')} |" for k, r in fails.iterrows()]
        lines.append("")
    lines += ["## Files", "", ("- `trials.csv` (per trial), `punctures.csv` (per puncture), "
              "`summary.csv` (per liver and all), `summary.md`, `parameters.json` (with provenance)"),
              "- `summary_boxplots.png`, `punctures.png`, `example_trial.png`", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------
def _flat(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return ";".join(str(x) for x in v)
    return v


def analyse_liver(root: str | os.PathLike = "../shared/real/liver-axial-force",
                  out_dir: str | os.PathLike | None = DEFAULT_OUT, *,
                  settings: LiverSettings | None = None, example: str = "Data8") -> LiverAnalysis:
    """Analyse every sampled trial of the liver dataset and write the results.

    Parameters
    ----------
    root : path-like
        The ``liver-axial-force`` folder (only read).
    out_dir : path-like or None
        Result folder, written atomically (``trials.csv``, ``punctures.csv``,
        ``summary.csv``, ``summary.md``, ``report.md``, ``parameters.json``, plots);
        ``None`` writes nothing.
    settings : LiverSettings, optional
        Analysis settings.
    example : str
        Trial shown in ``example_trial.png`` (the first successful trial if it fails
        or is absent).

    Returns
    -------
    LiverAnalysis

    Raises
    ------
    DatasetError
        If ``root`` is not a folder or holds no sampled trial.  Failures of single
        trials never raise: they are recorded in the per-trial table.
    """
    t_start = time.perf_counter()
    cfg = settings or LiverSettings()
    root = Path(root)
    trials, failed = _list_trials(root)
    rows: list[dict[str, Any]] = list(failed)
    puncts: list[pd.DataFrame] = []
    ex_traces = None
    names = [tr.name for tr in trials]
    ex_name = example if example in names else None
    for tr in trials:
        base = {"trial": tr.name, "index": tr.index, "liver": tr.liver}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                row, p, traces = analyse_liver_trial(tr, cfg, keep_traces=ex_name in (None, tr.name))
            except Exception as exc:  # noqa: BLE001 -- a trial must never stop the pipeline
                where = traceback.extract_tb(exc.__traceback__)[-1]
                rows.append({**base, "status": "failed",
                             "reason": f"{type(exc).__name__}: {exc} "
                                       f"({Path(where.filename).name}:{where.lineno})"})
                continue
        if traces is not None and ex_traces is None:
            ex_traces, ex_name = traces, tr.name
        msgs = sorted({str(w.message) for w in caught})
        rows.append({**base, "status": "ok", "reason": "", **row, "warnings": " | ".join(msgs)})
        puncts.append(p)
    frame = pd.DataFrame(rows).sort_values("index").set_index("trial")
    for q in QUANTITIES:
        if q not in frame:
            frame[q] = np.nan
    frame = frame.apply(lambda c: c.map(_flat) if c.dtype == object else c)
    cols = ["index", "liver", "status", "reason"]
    frame = frame[cols + [c for c in frame.columns if c not in cols]]
    pcols = ["trial", "liver"] + _PUNCTURE_COLUMNS
    pframe = (pd.concat(puncts, ignore_index=True)[pcols] if puncts
              else pd.DataFrame(columns=pcols))
    result = LiverAnalysis(root=root, out_dir=None if out_dir is None else Path(out_dir),
                           _trials=frame, _punctures=pframe, not_identifiable=_not_identifiable(),
                           runtime_s=0.0, settings=cfg, _example=ex_traces)
    # analysis time (without writing); frozen dataclass, set once before anyone sees it
    object.__setattr__(result, "runtime_s", time.perf_counter() - t_start)
    if out_dir is not None:
        _write(result, Path(out_dir), trials)
    return result


def _write(a: LiverAnalysis, out: Path, trials: list[Any]) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    inputs = [p for tr in trials for p in (tr.force_path, tr.displacement_path,
                                           tr.metadata.json_path if tr.metadata else None)
              if p is not None and Path(p).is_file()]
    with atomic_output_dir(out) as tmp:
        a._trials.to_csv(tmp / "trials.csv")
        a._punctures.to_csv(tmp / "punctures.csv", index=False)
        both = pd.concat([a.summary("liver"), a.summary(None)])
        both.to_csv(tmp / "summary.csv")
        a.summary_long().to_csv(tmp / "summary_long.csv", index=False)
        (tmp / "summary.md").write_text("# Liver summary (median [q25, q75])\n\n" + _summary_md(a))
        plots = {}
        for kind, fname in (("summary", "summary_boxplots.png"), ("punctures", "punctures.png"),
                            ("example", "example_trial.png")):
            try:
                fig = a.plot(kind)
            except ParameterError:
                continue
            fig.savefig(tmp / fname, dpi=110)
            plt.close(fig)
            plots[kind] = fname
        (tmp / "report.md").write_text(_report_md(a))
        ok = a._trials[a._trials["status"] == "ok"]
        doc = {
            "schema": "needle-id liver analysis v1",
            "dataset": "de Jong & Dankelman 2017, ex-vivo human liver, 18G trocar (DOI 10.1016/j.dib.2017.01.018)",
            "settings": _settings_dict(a.settings),
            "assumptions": {"cutting_width_m": a.settings.cutting_width_m,
                            "tip_angle_deg": a.settings.tip_angle_deg,
                            "K_I0": "apparent K_I0/sqrt(E') at 5 mm/s, V << V_l, E unknown",
                            "friction": "q = F_C + sigma_2 |v| at 5 mm/s only; same in both directions"},
            "not_identifiable": {p.name: p.to_dict() for p in a.not_identifiable},
            "summary": a.summary_long().to_dict(orient="records"),
            "trials": {"n": len(a._trials), "ok": len(ok),
                       "failed": {k: r["reason"] for k, r in a._trials.iterrows() if r["status"] != "ok"}},
            "plots": plots,
            "provenance": provenance(inputs),
        }
        write_json(tmp / "parameters.json", doc)


def _settings_dict(cfg: LiverSettings) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(cfg)
