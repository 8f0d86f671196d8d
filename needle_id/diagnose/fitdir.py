"""Read a finished ``needle-id fit`` output folder (no stage is re-run).

From ``<fit>/stages``: the final-fit result (fitted tissue, calibration
conditions), the tracked tip paths of every insertion (rebuilt into
:class:`~needle_id.identify.problem.DeflectionMeasurement` exactly as the
pipeline does, checked against ``final-fit/measured_deflection.csv``), the
validation result (Tables III/IV, base-force RMSE) and the sub-model stages
(friction, relaxation, cutting), with the friction stage's uncertainty for the candidates that
rescale it (:class:`~needle_id.diagnose.upstream.FrictionLevel`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..data import Dataset, open_dataset
from ..errors import DatasetError, StageError
from ..identify.problem import DeflectionMeasurement
from ..params import TissueParams
from ..pipeline.config import PipelineConfig, load_pipeline
from ..pipeline.insertions import measurements as insertion_measurements
from ..pipeline.results import decode_result
from ..pipeline.stage_results import tissue_from_dict
from .model_adapter import ModelSpec
from .upstream import CuttingLevel, FrictionLevel, model_axial_at_rest_N

__all__ = ["FitInputs", "fx_window", "load_fit", "upstream_uncertainty"]


@dataclass(frozen=True, eq=False)
class FitInputs:
    """What the diagnosis needs from a finished fit.

    Attributes
    ----------
    dataset : Dataset
    fit_dir : Path
    config : PipelineConfig
    spec : ModelSpec
        Base model at the fitted tissue values.
    values : dict
        Fitted free tissue fields.
    bounds : dict
        Bounds of the free tissue fields (those of the final fit).
    measurements : tuple of DeflectionMeasurement
    roles : dict
        condition name -> ``"calibration"`` / ``"validation"``.
    stages : dict
        Stored results of the friction, relaxation, cutting, final-fit and validation stages.
    upstream : dict
        Uncertainty of the upstream values candidates rescale: ``{"friction": FrictionLevel}``
        when the friction stage (with the cutting trials' friction) gives it, else empty.
    """

    dataset: Dataset
    fit_dir: Path
    config: PipelineConfig
    spec: ModelSpec
    values: dict[str, float]
    bounds: dict[str, tuple[float, float]]
    measurements: tuple[DeflectionMeasurement, ...]
    roles: dict[str, str]
    stages: dict[str, Any] = field(repr=False)
    upstream: dict[str, Any] = field(default_factory=dict)

    def of_role(self, role: str) -> tuple[DeflectionMeasurement, ...]:
        """Measurements with the given role."""
        return tuple(m for m in self.measurements if self.roles[m.condition.name] == role)


def _stage(fit_dir: Path, name: str, required: bool = True) -> Any:
    """The stored (decoded, typed) result of stage ``name``; ``None`` when absent and not required."""
    p = fit_dir / "stages" / name / "stage.json"
    if not p.exists():
        if required:
            raise DatasetError(f"no finished '{name}' stage in {fit_dir}: run 'needle-id fit' on the dataset "
                               f"first (or 'needle-id diagnose --run-fit')", path=p)
        return None
    try:
        return decode_result(json.loads(p.read_text())["result"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"unreadable stage result (made by another needle-id version? rerun 'needle-id "
                           f"fit'): {exc}", path=p) from None


def _plain(result: Any) -> Any:
    return result.to_dict() if hasattr(result, "to_dict") else result


def load_fit(dataset: str | Path, fit_dir: str | Path, pipeline: str | Path | None = None) -> FitInputs:
    """Collect the diagnosis inputs from ``fit_dir`` (a ``needle-id fit --out`` folder).

    Raises
    ------
    DatasetError
        When the folder has no finished final fit, or its measured curves do not
        match the dataset and pipeline (the fit was made from other data or settings).
    """
    ds = open_dataset(dataset)
    fit_dir = Path(fit_dir)
    if not (fit_dir / "stages").is_dir():
        raise DatasetError(f"no 'needle-id fit' output in {fit_dir}: run 'needle-id fit {dataset} --out "
                           f"{fit_dir}' first (or 'needle-id diagnose --run-fit')", path=fit_dir)
    cfg = load_pipeline(pipeline)
    ff = _stage(fit_dir, "final-fit")
    stages = {n: _plain(_stage(fit_dir, n, required=False))
              for n in ("friction", "relaxation", "cutting", "validation")}
    stages["final-fit"] = _plain(ff)
    tissue = ff.tissue if isinstance(ff.tissue, TissueParams) else tissue_from_dict(ff.tissue)
    free = tuple(ff.values)
    spec = ModelSpec(needle=ds.needle(), tissue=tissue, free=free, template=ds.template(),
                     settings=cfg.simulation_settings())
    bounds = {p["field"]: (float(p["lower_bound"]), float(p["upper_bound"])) for p in ff.fit["parameters"]}
    tracks = {f"track-{e.id}": _stage(fit_dir, f"track-{e.id}", required=False)
              for e in ds.experiments(kind="insertion")}
    tracks = {k: v for k, v in tracks.items() if v is not None}
    try:
        got = insertion_measurements(ds, tracks, cfg, lambda stage, rel: fit_dir / "stages" / stage / rel)
    except StageError as exc:
        raise DatasetError(f"cannot rebuild the measured curves from the fit's tracks: {exc}", path=fit_dir) from None
    meas = list(got.items)
    stored = fit_dir / "stages" / "final-fit" / "measured_deflection.csv"
    if stored.exists():
        ref = pd.read_csv(stored)
        for m in meas:
            r = ref[ref["condition"] == m.condition.name]
            if len(r) != m.depth_m.size or not np.allclose(r["mean_mm"].to_numpy(), 1e3 * m.deflection_m,
                                                          atol=1e-4):
                raise DatasetError(f"the tracked curve of condition {m.condition.name!r} does not match the "
                                   f"fit's measured_deflection.csv: the fit was made with another pipeline "
                                   f"(pass --pipeline) or other data", path=stored)
    cal = set(ff.calibration_conditions)
    roles = {m.condition.name: "calibration" if m.condition.name in cal else "validation" for m in meas}
    return FitInputs(dataset=ds, fit_dir=fit_dir, config=cfg, spec=spec, values=dict(ff.values),
                     bounds=bounds, measurements=tuple(meas), roles=roles, stages=stages,
                     upstream=upstream_uncertainty(stages, spec, fx_window(m.condition.depth_m for m in meas
                                                                          if m.condition.name in cal)))


def fx_window(depths_m: Any) -> tuple[float, float] | None:
    """Inserted lengths of the calibration insertions' Fx streams (``recorded_streams``' grid, 3 mm from
    either end) at the median of their final depths.

    Parameters
    ----------
    depths_m : iterable of float
        Final depths of the calibration insertions [m].

    Returns
    -------
    (float, float) or None
        ``(lo, hi)`` inserted lengths [m]; ``None`` without a depth or when the window is empty.
    """
    d = [float(x) for x in depths_m]
    if not d:
        return None
    hi = float(np.median(d)) - 3e-3
    return (3e-3, hi) if hi > 3e-3 else None


def upstream_uncertainty(stages: dict[str, Any], spec: ModelSpec | None = None,
                         fx_window_m: tuple[float, float] | None = None) -> dict[str, Any]:
    """``{"friction": FrictionLevel}`` from the stored friction and cutting stages (empty when not known).

    With the base model ``spec`` and the calibration insertions' Fx window the level also carries the
    cutting stage's law and covariance (:class:`~needle_id.diagnose.upstream.CuttingLevel`), whose error
    the friction scale absorbs in Fx; without them (or without the cutting covariance) that part is
    left out and the level's ``source`` says so.
    """
    fr, cu = stages.get("friction"), stages.get("cutting")
    if not isinstance(fr, dict) or not isinstance(fr.get("table"), dict):
        return {}
    between = cu.get("friction_between_trials") if isinstance(cu, dict) else None
    lvl = FrictionLevel.from_stage(fr["table"], between)
    if lvl is None:
        return {}
    cl = None
    if spec is not None and isinstance(cu, dict):
        try:
            f0 = model_axial_at_rest_N(spec.tissue, spec.needle)
        except (ValueError, AttributeError, ZeroDivisionError):
            f0 = None
        cl = CuttingLevel.from_stage(cu, f0)
    return {"friction": lvl.with_cutting(cl, fx_window_m)}


def with_values(spec: ModelSpec, values: dict[str, float]) -> ModelSpec:
    """``spec`` with its tissue at ``values``."""
    return dataclasses.replace(spec, tissue=dataclasses.replace(spec.tissue, **values))
