"""The result of each stage of ``needle-id fit``: frozen dataclasses, the same object in
memory and on disk (``stage.json``, see :mod:`needle_id.pipeline.results`).

Files a stage writes are named relative to its own stage folder.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..params import LuGreParams, TissueParams
from .results import register_result

__all__ = ["FrictionResult", "RelaxationResult", "CuttingResult", "CameraResult", "TrackResult",
           "FinalFitResult", "ValidationResult", "tissue_from_dict"]


class _Plain:
    """to_dict/from_dict for dataclasses whose fields are JSON-able as they are."""

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Any:
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        return cls(**{k: v for k, v in d.items() if k in names})


def tissue_from_dict(d: dict[str, Any]) -> TissueParams:
    """A :class:`TissueParams` from ``dataclasses.asdict`` output."""
    d = dict(d)
    d["friction"] = LuGreParams(**d["friction"])
    return TissueParams(**d)


@register_result("friction", 1)
@dataclass(frozen=True)
class FrictionResult(_Plain):
    """LuGre parameters of the friction experiment, fit RMSE [N] and the fit table."""

    lugre: LuGreParams
    rmse_N: float
    table: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dict(lugre=dataclasses.asdict(self.lugre), rmse_N=self.rmse_N, table=self.table)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FrictionResult":
        return cls(LuGreParams(**d["lugre"]), float(d["rmse_N"]), dict(d.get("table") or {}))


@register_result("relaxation", 1)
@dataclass(frozen=True)
class RelaxationResult(_Plain):
    """K_s/C_s start values and bounds (``start[name] = {value, min, max, unit}``) and fit RMSEs."""

    start: dict[str, Any]
    E_long_time_Pa: float | None
    kv_rmse_N: list[float]
    sls_rmse_N: list[float]
    #: issue 9: relative sd of E_long_time_Pa (fit errors plus scatter between the tests)
    E_long_time_rel_sd: float | None = None


@register_result("cutting", 1)
@dataclass(frozen=True)
class CuttingResult(_Plain):
    """Fracture-model fit: best-fit values, estimates (value, stderr, identifiable, note), E used."""

    best_fit: dict[str, float]
    estimates: dict[str, dict[str, Any]]
    rmse_N: float
    E_Pa: float
    E_source: str
    #: issue 9: covariance of (K_I0, u, m), V_l = vmax (1 + e^u), and the per-velocity data
    #: (for propagating the cutting uncertainty and the experiment-design advice)
    covariance_internal: list[list[float]] | None = None
    vmax_m_s: float | None = None
    velocities_m_s: list[float] | None = None
    mean_N: list[float] | None = None
    std_N: list[float | None] | None = None
    n_trials: list[int] | None = None
    #: issue 9: friction as the cutting trials see it (between-trial scatter, steady line;
    #: :func:`needle_id.identify.trial_friction.friction_between_trials`), for honest
    #: friction intervals in the report
    friction_between_trials: dict[str, float] | None = None


@register_result("camera", 1)
@dataclass(frozen=True)
class CameraResult(_Plain):
    """Camera calibration; ``file`` is relative to the stage folder."""

    file: str
    mm_per_px: float
    reprojection_error_px: float


@register_result("track", 1)
@dataclass(frozen=True)
class TrackResult(_Plain):
    """Tip track of one insertion; ``tip_track`` is relative to the stage folder."""

    experiment: str
    n_frames: int
    n_found: int
    tip_track: str
    clock_offset_s: float | None = None
    sync_rms_mm: float | None = None


@register_result("final-fit", 1)
@dataclass(frozen=True)
class FinalFitResult(_Plain):
    """Final fit through the simulator.

    ``fit`` is :meth:`TissueFit.to_dict`; ``intervals[name]`` is ``[lo, hi]`` or ``None``;
    ``dropped`` lists insertions left out of their condition (experiment id -> reason).
    """

    fit: dict[str, Any]
    values: dict[str, float]
    stderr: dict[str, float | None]
    intervals: dict[str, list[float] | None]
    tissue: TissueParams
    calibration_conditions: list[str]
    conditions: list[dict[str, Any]]
    dropped: dict[str, str] = field(default_factory=dict)
    #: issue 9: start scan, design advice, repeat spread, identifiable flags and notes, loud warnings
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        d["tissue"] = dataclasses.asdict(self.tissue)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FinalFitResult":
        d = dict(d)
        d["tissue"] = tissue_from_dict(d["tissue"])
        return super().from_dict.__func__(cls, d)  # type: ignore[attr-defined]


@register_result("validation", 1)
@dataclass(frozen=True)
class ValidationResult(_Plain):
    """Tables III and IV, base-force RMSEs (as records), the summary RMSE [mm] and, per
    condition, the measured (mean, std) and simulated deflection curves [mm] against depth [mm]."""

    table3: list[dict[str, Any]]
    table4: list[dict[str, Any]]
    base_forces: list[dict[str, Any]]
    validation_rmse_mm: float | None
    calibration_rmse_mm: float | None
    figures: list[str]
    values: dict[str, float]
    curves: list[dict[str, Any]] = field(default_factory=list)
    #: Held-out conditions with the cutting law and with their own measured force (issue 9).
    heldout_measured_force: list[dict[str, Any]] = field(default_factory=list)
