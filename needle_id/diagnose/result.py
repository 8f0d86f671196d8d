"""The diagnosis result object: tables, summary, ranking; ``to_pandas()``, ``plot()``, ``to_dict()``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..identify.problem import DeflectionMeasurement
from .attribution import Attribution
from .effects import CATALOGUE
from .structure import ResidualStructure

__all__ = ["Diagnosis", "catalogue_table"]

_RANK_COLS = ["candidate", "status", "k", "rmse_cal_mm", "heldout_rmse_mm", "heldout_reduction_mm",
              "gap_closed_pct", "p", "replicate_p", "heldout_p", "upstream_p", "lr_p", "delta_aic", "delta_bic",
              "significant", "reason", "parameters"]


def catalogue_table() -> pd.DataFrame:
    """Every catalogue effect: class, status, parameters (unit, bounds, null), form."""
    rows = []
    for e in CATALOGUE.values():
        rows.append(dict(effect=e.name, physical_class=e.physical_class, status=e.status,
                         parameters="; ".join(f"{p.name} [{p.unit}] in [{p.bounds[0]:g}, {p.bounds[1]:g}], null "
                                              f"{p.null:g}" + (" (switch)" if p.discrete else "") for p in e.parameters),
                         form=e.planned_form if not e.implemented else e.description))
    return pd.DataFrame(rows)


@dataclass(frozen=True, eq=False)
class Diagnosis:
    """Everything ``needle-id diagnose`` found (SI units inside; mm in the rendered tables).

    Attributes
    ----------
    dataset : str
    fit_dir : Path
    summary : str
        The plain-language paragraph.
    residuals : DataFrame
        Residual table of the base model (see :mod:`needle_id.diagnose.table`).
    gaps : DataFrame
        Per condition: RMSE, bias, final error, noise floor, gap beyond the noise.
    slices : dict of DataFrame
        Residual statistics by role, condition, velocity, depth window, after rotation, phase, template.
    residual_map : DataFrame
        Mean residual, depth window x condition.
    structure : ResidualStructure
    forces : DataFrame
        Base force/torque residual summary per condition and stream.
    submodels : DataFrame
        Sub-model fits of the friction, cutting and relaxation stages.
    attribution : Attribution or None
        ``None`` when it could not run (see ``messages``).
    howfar : DataFrame or None
    messages : list of str
        Warnings: pending or failed effects, effects at bounds, missing held-out insertions.
    measurements : tuple of DeflectionMeasurement
    seconds : float
    n_calls : int
        Simulator calls of the whole diagnosis.
    """

    dataset: str
    fit_dir: Path
    summary: str
    residuals: pd.DataFrame
    gaps: pd.DataFrame
    slices: dict[str, pd.DataFrame]
    residual_map: pd.DataFrame
    structure: ResidualStructure
    forces: pd.DataFrame
    submodels: pd.DataFrame
    attribution: Attribution | None
    howfar: pd.DataFrame | None
    messages: list[str] = field(default_factory=list)
    measurements: tuple[DeflectionMeasurement, ...] = field(default=(), repr=False)
    seconds: float = 0.0
    n_calls: int = 0

    def to_pandas(self) -> pd.DataFrame:
        """The candidate ranking (base first, then singles by held-out RMSE reduction, then pairs), mm."""
        a = self.attribution
        if a is None:
            return pd.DataFrame(columns=_RANK_COLS)
        rows = []
        for c in (a.base, *a.singles, *a.pairs):
            st = a.stats.get(c.name, {})
            rows.append(dict(
                candidate=c.name, status=c.status, k=c.k, rmse_cal_mm=1e3 * c.rmse_cal_m,
                heldout_rmse_mm=1e3 * c.heldout_rmse_m,
                heldout_reduction_mm=1e3 * st["heldout_reduction_m"] if st else np.nan,
                gap_closed_pct=100 * st["gap_closed"] if st else np.nan, p=st.get("p", np.nan),
                replicate_p=st.get("replicate_p") if st.get("replicate_p") is not None else np.nan,
                heldout_p=st.get("heldout_p") if st.get("heldout_p") is not None else np.nan,
                upstream_p=st.get("upstream_p") if st.get("upstream_p") is not None else np.nan,
                lr_p=st.get("lr_p", np.nan),
                delta_aic=st.get("delta_aic", np.nan), delta_bic=st.get("delta_bic", np.nan),
                significant=st.get("significant", False),
                reason=st.get("reason", "reference" if c is a.base else c.message.splitlines()[0] if c.message else ""),
                parameters="; ".join(
                    f"{k} = {v:.4g}" + (f" [{c.intervals[k][0]:.3g}, {c.intervals[k][1]:.3g}]" if c.intervals.get(k)
                                        else "") for k, v in c.values.items())))
        return pd.DataFrame(rows, columns=_RANK_COLS)

    def plot(self, condition: str | None = None) -> Any:
        """Measured, base and extended predictions: one condition, or a grid of all held-out ones."""
        import matplotlib.pyplot as plt

        from .howfar import overlay_figure

        if self.attribution is None:
            raise ValueError("no attribution was run, nothing to overlay (see .messages)")
        ms = [m for m in self.measurements if condition is None or m.condition.name == condition]
        if condition is not None:
            if not ms:
                raise ValueError(f"no condition {condition!r}; have {[m.condition.name for m in self.measurements]}")
            return overlay_figure(self.attribution, ms[0])
        ms = [m for m in ms if self.attribution.base.per_condition[m.condition.name]["role"] == "validation"] or ms
        n = len(ms)
        cols = min(3, n)
        fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(4.2 * cols, 3.0 * ((n + cols - 1) // cols)),
                                 squeeze=False, constrained_layout=True)
        a = self.attribution
        single = a.get(a.best_single) or next((c for c in a.singles if c.status == "ok"), None)
        for ax, m in zip(axes.flat, ms):
            nm, d = m.condition.name, 1e3 * m.depth_m
            ax.fill_between(d, 1e3 * (m.deflection_m - m.std_m), 1e3 * (m.deflection_m + m.std_m), color="0.8")
            ax.plot(d, 1e3 * m.deflection_m, "k--", lw=1, label="measured")
            ax.plot(d, 1e3 * a.base.predictions[nm], "C3-", lw=1, label="base")
            if single is not None:
                ax.plot(d, 1e3 * single.predictions[nm], "C0-", lw=1, label=f"+ {single.name}")
            ax.set_title(m.condition.label, fontsize=8)
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[n:]:
            ax.set_visible(False)
        axes[0, 0].legend(fontsize=6)
        return fig

    def to_dict(self) -> dict[str, Any]:
        """Everything, machine-readable (SI units; JSON-ready after :func:`needle_id.io.atomic.to_jsonable`)."""
        s = self.structure
        a = self.attribution
        d: dict[str, Any] = dict(
            dataset=self.dataset, fit_dir=str(self.fit_dir), summary=self.summary, messages=list(self.messages),
            seconds=self.seconds, simulator_calls=self.n_calls,
            where=dict(gaps=self.gaps.to_dict(orient="records"),
                       slices={k: v.to_dict(orient="records") for k, v in self.slices.items()},
                       residual_map=dict(depth_window_m=list(self.residual_map.index),
                                         conditions={c: list(self.residual_map[c]) for c in self.residual_map}),
                       structure=dict(white=s.white, fraction_outside=s.fraction_outside, ccf_peak=s.ccf_peak,
                                      velocity_correlation=s.velocity_correlation,
                                      acf=s.acf.to_dict(orient="list")),
                       forces=self.forces.to_dict(orient="records"),
                       submodels=self.submodels.to_dict(orient="records")),
            catalogue=catalogue_table().to_dict(orient="records"))
        if a is not None:
            cands = []
            for c in (a.base, *a.singles, *a.pairs):
                cands.append(dict(name=c.name, effects=list(c.effects), status=c.status, message=c.message,
                                  values=c.values, stderr=c.stderr, intervals=c.intervals, at_bounds=list(c.at_bounds),
                                  k=c.k, n_points=c.n_points, rss_m2=c.rss_m2, rmse_cal_m=c.rmse_cal_m,
                                  heldout_rmse_m=c.heldout_rmse_m, heldout_final_m=c.heldout_final_m,
                                  per_condition=c.per_condition, stats=a.stats.get(c.name),
                                  identifiability=c.identifiability, n_calls=c.n_calls,
                                  seconds=c.seconds, stream_rmse=c.stream_rmse))
            d["which"] = dict(candidates=cands, best_single=a.best_single, tied=list(a.tied),
                              separating_designs=[z.to_dict() for z in a.designs], best_pair=a.best_pair,
                              n_eff=a.n_eff,
                              noise_floor_m=a.noise_floor_m, heldout_gap_m=a.heldout_gap_m,
                              streams=list(a.streams), stream_floors=a.stream_floors,
                              stream_gaps_noise_units=a.stream_gaps, stream_neff=a.stream_neff)
        if self.howfar is not None:
            d["how_far"] = dict(table=self.howfar.to_dict(orient="records"), **self.howfar.attrs)
        return d
