"""Every data stream, not only tip deflection: residual tables of the base model.

* :func:`deflection_residuals` -- the residual table of tip deflection (mean
  curves and every repeat) for a model at given values;
* :func:`force_residuals` -- base force and torque (Fx, Fy, Mz) per condition,
  measured mean over repeats against the same simulations;
* :func:`submodel_summary` -- the sub-model fits of the earlier stages
  (friction, cutting, relaxation: Kelvin-Voigt against SLS), read from the
  stored stage results.
"""

from __future__ import annotations

import warnings
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from ..identify.problem import DeflectionMeasurement
from .localise import rms
from .model_adapter import ExtendedModel
from .table import make_residual_table

__all__ = ["deflection_residuals", "force_residuals", "submodel_summary"]

_FORCES = (("Fx_N", "N"), ("Fy_N", "N"), ("Mz_Nm", "N m"))


def deflection_residuals(model: ExtendedModel, values: Sequence[float], eff_values: Mapping[str, float],
                         measurements: Sequence[DeflectionMeasurement], roles: Mapping[str, str],
                         repeats: bool = True) -> pd.DataFrame:
    """Residual table of ``model`` at ``values`` (one simulation per condition)."""
    rows = []
    for m in measurements:
        c = m.condition
        sim = model.predict(values, eff_values, c, m.depth_m)
        curves = [(-1, m.deflection_m)] + (list(enumerate(m.repeats_m)) if repeats and m.n_repeats > 1 else [])
        for k, w in curves:
            rows.append(pd.DataFrame(dict(condition=c.name, role=roles[c.name], depth_m=m.depth_m, measured_m=w,
                                          simulated_m=sim, sigma_m=m.std_m, velocity_m_s=c.velocity_m_s,
                                          rotation_depths_m=[tuple(c.rotation_depths_m)] * m.depth_m.size,
                                          template=c.template, repeat=k)))
    return make_residual_table(pd.concat(rows, ignore_index=True))


def force_residuals(dataset: Any, model: ExtendedModel, values: Sequence[float],
                    measurements: Sequence[DeflectionMeasurement], roles: Mapping[str, str]) -> pd.DataFrame:
    """RMSE, bias, repeat spread and measured range of Fx, Fy, Mz per condition.

    Uses the simulations cached in ``model`` (no extra simulator call for the
    conditions already predicted) and the raw robot/force files of ``dataset``.
    """
    from ..pipeline.insertions import condition_of
    from ..reports.validation import measured_forces

    by_cond: dict[str, list] = {}
    for exp in dataset.experiments(kind="insertion"):
        by_cond.setdefault(condition_of(exp).name, []).append(exp)
    rows = []
    for m in measurements:
        c = m.condition
        grid = np.arange(2e-3, c.depth_m - 1e-3, 1e-3)
        rec = [measured_forces(e, grid) for e in by_cond.get(c.name, [])]
        if not rec:
            continue
        sim = model.simulate(values, {}, c)
        adv = np.concatenate([[True], np.diff(sim.depth_m) > 0])
        for col, unit in _FORCES:
            arr = np.array([r[col] for r in rec])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(arr, axis=0)
                spread = np.nanstd(arr, axis=0, ddof=1) if len(rec) > 1 else np.zeros_like(mean)
            simv = np.interp(grid, sim.depth_m[adv], getattr(sim, col)[adv])
            ok = np.isfinite(mean)
            res = mean[ok] - simv[ok]
            rng = float(np.ptp(mean[ok])) if ok.any() else float("nan")
            fl = rms(np.nan_to_num(spread[ok]))
            rows.append(dict(stream=col, unit=unit, condition=c.name, role=roles[c.name], n=int(ok.sum()),
                             rmse=rms(res), bias=float(res.mean()) if res.size else float("nan"),
                             noise_floor=fl, measured_range=rng,
                             relative_rmse=rms(res) / rng if rng > 0 else float("nan")))
    return pd.DataFrame(rows)


def submodel_summary(stages: Mapping[str, Any]) -> pd.DataFrame:
    """One row per sub-model fit of the earlier stages: RMSE and the competing form where there is one."""
    rows = []
    fr = stages.get("friction")
    if fr:
        rows.append(dict(stream="friction (LuGre)", rmse=fr.get("rmse_N"), unit="N", alternative="",
                         note="fit of the friction test"))
    cu = stages.get("cutting")
    if cu:
        rows.append(dict(stream="cutting (fracture model)", rmse=cu.get("rmse_N"), unit="N", alternative="",
                         note=f"E from {cu.get('E_source', '?')}"))
    rl = stages.get("relaxation")
    if rl and rl.get("kv_rmse_N"):
        kv, sls = np.asarray(rl["kv_rmse_N"], float), np.asarray(rl["sls_rmse_N"], float)
        wins = int(np.sum(sls < kv))
        rows.append(dict(stream="relaxation (Kelvin-Voigt)", rmse=rms(kv), unit="N",
                         alternative=f"SLS {rms(sls):.3g} N",
                         note=f"SLS fits better in {wins}/{kv.size} relaxation tests"
                              + (" -> viscoelasticity beyond KV (pending effect sls_springs)" if wins > kv.size / 2
                                 else "")))
    return pd.DataFrame(rows)
