"""Force-side sim-to-real diagnosis of the liver recordings (issue 11, section 5).

The base model of needle-id predicts the axial force of a constant-velocity
insertion as ``F = F_c + q L`` (a constant cutting force at the one speed,
friction per unit inserted length q identified where the needle only slides:
here the retraction), the retraction as ``-F = q L`` and a hold as constant
(Kelvin-Voigt path springs have no memory; the force only steps at slips).
Per trial and phase this module fits the base form and each candidate
extension on the same binned data and reports the gap before and after:

insertion (steady, between punctures, 1 mm depth bins of ``F - q L``)
    ``base``: ``F_c`` only; ``rising``: ``F_c + k L`` (a cutting force rising
    with depth, or -- indistinguishably -- friction while inserting ``k`` above
    the retraction friction).
retraction (steady, 1 mm depth bins of ``-F``)
    ``base``: ``q L`` through the origin; ``intercept``: ``f_0 + q L``.
hold (0.05 s bins)
    ``kv``: constant plus slips; ``sls``: one exponential; ``prony2``: two.

Each comparison is made twice: in-sample (RMSE, BIC) and *held out* -- fitted
on one half of the phase and predicted on the other (insertion: shallow half to
deep half; retraction: deep half to shallow half; hold: first half to second
half), so an extension that only adds freedom does not win.  The floor is the
RMSE left by a running median over about 11 bins of the data themselves
(small-scale tissue heterogeneity and noise that no smooth model captures).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from .trial import _fit_hold

__all__ = ["diagnose_trial_forces", "force_diagnosis_markdown", "FORCE_DIAGNOSIS_COLUMNS"]

#: columns added to a trial's row (``diag_`` prefix keeps them apart from the summary quantities)
FORCE_DIAGNOSIS_COLUMNS = (
    "diag_floor_ins_N", "diag_ins_base_rmse_N", "diag_ins_rising_rmse_N", "diag_ins_rising_k_N_m",
    "diag_ins_dbic", "diag_ins_base_ho_N", "diag_ins_rising_ho_N",
    "diag_floor_ret_N", "diag_ret_base_rmse_N", "diag_ret_intercept_rmse_N", "diag_ret_dbic",
    "diag_ret_base_ho_N", "diag_ret_intercept_ho_N",
    "diag_floor_hold_N", "diag_hold_kv_rmse_N", "diag_hold_sls_rmse_N", "diag_hold_prony2_rmse_N",
    "diag_hold_kv_ho_N", "diag_hold_sls_ho_N", "diag_hold_prony2_ho_N", "diag_hold_sls_tau_first_half_s",
)


def _depth_bins(L: np.ndarray, y: np.ndarray, width: float = 1e-3, min_count: int = 20
                ) -> tuple[np.ndarray, np.ndarray]:
    k = np.floor(L / width).astype(int)
    out_l, out_y = [], []
    for b in np.unique(k):
        m = k == b
        if m.sum() >= min_count:
            out_l.append(L[m].mean())
            out_y.append(y[m].mean())
    return np.array(out_l), np.array(out_y)


def _floor(y: np.ndarray, half: int = 5) -> float:
    """RMSE of ``y`` about its running median over ``2 half + 1`` bins."""
    if y.size < 2 * half + 3:
        return math.nan
    med = np.array([np.median(y[max(0, i - half):i + half + 1]) for i in range(y.size)])
    return float(np.sqrt(np.mean((y - med) ** 2)))


def _rmse(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r ** 2))) if r.size else math.nan


def _bic(r: np.ndarray, p: int) -> float:
    n = r.size
    return float(n * math.log(max(np.mean(r ** 2), 1e-300)) + p * math.log(n))


def _lines(x: np.ndarray, y: np.ndarray, through_origin: bool) -> tuple[float, float]:
    """Least-squares ``y = a + b x`` (``a = 0`` through the origin)."""
    if through_origin:
        return 0.0, float(np.dot(x, y) / np.dot(x, x))
    b, a = np.polyfit(x, y, 1)
    return float(a), float(b)


def _insertion(tr: dict[str, Any]) -> dict[str, float]:
    ti, Li, fcut, steady, between = tr["ins"]
    Lb, yb = _depth_bins(Li[between], fcut[between])
    if Lb.size < 8:
        return {}
    r0 = yb - yb.mean()
    a1, k = _lines(Lb, yb, False)
    r1 = yb - (a1 + k * Lb)
    sh = Lb <= np.median(Lb)
    ho0 = yb[~sh] - yb[sh].mean()
    a, b = _lines(Lb[sh], yb[sh], False)
    ho1 = yb[~sh] - (a + b * Lb[~sh])
    return {"diag_floor_ins_N": _floor(yb), "diag_ins_base_rmse_N": _rmse(r0),
            "diag_ins_rising_rmse_N": _rmse(r1), "diag_ins_rising_k_N_m": k,
            "diag_ins_dbic": _bic(r1, 2) - _bic(r0, 1),
            "diag_ins_base_ho_N": _rmse(ho0), "diag_ins_rising_ho_N": _rmse(ho1)}


def _retraction(tr: dict[str, Any]) -> dict[str, float]:
    t, L, f, ph = tr["t"], tr["L"], tr["f"], tr["phases"]
    t0, t1 = tr["keep_ret"]
    rs = ph.retraction.slice
    m = (t[rs] >= t0) & (t[rs] <= t1) & (L[rs] > 0)
    Lb, yb = _depth_bins(L[rs][m], -f[rs][m])
    if Lb.size < 8:
        return {}
    _, q0 = _lines(Lb, yb, True)
    a1, q1 = _lines(Lb, yb, False)
    r0, r1 = yb - q0 * Lb, yb - (a1 + q1 * Lb)
    deep = Lb > np.median(Lb)
    _, qd = _lines(Lb[deep], yb[deep], True)
    ad, bd = _lines(Lb[deep], yb[deep], False)
    return {"diag_floor_ret_N": _floor(yb), "diag_ret_base_rmse_N": _rmse(r0),
            "diag_ret_intercept_rmse_N": _rmse(r1), "diag_ret_dbic": _bic(r1, 2) - _bic(r0, 1),
            "diag_ret_base_ho_N": _rmse(yb[~deep] - qd * Lb[~deep]),
            "diag_ret_intercept_ho_N": _rmse(yb[~deep] - (ad + bd * Lb[~deep]))}


def _hold(tr: dict[str, Any]) -> dict[str, float]:
    tb, fb, m_kv, m_sls, m_p2, steps = tr["hold"]
    tb = tb - tb[0]
    out = {"diag_floor_hold_N": _floor(fb), "diag_hold_kv_rmse_N": _rmse(fb - m_kv),
           "diag_hold_sls_rmse_N": _rmse(fb - m_sls), "diag_hold_prony2_rmse_N": _rmse(fb - m_p2)}
    half = tb <= 0.5 * tb[-1]
    if half.sum() < 50:
        return out
    st = [s for s in steps if s <= 0.5 * tb[-1]]
    late_steps = [s for s in steps if s > 0.5 * tb[-1]]
    keep = ~half
    if late_steps:          # slips in the second half are not predictable: score up to the first one
        keep &= tb < min(late_steps)
    for name, n_exp in (("kv", 0), ("sls", 1), ("prony2", 2)):
        try:
            p, _ = _fit_hold(tb[half], fb[half], st, n_exp)
        except (ValueError, np.linalg.LinAlgError):
            continue
        pred = np.full(tb.size, p[0])
        for i in range(n_exp):
            pred += p[1 + 2 * i] * np.exp(-tb / p[2 + 2 * i])
        for j, s in enumerate(st):
            pred += p[1 + 2 * n_exp + j] * (tb >= s)
        out[f"diag_hold_{name}_ho_N"] = _rmse((fb - pred)[keep])
        if n_exp == 1:
            out["diag_hold_sls_tau_first_half_s"] = float(p[2])
    return out


def diagnose_trial_forces(traces: dict[str, Any]) -> dict[str, float]:
    """Force-side diagnosis of one trial from its analysis traces (``analyse_liver_trial``)."""
    out: dict[str, float] = {c: math.nan for c in FORCE_DIAGNOSIS_COLUMNS}
    for part in (_insertion, _retraction, _hold):
        out.update(part(traces))
    return out


def _med(s: pd.Series) -> float:
    s = pd.to_numeric(s, errors="coerce").dropna()
    return float(s.median()) if len(s) else math.nan


def _closed(before: pd.Series, after: pd.Series, floor: pd.Series) -> float:
    """Share of the median gap above the median floor that the extension closes [%]."""
    b, a, f = _med(before), _med(after), _med(floor)
    return 100.0 * (b - a) / (b - f) if b > f else math.nan


def force_diagnosis_markdown(ok: pd.DataFrame) -> list[str]:
    """The report section: gap before and after per phase, what wins, what the data cannot decide."""
    if "diag_ins_base_rmse_N" not in ok or not len(ok):
        return []
    f = lambda x, d=3: "-" if not math.isfinite(x) else f"{x:.{d}g}"   # noqa: E731
    n = len(ok)
    ins_win = int((pd.to_numeric(ok["diag_ins_dbic"], errors="coerce") < -10).sum())
    ins_ho = int((ok["diag_ins_rising_ho_N"] < ok["diag_ins_base_ho_N"]).sum())
    ret_win = int((pd.to_numeric(ok["diag_ret_dbic"], errors="coerce") < -10).sum())
    ret_ho = int((ok["diag_ret_intercept_ho_N"] < ok["diag_ret_base_ho_N"]).sum())
    h_sls = int((ok["diag_hold_sls_ho_N"] < ok["diag_hold_kv_ho_N"]).sum())
    h_sls_in = int((ok["diag_hold_sls_rmse_N"] < ok["diag_hold_kv_rmse_N"]).sum())
    h_p2 = int((ok["diag_hold_prony2_ho_N"] < ok["diag_hold_sls_ho_N"]).sum())
    h_p2_in = int((ok["diag_hold_prony2_rmse_N"] < ok["diag_hold_sls_rmse_N"]).sum())
    c_ins = _closed(ok["diag_ins_base_rmse_N"], ok["diag_ins_rising_rmse_N"], ok["diag_floor_ins_N"])
    c_ins_ho = _closed(ok["diag_ins_base_ho_N"], ok["diag_ins_rising_ho_N"], ok["diag_floor_ins_N"])
    c_ret = _closed(ok["diag_ret_base_rmse_N"], ok["diag_ret_intercept_rmse_N"], ok["diag_floor_ret_N"])
    c_ret_ho = _closed(ok["diag_ret_base_ho_N"], ok["diag_ret_intercept_ho_N"], ok["diag_floor_ret_N"])
    c_h = _closed(ok["diag_hold_kv_rmse_N"], ok["diag_hold_sls_rmse_N"], ok["diag_floor_hold_N"])
    c_h_ho = _closed(ok["diag_hold_kv_ho_N"], ok["diag_hold_sls_ho_N"], ok["diag_floor_hold_N"])
    rows = [
        ("insertion, base F_c + q_ret L", "diag_ins_base_rmse_N", "diag_ins_base_ho_N", "diag_floor_ins_N"),
        ("insertion, + rising k L", "diag_ins_rising_rmse_N", "diag_ins_rising_ho_N", "diag_floor_ins_N"),
        ("retraction, base q L", "diag_ret_base_rmse_N", "diag_ret_base_ho_N", "diag_floor_ret_N"),
        ("retraction, + intercept f_0", "diag_ret_intercept_rmse_N", "diag_ret_intercept_ho_N", "diag_floor_ret_N"),
        ("hold, Kelvin-Voigt (constant + slips)", "diag_hold_kv_rmse_N", "diag_hold_kv_ho_N", "diag_floor_hold_N"),
        ("hold, SLS (one exponential)", "diag_hold_sls_rmse_N", "diag_hold_sls_ho_N", "diag_floor_hold_N"),
        ("hold, 2-term Prony", "diag_hold_prony2_rmse_N", "diag_hold_prony2_ho_N", "diag_floor_hold_N"),
    ]
    lines = ["## Force-side diagnosis (issue 11): which extension explains which phase", "",
             ("Per trial, the base model's form and each extension are fitted to the same binned data; "
              "'held out' fits one half of the phase and predicts the other (insertion: shallow to deep; "
              "retraction: deep to shallow; hold: first to second half). Floor: RMSE about a running "
              f"median of the data (heterogeneity and noise no smooth model captures). Medians over {n} trials."),
             "", "| phase, model | RMSE in-sample [N] | RMSE held out [N] | floor [N] |", "|---|---|---|---|"]
    for label, a, b, c in rows:
        lines.append(f"| {label} | {f(_med(ok[a]))} | {f(_med(ok[b]))} | {f(_med(ok[c]))} |")
    lines += ["",
              (f"- **Insertion**: a force rising with depth, k = {f(_med(ok['diag_ins_rising_k_N_m']))} N/m "
               f"(median), wins by BIC (< -10) in {ins_win}/{n} trials and closes {f(c_ins, 2)} % of the "
               f"in-sample gap above the floor; fitted on the shallow half it predicts the deep half better "
               f"in {ins_ho}/{n} trials and closes {f(c_ins_ho, 2)} % of the held-out gap"
               + (": the trend is real within a trial but does not extrapolate reliably over depth (layers "
                  "and vessels change the force at the scale of half the insertion)." if ins_ho < 0.75 * n
                  else ".")),
              (f"- **Retraction**: the intercept f_0 (median {f(_med(ok['friction_offset_N']))} N) wins by "
               f"BIC in {ret_win}/{n} trials, closes {f(c_ret, 2)} % of the in-sample gap, and, fitted on the "
               f"deep half, predicts the shallow half better in {ret_ho}/{n} ({f(c_ret_ho, 2)} % of the "
               "held-out gap)."),
              (f"- **Hold**: SLS beats Kelvin-Voigt in-sample in {h_sls_in}/{n} trials ({f(c_h, 2)} % of the "
               f"gap closed); fitted on the first half of the hold it predicts the second half better in "
               f"{h_sls}/{n} ({f(c_h_ho, 2)} % of the held-out gap). A second exponential improves on SLS "
               f"in-sample in {h_p2_in}/{n} and held out in {h_p2}/{n}. SLS tau: median "
               f"{f(_med(ok['sls_tau_s']))} s over the whole hold, {f(_med(ok['diag_hold_sls_tau_first_half_s']))} s "
               "over its first half. "
               + ("So the catalogue's `sls_springs` (one relaxation time) explains the holds and "
                  "extrapolates within them." if h_sls >= 0.75 * n
                  else "So the catalogue's `sls_springs` (one relaxation time) is the class that explains the "
                       "holds in-sample, but extrapolated from the first half it beats a constant in only "
                       f"{h_sls}/{n} trials and two exponentials do not do better ({h_p2}/{n}): the second "
                       "half of a hold is nearly flat (slow creep and slips), so the held-out test separates "
                       "the relaxation laws only weakly.")),
              "",
              "What the recordings cannot decide (axial force only, one speed, no deflection):",
              ("- whether the depth-rising part is cutting (tip) force or friction that is higher while "
               "inserting than while retracting: both are linear in the inserted length; a second insertion "
               "into the same track, or a tip force sensor, would separate them;"),
              ("- the cause of the intercept f_0 (entry drag, sensor hysteresis after the hold, or an offset "
               "of the effective inserted length): it is a constant in every phase; the insertion cannot see "
               "it at all (it merges with F_c);"),
              ("- whether the hold relaxation sits in the shaft friction (interface) or in the tissue at the "
               "tip, and the lateral SLS parameters of the path springs (sls_tau_s, sls_ratio) that a "
               "deflection recording would need: the axial force does not load the lateral springs;"),
              ("- the velocity dependence of friction and cutting (Coulomb vs viscous split, V_l, m): one "
               "speed."),
              ""]
    return lines
