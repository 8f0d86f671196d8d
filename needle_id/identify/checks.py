"""Does the fitted model explain the data? Held-out misfit against the repeat spread.

For each condition the RMSE of the simulated against the mean measured
deflection (over depth) is compared with the repeat spread, the RMS over depth
of the standard deviation of the repeats, floored by the spread pooled over
all conditions in relative terms (:func:`pooled_spread_mm`: 2-3 repeats alone
can agree by chance). A correct model with well-determined
parameters stays well inside the spread; a ratio above ``factor`` (1.5) is
reported loudly, naming the conditions, with a pointer to ``needle-id diagnose``.
The flag is on the cutting-law prediction (what a user gets for a new insertion);
where the validation stage also simulated the condition with its own measured
cutting force (:mod:`~needle_id.identify.heldout_forces`), the message gives that
RMSE too: a condition explained with its own force but not with the law points at
the cutting law (or that condition's trials), not at the tissue model.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["repeat_spread_mm", "pooled_spread_mm", "misfit_flags", "misfit_message", "collect_warnings", "MISFIT_FACTOR"]

#: Held-out RMSE above this multiple of the repeat spread is a misfit.
MISFIT_FACTOR = 1.5


def repeat_spread_mm(std_m: Sequence[float]) -> float:
    """RMS over depth of the repeat standard deviation [mm] (NaN for a single repeat)."""
    s = np.asarray(std_m, float)
    return float(1e3 * np.sqrt(np.mean(s**2))) if s.size and np.any(s > 0) else math.nan


def pooled_spread_mm(measurements: Sequence[Any]) -> dict[str, float]:
    """Repeat spread per condition, pooled over conditions in relative terms.

    The standard deviation of 2-3 repeats is a very noisy estimate of the trial
    scatter (a pair can agree by chance). The relative spread (spread / RMS of the
    mean curve) is pooled over all conditions with weights ``n_c - 1``, and each
    condition gets ``max(own spread, pooled relative spread x its RMS deflection)``.
    """
    own, scale, dof = {}, {}, {}
    for m in measurements:
        name = m.condition.name
        own[name] = repeat_spread_mm(m.std_m)
        scale[name] = float(1e3 * np.sqrt(np.mean(np.asarray(m.deflection_m, float) ** 2)))
        dof[name] = max(int(m.n_repeats) - 1, 0)
    num = sum(dof[k] * (own[k] / scale[k]) ** 2 for k in own if dof[k] and scale[k] > 0 and math.isfinite(own[k]))
    den = sum(dof[k] for k in own if dof[k] and scale[k] > 0 and math.isfinite(own[k]))
    rel = math.sqrt(num / den) if den else math.nan
    return {k: (max(own[k], rel * scale[k]) if math.isfinite(rel) else own[k]) for k in own}


def misfit_flags(rows: Sequence[Mapping[str, Any]], spread_mm: Mapping[str, float], *,
                 factor: float = MISFIT_FACTOR, role: str | None = "validation") -> list[dict[str, Any]]:
    """Conditions whose RMSE exceeds ``factor`` x their repeat spread.

    Parameters
    ----------
    rows : sequence of mapping
        Table III records (``condition``, ``role``, ``RMSE [mm]``).
    spread_mm : mapping
        Repeat spread per condition name (:func:`repeat_spread_mm`).
    factor : float
        Threshold ratio.
    role : str or None
        Only rows with this role (``None``: all).
    """
    out = []
    for r in rows:
        if role is not None and r.get("role") != role:
            continue
        s = spread_mm.get(r["condition"])
        s = math.nan if s is None else float(s)
        rmse = float(r["RMSE [mm]"])
        if math.isfinite(s) and s > 0 and rmse > factor * s:
            out.append(dict(condition=r["condition"], role=r.get("role"), rmse_mm=rmse, spread_mm=s,
                            ratio=rmse / s))
    return out


def misfit_message(flags: Sequence[Mapping[str, Any]], factor: float = MISFIT_FACTOR) -> str:
    """One loud paragraph for the report and the terminal ("" when there is nothing to say)."""
    if not flags:
        return ""
    def own(f: Mapping[str, Any]) -> str:
        r = f.get("rmse_measured_force_mm")
        return "" if r is None else (f"; {r:.3g} mm = {r / f['spread_mm']:.2g} x with its own measured cutting "
                                     "force")
    items = ", ".join(f"{f['condition']} (RMSE {f['rmse_mm']:.3g} mm = {f['ratio']:.2g} x spread "
                      f"{f['spread_mm']:.3g} mm{own(f)})" for f in flags)
    return (f"the fitted model does not explain {len(flags)} held-out condition(s): {items}; "
            f"threshold {factor:g} x the repeat spread. The parameters may be biased or the model may miss "
            "physics of this tissue: run `needle-id diagnose DATASET` and inspect "
            "deflection_conditions.png before using these numbers.")


def collect_warnings(final_fit: Any, validation: Any, cutting: Any = None) -> list[str]:
    """Every loud message of a ``needle-id fit`` run, from the stage results (report + terminal).

    Stage results may be mappings or typed results with ``to_dict``. Fits on a bound, open or wide intervals, parameters the cutting protocol cannot
    determine (with the design advice), and held-out conditions the model does not explain.
    """
    def plain(x: Any) -> dict[str, Any] | None:
        if x is None:
            return None
        d = x.to_dict() if hasattr(x, "to_dict") else dict(x)
        return {**d, **(d.get("extra") or {})}       # FinalFitResult keeps issue-9 keys in ``extra``
    final_fit, validation, cutting = plain(final_fit), plain(validation), plain(cutting)
    out: list[str] = []
    if final_fit:
        out += [f"final fit: {w}" for w in final_fit.get("final_fit_warnings", [])]
    if cutting:
        bad = [k for k, e in (cutting.get("estimates") or {}).items() if not e.get("identifiable", True)]
        if bad:
            out.append(f"cutting: not identifiable from the tested velocities: {', '.join(bad)} "
                       "(the final fit uses the best-fit curve; its uncertainty is propagated)")
    des = (final_fit or {}).get("design") or {}
    if des.get("weak") or des.get("extrapolation"):
        out += [f"experiment design: {a}" for a in final_fit.get("design_advice", [])]
    if final_fit and validation and validation.get("table3"):
        flags = misfit_flags(validation["table3"], final_fit.get("repeat_spread_mm") or {})
        own = {r["condition"]: r.get("rmse_measured_force_mm") for r in validation.get("heldout_measured_force") or []}
        flags = [dict(f, rmse_measured_force_mm=own.get(f["condition"])) for f in flags]
        msg = misfit_message(flags)
        if msg:
            out.append(msg)
    return out
