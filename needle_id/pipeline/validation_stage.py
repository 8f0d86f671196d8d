"""Validation stage of ``needle-id fit``: Tables III and IV and the base forces (Fig. 8a)."""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Callable

import numpy as np
import pandas as pd

from ..data import Dataset
from ..params import LuGreParams, TissueParams
from .config import PipelineConfig
from .runner import StageContext

__all__ = ["validation_stage", "measured_forces"]

_FORCES = (("Fx_N", "axial force", "N"), ("Fy_N", "lateral force", "N"), ("Mz_Nm", "in-plane torque", "N m"))


def measured_forces(exp, grid_m: np.ndarray) -> dict[str, np.ndarray]:
    """Base force/torque of one insertion against tip depth (advancing part), on ``grid_m``."""
    robot, ft = exp.load_robot(), exp.load_ft()
    t = robot["time_s"].to_numpy(float)
    x = 1e-3 * robot["position_mm"].to_numpy(float)
    end = int(np.argmax(x >= x.max() - 2e-4)) + 1
    adv = np.zeros(x.size, bool)
    adv[:end] = True
    adv &= np.concatenate([[False], np.diff(x) > 0])
    out = {}
    for col, _, _ in _FORCES:
        f = np.interp(t, ft["time_s"].to_numpy(float), ft[col].to_numpy(float))
        out[col] = np.interp(grid_m, x[adv], f[adv], left=np.nan, right=np.nan)
    return out


def _tissue_from(d: dict) -> TissueParams:
    d = dict(d)
    d["friction"] = LuGreParams(**d["friction"])
    return TissueParams(**d)


def validation_stage(ds: Dataset, cfg: PipelineConfig, make_model: Callable, measurements: Callable,
                     is_calibration: Callable) -> Callable[[StageContext], dict]:
    """Build the stage function (see :func:`needle_id.pipeline.stages.build_stages`)."""
    def run(ctx: StageContext) -> dict:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from ..reports import ConditionPrediction, deflection_panels, table3, table4
        from .stages import condition_of

        fit = ctx.upstream["final-fit"]
        tissue = _tissue_from(fit["tissue"])
        model = make_model(ds, tissue, cfg)
        values = [fit["values"][f] for f in cfg.free]
        meas = measurements(ds, ctx.upstream, cfg)
        roles = {m.condition.name: "calibration" if is_calibration(m.condition, cfg) else "validation"
                 for m in meas}
        sims = {m.condition.name: model.run(values, m.condition) for m in meas}   # one run per condition
        preds = [ConditionPrediction(m, sims[m.condition.name].tip_deflection_at_depth(m.depth_m),
                                     roles[m.condition.name]) for m in meas]
        t3, t4 = table3(preds), table4(meas, preds)
        t3.to_csv(ctx.out_dir / "table3.csv", index=False)
        t4.to_csv(ctx.out_dir / "table4.csv", index=False)
        fig = deflection_panels(preds)
        fig.savefig(ctx.out_dir / "deflection_conditions.png", dpi=110)
        plt.close(fig)
        # base forces: measured mean over repeats vs simulated, against depth
        by_cond: dict[str, list] = {}
        for exp in ds.experiments(kind="insertion"):
            by_cond.setdefault(condition_of(exp).name, []).append(exp)
        rows, curves = [], {}
        for m in meas:
            c = m.condition
            grid = np.arange(2e-3, c.depth_m - 1e-3, 1e-3)
            rec = [measured_forces(e, grid) for e in by_cond.get(c.name, [])]
            sim = sims[c.name]
            adv = np.concatenate([[True], np.diff(sim.depth_m) > 0])
            row: dict[str, Any] = {"condition": c.name, "role": roles[c.name], "repeats": len(rec)}
            curves[c.name] = dict(depth_mm=1e3 * grid)
            for col, label, unit in _FORCES:
                with warnings.catch_warnings():   # depths no repeat reached are NaN
                    warnings.simplefilter("ignore", RuntimeWarning)
                    meas_mean = np.nanmean(np.array([r[col] for r in rec]), axis=0)
                simv = np.interp(grid, sim.depth_m[adv], getattr(sim, col)[adv])
                ok = np.isfinite(meas_mean)
                row[f"{col} RMSE"] = float(np.sqrt(np.mean((simv[ok] - meas_mean[ok]) ** 2)))
                curves[c.name][f"{col}_measured"] = meas_mean
                curves[c.name][f"{col}_simulated"] = simv
            rows.append(row)
        forces = pd.DataFrame(rows)
        forces.to_csv(ctx.out_dir / "base_forces_rmse.csv", index=False)
        pick = [m.condition.name for m in meas if m.condition.rotation_depths_m][:1] + \
               [m.condition.name for m in meas if not m.condition.rotation_depths_m][:1]
        fig, axes = plt.subplots(len(pick) or 1, 3, figsize=(13, 3.2 * max(len(pick), 1)),
                                 squeeze=False, constrained_layout=True)
        for r, name in enumerate(pick):
            cv = curves[name]
            for k, (col, label, unit) in enumerate(_FORCES):
                ax = axes[r, k]
                ax.plot(cv["depth_mm"], cv[f"{col}_measured"], "k--", label="measured (mean)")
                ax.plot(cv["depth_mm"], cv[f"{col}_simulated"], "C3-", label="model")
                ax.set_title(f"{name}: {label}", fontsize=9)
                ax.set_xlabel("depth [mm]")
                ax.set_ylabel(f"{col.split('_')[0]} [{unit}]")
                ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7)
        fig.savefig(ctx.out_dir / "base_forces.png", dpi=110)
        plt.close(fig)
        val = t3[t3.role == "validation"]
        return dict(table3=t3.to_dict(orient="records"), table4=t4.to_dict(orient="records"),
                    base_forces=forces.to_dict(orient="records"),
                    validation_rmse_mm=float(np.sqrt(np.mean(val["RMSE [mm]"] ** 2))) if len(val) else None,
                    calibration_rmse_mm=float(np.sqrt(np.mean(t3[t3.role == "calibration"]["RMSE [mm]"] ** 2))),
                    figures=["deflection_conditions.png", "base_forces.png"],
                    values=dict(fit["values"]), tissue=dataclasses.asdict(tissue))
    return run
