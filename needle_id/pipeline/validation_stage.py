"""Validation stage of ``needle-id fit``: Tables III and IV and the base forces (Fig. 8a).

The computation lives in :mod:`needle_id.reports.validation`; this stage
simulates each condition once at the fitted values and stores the tables.
The held-out conditions are also simulated with each one's own measured cutting
force (:func:`~needle_id.identify.heldout_forces.heldout_force_rows`, written to
``heldout_measured_force.csv``): the law-based RMSE of Table III is the
prediction a user gets for a new insertion, the measured-force RMSE tests the
tissue model without the cutting law's trial scatter.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..data import Dataset
from .config import PipelineConfig
from .insertions import build_model, force_records, is_calibration, measurements
from .runner import StageContext
from .stage_results import ValidationResult

__all__ = ["validation_stage"]


def validation_stage(ds: Dataset, cfg: PipelineConfig) -> Callable[[StageContext], ValidationResult]:
    """Build the stage function (see :func:`needle_id.pipeline.stages.build_stages`)."""
    def run(ctx: StageContext) -> ValidationResult:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        import pandas as pd

        from ..identify.checks import pooled_spread_mm
        from ..identify.heldout_forces import heldout_force_rows
        from ..reports import deflection_panels
        from ..reports.validation import base_forces_figure, validation_tables

        fit = ctx.upstream["final-fit"]
        model = build_model(ds, fit.tissue, cfg)
        values = [fit.values[f] for f in cfg.free]
        found = measurements(ds, ctx.upstream, cfg, ctx.upstream_file, ctx.upstream_keys)
        meas = found.items
        roles = {m.condition.name: "calibration" if is_calibration(m.condition, cfg) else "validation"
                 for m in meas}
        sims = {m.condition.name: model.run(values, m.condition) for m in meas}   # one run per condition
        v = validation_tables(meas, sims, roles, found.experiments)
        v.table3.to_csv(ctx.out_dir / "table3.csv", index=False)
        v.table4.to_csv(ctx.out_dir / "table4.csv", index=False)
        v.base_forces.to_csv(ctx.out_dir / "base_forces_rmse.csv", index=False)
        held = [m for m in meas if roles[m.condition.name] == "validation"]
        forced = heldout_force_rows(model, values, held, force_records(found, {m.condition.name for m in held}),
                                    pooled_spread_mm(meas))
        pd.DataFrame(forced).to_csv(ctx.out_dir / "heldout_measured_force.csv", index=False)
        for name, fig in (("deflection_conditions.png", deflection_panels(v.predictions)),
                          ("base_forces.png", base_forces_figure(v))):
            fig.savefig(ctx.out_dir / name, dpi=110)
            plt.close(fig)
        return ValidationResult(v.table3.to_dict(orient="records"), v.table4.to_dict(orient="records"),
                                v.base_forces.to_dict(orient="records"), v.validation_rmse_mm,
                                v.calibration_rmse_mm, ["deflection_conditions.png", "base_forces.png"],
                                dict(fit.values), curves=[
                                    dict(condition=p.measurement.condition.name, role=p.role,
                                         depth_mm=(1e3 * p.measurement.depth_m).tolist(),
                                         measured_mm=(1e3 * p.measurement.deflection_m).tolist(),
                                         std_mm=(1e3 * p.measurement.std_m).tolist(),
                                         simulated_mm=(1e3 * np.asarray(p.simulated_m)).tolist())
                                    for p in v.predictions], heldout_measured_force=forced)
    return run
