"""How far the gap shrinks: held-out RMSE and final-tip error of base, best single and best pair."""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import pandas as pd

from ..identify.problem import DeflectionMeasurement
from .attribution import Attribution, heldout_gap
from .localise import rms

__all__ = ["gap_table", "overlay_figure"]


def _closed(base: float, ext: float, floor: float) -> float:
    g0 = math.sqrt(max(base**2 - floor**2, 0.0))
    g1 = math.sqrt(max(ext**2 - floor**2, 0.0))
    return 100.0 * (g0 - g1) / g0 if g0 > 0 else float("nan")


def gap_table(att: Attribution, measurements: Sequence[DeflectionMeasurement]) -> pd.DataFrame:
    """One row per held-out condition and one ``overall`` row (SI, % of the gap beyond the noise closed).

    The overall % uses the condition-by-condition gap (:func:`~needle_id.diagnose.attribution.heldout_gap`).

    Columns: ``condition, noise_floor_m, base_rmse_m, base_final_m, single_rmse_m, single_final_m,
    single_closed_pct, pair_rmse_m, pair_final_m, pair_closed_pct`` (NaN where there is no accepted
    single/pair; the best-ranked single is used when none was accepted, labelled in ``single``).
    """
    single = att.get(att.best_single) or next((c for c in att.singles if c.status == "ok"), None)
    pair = att.get(att.best_pair)
    rows = []
    val = [m for m in measurements if att.base.per_condition[m.condition.name]["role"] == "validation"]
    for m in val:
        n = m.condition.name
        fl = rms(m.std_m)
        row: dict[str, Any] = dict(condition=n, noise_floor_m=fl,
                                   base_rmse_m=att.base.per_condition[n]["rmse_m"],
                                   base_final_m=att.base.per_condition[n]["final_error_m"])
        for tag, c in (("single", single), ("pair", pair)):
            if c is None:
                row.update({f"{tag}_rmse_m": np.nan, f"{tag}_final_m": np.nan, f"{tag}_closed_pct": np.nan})
            else:
                pc = c.per_condition[n]
                row.update({f"{tag}_rmse_m": pc["rmse_m"], f"{tag}_final_m": pc["final_error_m"],
                            f"{tag}_closed_pct": _closed(row["base_rmse_m"], pc["rmse_m"], fl)})
        rows.append(row)
    if val:
        floors = {m.condition.name: (rms(m.std_m), int(m.depth_m.size)) for m in val}
        g0 = heldout_gap(att.base, floors)
        row = dict(condition="overall", noise_floor_m=att.noise_floor_m, base_rmse_m=att.base.heldout_rmse_m,
                   base_final_m=att.base.heldout_final_m)
        for tag, c in (("single", single), ("pair", pair)):
            closed = 100.0 * (g0 - heldout_gap(c, floors)) / g0 if c and g0 > 0 else np.nan
            row.update({f"{tag}_rmse_m": c.heldout_rmse_m if c else np.nan,
                        f"{tag}_final_m": c.heldout_final_m if c else np.nan, f"{tag}_closed_pct": closed})
        rows.append(row)
    df = pd.DataFrame(rows)
    df.attrs["single"] = single.name if single else None
    df.attrs["single_accepted"] = att.best_single is not None
    df.attrs["pair"] = pair.name if pair else None
    return df


def overlay_figure(att: Attribution, m: DeflectionMeasurement) -> Any:
    """Measured (mean +- repeat spread), base and extended predictions of one condition (mm)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8), constrained_layout=True)
    d = 1e3 * m.depth_m
    n = m.condition.name
    ax.fill_between(d, 1e3 * (m.deflection_m - m.std_m), 1e3 * (m.deflection_m + m.std_m), color="0.8",
                    label="repeat spread")
    ax.plot(d, 1e3 * m.deflection_m, "k--", label="measured (mean)")
    ax.plot(d, 1e3 * att.base.predictions[n], "C3-", label="base model")
    single = att.get(att.best_single) or next((c for c in att.singles if c.status == "ok"), None)
    if single is not None:
        ax.plot(d, 1e3 * single.predictions[n], "C0-", label=f"+ {single.name}"
                + ("" if att.best_single else " (not significant)"))
    pair = att.get(att.best_pair)
    if pair is not None:
        ax.plot(d, 1e3 * pair.predictions[n], "C2-", label=f"+ {pair.name}")
    ax.set_title(f"{m.condition.label} ({att.base.per_condition[n]['role']})", fontsize=9)
    ax.set_xlabel("tip depth [mm]")
    ax.set_ylabel("tip deflection [mm]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return fig
