"""The plain-language paragraph at the top of the diagnosis, with the numbers."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .attribution import Attribution
from .localise import rms, slice_stats
from .structure import ResidualStructure

__all__ = ["plain_summary"]


def _mm(x: float) -> str:
    return f"{1e3 * x:.2f} mm"


def _where(table: pd.DataFrame) -> list[str]:
    out = []
    rot = slice_stats(table, "after_rotation")
    after = rot[rot["slice"].str.contains("after")]
    ref = rot[rot["slice"].isin(["no rotation", "before 1st rotation"])]
    if len(after) and len(ref):
        df = table[(table["repeat"] == -1)]
        from .table import distance_after_rotation

        a = np.array([np.isfinite(distance_after_rotation(np.array([d]), r)[0]) if r else False
                      for d, r in zip(df["depth_m"], df["rotation_depths_m"])])
        ga = df[a]
        b, fl = float(ga["residual_m"].mean()), rms(ga["sigma_m"])
        b0 = float(df[~a]["residual_m"].mean())
        if not (fl > 0):             # single repeats (or none after rotations): no noise floor to compare with
            out.append(f"after rotations the residual bias is {_mm(b)} against {_mm(b0)} elsewhere "
                       "(no repeat spread there to judge it by)")
        elif abs(b - b0) > 0.5 * fl:
            word = "exceeds" if b - b0 > 0 else "falls short of"
            out.append(f"after rotations the measured deflection {word} the model by {_mm(abs(b - b0))} more than "
                       f"elsewhere ({abs(b - b0) / fl:.1f}x the repeat spread there)")
        else:
            out.append(f"the residual after rotations is no larger than elsewhere (bias {_mm(b)} vs {_mm(b0)})")
    dw = slice_stats(table, "depth_window", window_m=0.02)
    dw = dw[dw["n"] >= 5]
    if len(dw) >= 3:
        r0, r1 = float(dw["rmse_m"].iloc[0]), float(dw["rmse_m"].iloc[-1])
        f0, f1 = float(dw["noise_floor_m"].iloc[0]), float(dw["noise_floor_m"].iloc[-1])
        if r1 > 1.5 * r0 and r1 / max(f1, 1e-12) > r0 / max(f0, 1e-12):
            out.append(f"the misfit grows with depth (RMSE {_mm(r0)} in {dw['slice'].iloc[0]} to {_mm(r1)} in "
                       f"{dw['slice'].iloc[-1]}), faster than the repeat spread")
        elif r1 > 1.5 * r0:
            out.append(f"the misfit grows with depth ({_mm(r0)} to {_mm(r1)}) about as the repeat spread does")
        else:
            out.append("the misfit does not grow with depth")
    return out


def plain_summary(table: pd.DataFrame, gaps: pd.DataFrame, structure: ResidualStructure,
                  forces: pd.DataFrame, submodels: pd.DataFrame, att: Attribution | None,
                  att_message: str = "") -> str:
    """One paragraph: size of the gap against the noise floor, where it lies, what it follows, what explains it."""
    s = []
    val = gaps[gaps["role"] == "validation"]
    use = val if len(val) else gaps
    which = "held-out" if len(val) else "calibration (no held-out insertions)"
    sub = table[(table["repeat"] == -1) & table["condition"].isin(use["condition"])]
    r, fl = rms(sub["residual_m"]), rms(sub["sigma_m"])
    ratio = r / fl if fl > 0 else float("inf")
    n_bad = int(use["is_gap"].sum())
    if ratio > 1:
        tail = "."
    elif n_bad:
        tail = (f": inside the noise floor pooled over conditions, but {n_bad} of {len(use)} exceed their own "
                "repeat spread.")
    else:
        tail = ": inside the noise floor in every condition, so there is no gap to explain."
    s.append(f"On the {which} insertions the model misses the measured tip deflection by {_mm(r)} RMS against a "
             f"repeat spread of {_mm(fl)} ({ratio:.1f}x the noise floor){tail}")
    bad = gaps[gaps["is_gap"]].sort_values("ratio", ascending=False)
    if len(bad):
        s.append("Conditions beyond their repeat spread: " + ", ".join(
            f"{n} ({_mm(g)} beyond the noise, {q:.1f}x, {rl})" for n, g, q, rl in
            zip(bad["condition"], bad["gap_beyond_noise_m"], bad["ratio"], bad["role"])) + ".")
    s += [w[0].upper() + w[1:] + "." for w in _where(table)]
    vc = structure.velocity_correlation
    if np.isfinite(vc["r"]):
        s.append(("The per-condition bias follows the insertion velocity" if vc["p"] < 0.05 else
                  "The per-condition bias is independent of velocity") + f" (r = {vc['r']:.2f}, p = {vc['p']:.2g}).")
    pk = structure.ccf_peak.get("bevel_sign", {})
    s.append(("Residuals are white (no structure left). " if structure.white else
              f"Residuals are correlated along depth ({100 * structure.fraction_outside:.0f} % of lags outside the "
              "whiteness band: a smooth, systematic misfit or smooth repeat-to-repeat scatter)")
             + (f"; they correlate with the bevel orientation (ccf {pk['ccf']:.2f}, band {pk['band']:.2f})."
                if pk.get("significant") else "."))
    if len(forces):
        f = forces.groupby("stream").agg(rmse=("rmse", lambda x: rms(np.asarray(x))),
                                         floor=("noise_floor", lambda x: rms(np.asarray(x))))
        unit = {"Fx_N": "N", "Fy_N": "N", "Mz_Nm": "N m"}
        parts = [f"{k.split('_')[0]} {v.rmse:.3g} {unit.get(k, '')} ({v.rmse / v.floor:.1f}x its repeat spread)"
                 for k, v in f.iterrows() if v.floor > 0]
        s.append("Base forces: RMSE " + ", ".join(parts) + ".")
    for _, row in submodels.iterrows():
        if "SLS fits better" in str(row["note"]) and "beyond KV" in str(row["note"]):
            s.append(f"Sub-models: {row['note'].split(' ->')[0]} (KV {row['rmse']:.3g} N vs {row['alternative']}): "
                     "the relaxation stage's Kelvin-Voigt model is the one that fails there.")
    if att is None:
        s.append(att_message or "No attribution was run.")
    elif att.best_single:
        st = att.stats[att.best_single]
        txt = (f"Of the catalogue, {att.best_single} explains the gap best: it closes {100 * st['gap_closed']:.0f} % "
               f"of the held-out gap beyond the noise (p = {st['p']:.2g} against the repeats' noise, calibration "
               f"and held-out evidence combined; dBIC = {st['delta_bic']:.1f})")
        if att.tied:
            txt += (f"; but the data cannot tell it apart from {', '.join(att.tied)}: "
                    f"{' and '.join(att.tied)} also explain{'s' if len(att.tied) == 1 else ''} the gap significantly, "
                    f"and {att.best_single} neither fits nor predicts significantly better")
            for dz in att.designs:
                b = dz.best
                txt += (f"; {b.repeats} insertions of {b.condition.label} would tell {dz.other} from it if one of "
                        f"the two is the truth (the fits differ there by up to {_mm(b.max_difference_m)}, "
                        f"{b.noncentrality:.2g} noise units per held-out insertion; optimistic for a truth of another "
                        f"form" + ("; the noise there is extrapolated: run a pilot of 2-3 insertions first"
                                   if b.extrapolated else "") + ")" if b is not None else
                        f"; no condition of the menu tells {dz.other} from it within {dz.max_repeats} insertions")
        if att.best_pair:
            txt += f"; adding a second effect, {att.best_pair}, closes {100 * att.stats[att.best_pair]['gap_closed']:.0f} % of what is left"
        s.append(txt + ".")
    else:
        s.append("Not explained by the catalogue: no implemented candidate closes a significant part of the held-out "
                 "gap" + (" (there is none beyond the noise floor)" if att.heldout_gap_m <= 0 else
                          f" ({_mm(att.heldout_gap_m)} beyond the noise floor)") + ".")
    return " ".join(s)
