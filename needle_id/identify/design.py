"""Experiment-design advice from the Fisher information of the cutting protocol.

The final fit needs the cutting force ``F_c(V)`` at every *insertion* velocity.
The cutting test determines ``F_c(V) = A (1 - (V/V_l)^m)^-2`` (``A = F_c(0)``,
proportional to ``K_I0^2``) only over its own velocity range; V_l and m are
strongly correlated there, and a faster insertion is an extrapolation.

:func:`cutting_design` takes the tested velocities, the noise of the
per-velocity means (trial scatter / sqrt(n)) and the fitted curve, and gives

* the relative standard deviations of ``A``, V_l and m and the correlation of
  V_l and m (weak: relative sd > 25 % or |corr| > 0.95) from the Fisher information ``J^T W J`` (``W`` = 1/variance of each
  mean), i.e. what the protocol can determine at best;
* the relative standard deviation of the predicted ``F_c`` at the fastest
  insertion velocity (the extrapolation the final fit relies on);
* the same after adding a cutting velocity at the fastest insertion velocity (if
  not tested yet) and at 1.5 times it, with the same number of trials, as advice.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = ["cutting_design", "design_advice_lines"]

#: A parameter with a relative standard deviation above this is "weakly determined".
WEAK_REL_SD = 0.25
#: |corr(V_l, m)| above this: only a combination of the two is determined.
MAX_CORR = 0.95


def _force(V: NDArray, A: float, vl: float, m: float) -> NDArray:
    return A / (1.0 - (np.asarray(V, float) / vl) ** m) ** 2


def _jac(V: NDArray, A: float, vl: float, m: float) -> NDArray:
    """d F / d (log A, log V_l, m)."""
    V = np.asarray(V, float)
    r = (V / vl) ** m
    F = A / (1.0 - r) ** 2
    dlnF_dr = 2.0 / (1.0 - r)
    with np.errstate(divide="ignore", invalid="ignore"):
        lnr = np.where(V > 0, np.log(np.where(V > 0, V, 1.0) / vl), 0.0)
    return np.column_stack([F, F * dlnF_dr * (-m * r), F * dlnF_dr * r * lnr])


def _summary(V: NDArray, sd: NDArray, A: float, vl: float, m: float, v_need: float) -> dict[str, Any]:
    J = _jac(V, A, vl, m) / sd[:, None]
    info = J.T @ J
    cov = np.linalg.pinv(info)
    s = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    g = _jac(np.array([v_need]), A, vl, m)[0]
    f_need = float(_force(np.array([v_need]), A, vl, m)[0])
    return dict(rel_sd_A=float(s[0]), rel_sd_V_l=float(s[1]), sd_m=float(s[2]),
                rel_sd_m=float(s[2] / abs(m)), corr_V_l_m=float(cov[1, 2] / max(s[1] * s[2], 1e-300)),
                rel_sd_F_at_fastest=float(math.sqrt(max(g @ cov @ g, 0.0)) / f_need),
                condition_number=float(np.linalg.cond(info)))


def cutting_design(velocity_m_s: Sequence[float], mean_N: Sequence[float], std_N: Sequence[float],
                   n_trials: Sequence[int], limiting_crack_speed_m_s: float, crack_exponent_m: float,
                   fastest_insertion_m_s: float) -> dict[str, Any]:
    """Fisher-information summary of the cutting protocol and of two augmented protocols.

    Parameters
    ----------
    velocity_m_s, mean_N, std_N, n_trials : sequence
        Per tested velocity: plateau velocity, mean and std of the axial cutting force, trials.
    limiting_crack_speed_m_s, crack_exponent_m : float
        The cutting fit's V_l and m (best fit, identifiable or not).
    fastest_insertion_m_s : float
        Fastest insertion velocity the final fit uses.

    Returns
    -------
    dict
        ``current``, ``add_fastest``, ``add_1p5x`` summaries and ``weak`` (names of
        weakly determined parameters of the current protocol) and ``extrapolation``.
    """
    V = np.asarray(velocity_m_s, float)
    F = np.asarray(mean_N, float)
    n = np.maximum(np.asarray(n_trials, float), 1.0)
    sd = np.asarray(std_N, float)
    fallback = float(np.nanmedian(sd / np.sqrt(n))) if np.any(np.isfinite(sd)) else 0.01 * float(F.mean())
    sdm = np.where(np.isfinite(sd) & (sd > 0), sd / np.sqrt(n), fallback)
    vl, m = float(limiting_crack_speed_m_s), float(crack_exponent_m)
    vl = vl if math.isfinite(vl) else 100.0 * max(float(V.max()), fastest_insertion_m_s)
    g = 1.0 / (1.0 - (V / vl) ** m) ** 2
    A = float(F @ g / (g @ g))
    out: dict[str, Any] = dict(velocities_mm_s=[1e3 * v for v in V], fastest_insertion_mm_s=1e3 * fastest_insertion_m_s,
                               extrapolation=bool(fastest_insertion_m_s > 1.001 * float(V.max())))
    out["current"] = _summary(V, sdm, A, vl, m, fastest_insertion_m_s)
    n_typ = float(np.median(n))
    sd_new = float(np.median(sdm))
    for key, vnew in (("add_fastest", fastest_insertion_m_s), ("add_1p5x", 1.5 * fastest_insertion_m_s)):
        if vnew >= 0.98 * vl or vnew <= 1.001 * float(V.max()):   # beyond V_l, or already tested
            out[key] = None
            continue
        out[key] = dict(velocity_mm_s=1e3 * vnew, trials=int(n_typ),
                        **_summary(np.append(V, vnew), np.append(sdm, sd_new), A, vl, m, fastest_insertion_m_s))
    c = out["current"]
    out["weak"] = [k for k, v in (("V_l", c["rel_sd_V_l"]), ("m", c["rel_sd_m"])) if v > WEAK_REL_SD]
    if abs(c["corr_V_l_m"]) > MAX_CORR:
        out["weak"] = sorted(set(out["weak"]) | {"V_l", "m"}, key=["V_l", "m"].index)
    return out


def design_advice_lines(d: dict[str, Any]) -> list[str]:
    """Human-readable advice from :func:`cutting_design`."""
    c = d["current"]
    vs = d["velocities_mm_s"]
    lines = [f"Cutting protocol {min(vs):.3g}-{max(vs):.3g} mm/s ({len(vs)} velocities): best-case relative "
             f"sd from its Fisher information: F_c(0) {100 * c['rel_sd_A']:.2g} %, V_l {100 * c['rel_sd_V_l']:.2g} %, "
             f"m {100 * c['rel_sd_m']:.2g} % (corr(V_l, m) = {c['corr_V_l_m']:.2f}); F_c at the fastest insertion "
             f"({d['fastest_insertion_mm_s']:.3g} mm/s) {100 * c['rel_sd_F_at_fastest']:.2g} %"
             + (" (extrapolated beyond the tested range)" if d["extrapolation"] else "") + "."]
    if d["weak"]:
        lines.append(f"Weakly determined (relative sd > {100 * WEAK_REL_SD:.0f} % or |corr(V_l, m)| > "
                     f"{MAX_CORR:g}): {', '.join(d['weak'])}; the model's F_c(V) is trustworthy only over the "
                     "tested velocities.")
    for key in ("add_fastest", "add_1p5x"):
        a = d.get(key)
        if a:
            lines.append(f"Adding cutting trials at {a['velocity_mm_s']:.3g} mm/s ({a['trials']} trials) would give "
                         f"V_l {100 * a['rel_sd_V_l']:.2g} %, m {100 * a['rel_sd_m']:.2g} %, F_c at the fastest "
                         f"insertion {100 * a['rel_sd_F_at_fastest']:.2g} %: on the virtual rig add "
                         f"{a['velocity_mm_s']:.3g} to `velocities_mm_s` of `[protocol.cutting]` in the truth "
                         "file (`needle-id dataset synth --truth`); on a real rig record the trials and list "
                         "them in the manifest as `kind = \"cutting\"` experiments with `velocity_mm_s` (every "
                         "cutting experiment of the dataset is fitted).")
    return lines
