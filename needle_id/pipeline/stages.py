"""The stages of ``needle-id fit``: each is a function of its inputs (dataset files, settings,
upstream results) and writes only into its own stage folder.

Order: friction, relaxation, cutting (needs friction, and E from relaxation when the
manifest has none), camera calibration, one tracking stage per insertion, the
final fit through the simulator, validation (Tables III and IV, base forces).
Results are the typed objects of :mod:`needle_id.pipeline.stage_results`; the
files they name are relative to their own stage folder.  An insertion whose
tracking fails drops out of its condition (the final fit and validation still
run while every condition keeps a repeat).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..data import Dataset, Experiment
from ..errors import StageError
from ..params import TissueParams
from .config import PipelineConfig
from .insertions import build_model as _model
from .insertions import condition_of, insertion_curve
from .insertions import is_calibration as _is_calibration
from .insertions import force_records
from .insertions import measurements as _insertion_measurements
from .runner import Stage, StageContext
from .stage_results import (
    CameraResult,
    CuttingResult,
    FinalFitResult,
    FrictionResult,
    RelaxationResult,
    TrackResult,
)

__all__ = ["build_stages", "condition_of", "insertion_curve", "STAGE_CODE"]

#: The needle_id code each kind of stage runs: modules (with everything they import) and
#: ``module:function`` entries (that function's source).  Together with the source of the
#: stage function itself they version the stage's cache key (see pipeline/cache.py).
_HERE = "needle_id.pipeline.stages"
STAGE_CODE: dict[str, tuple[str, ...]] = {
    "friction": ("needle_id.identify.runners", "needle_id.data"),
    "relaxation": ("needle_id.identify.runners", "needle_id.data"),
    "cutting": ("needle_id.identify.runners", "needle_id.data"),
    "camera": ("needle_id.tracking.calibration", "needle_id.data"),
    "track": ("needle_id.tracking", "needle_id.data"),
    "final-fit": ("needle_id.identify.final_stage", "needle_id.identify.final_fit", "needle_id.identify.problem", "needle_id.pipeline.insertions",
                  "needle_id.pipeline.config", f"{_HERE}:_tissue", f"{_HERE}:_measurements",
                  f"{_HERE}:_final_fit"),
    "validation": ("needle_id.pipeline.validation_stage", "needle_id.pipeline.insertions",
                   "needle_id.pipeline.config"),
}


def _optional_files(ds: Dataset, kind: str, key: str) -> tuple[Path, ...]:
    """``key`` files of every ``kind`` experiment that has one (the final fit reads the insertions' F/T)."""
    out = []
    for e in ds.experiments(kind=kind):
        try:
            out.append(Path(e.file(key)))
        except ValueError:                 # DatasetError: no such file or key
            continue
    return tuple(out)


def _jsonable(obj: Any) -> Any:
    return dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj


def _friction(ds: Dataset):
    def run(ctx: StageContext) -> FrictionResult:
        from ..identify import run_friction

        fit = run_friction(ds, ctx.out_dir / "report")
        return FrictionResult(fit.lugre_params(), fit.rmse, fit.to_dict())
    return run


def _relaxation(ds: Dataset):
    def run(ctx: StageContext) -> RelaxationResult:
        from ..identify import run_relaxation
        from ..identify.runners import (relaxation_long_time_modulus, relaxation_modulus_rel_sd,
                                        relaxation_start_values)

        fits = run_relaxation(ds, ctx.out_dir / "report")
        return RelaxationResult(relaxation_start_values(ds, fits), relaxation_long_time_modulus(ds, fits),
                                [f.rmse for f in fits], [f.sls.rmse for f in fits],
                                E_long_time_rel_sd=relaxation_modulus_rel_sd(ds, fits))
    return run


def _cutting(ds: Dataset, cfg: PipelineConfig):
    def run(ctx: StageContext) -> CuttingResult:
        from ..identify import run_cutting
        from ..identify.trial_friction import friction_between_trials

        fr = ctx.upstream["friction"].lugre
        e_fb = ctx.upstream["relaxation"].E_long_time_Pa
        fit = run_cutting(ds, ctx.out_dir / "report", friction=fr, youngs_modulus_Pa=e_fb,
                          youngs_modulus_rel_sd=getattr(ctx.upstream["relaxation"], "E_long_time_rel_sd", None),
                          friction_removal=cfg.cutting_friction_removal)
        e_used = float(ds.phantom.get("youngs_modulus_Pa") or e_fb)
        # ci95: the profile interval (issue 9); an open end is None (the note names the bound)
        est = {p.name: dict(value=p.value, stderr=p.stderr, identifiable=p.identifiable, note=p.note,
                            ci95=[None if c is None or not math.isfinite(c) else float(c)
                                  for c in (p.ci95 or (None, None))])
               for p in fit.parameters}
        cov = fit.covariance_internal
        return CuttingResult(dict(fit.best_fit), est, fit.rmse, e_used,
                             "manifest" if ds.phantom.get("youngs_modulus_Pa") else "relaxation (SLS/Prony long-time)",
                             covariance_internal=None if cov is None else np.asarray(cov).tolist(),
                             vmax_m_s=fit.vmax_m_s, velocities_m_s=fit.data.velocity_m_s.tolist(),
                             mean_N=fit.data.mean_N.tolist(),
                             std_N=[None if not np.isfinite(x) else float(x) for x in fit.data.std_N],
                             n_trials=[int(n) for n in fit.data.n_trials],
                             friction_between_trials=friction_between_trials(fit.data, fr))
    return run


def _camera(ds: Dataset):
    def run(ctx: StageContext) -> CameraResult:
        from ..tracking.calibration import calibrate_board

        cal = ds.calibration()
        if cal is None:
            raise StageError(f"camera: dataset '{ds.name}' has no calibration experiment")
        s = cal.settings
        c = calibrate_board(cal.images(), tuple(s["inner_corners"]), float(s["square_mm"]),
                            cal.plane_image(), board=s.get("board", "checkerboard"))
        c.save(ctx.out_dir / "calibration.json")
        return CameraResult("calibration.json", float(c.mm_per_px), float(c.reprojection_error_px))
    return run


def _track(ds: Dataset, exp: Experiment, cfg: PipelineConfig):
    def run(ctx: StageContext) -> TrackResult:
        from ..tracking import track
        from ..tracking.calibration import Calibration

        cam = ds.manifest.camera
        calib = Calibration.load(ctx.upstream_file("camera", ctx.upstream["camera"].file))
        res = track(exp, ctx.out_dir / "track", calibration=calib,
                    axis=None if cfg.tracking_axis == "auto" else cfg.tracking_axis,
                    entry_mm=cam.entry_point_mm, direction=cam.insertion_direction)
        found = res.found
        return TrackResult(exp.id, int(found.size), int(found.sum()), "track/tip_track.csv",
                           None if res.sync is None else float(res.sync.offset_s),
                           None if res.sync is None else float(res.sync.rms_mm))
    return run


#: V_l [m/s] standing for "no velocity dependence" (the cutting fit's fallback V_l = inf when the
#: protocol has too few velocities): at 0.1 m/s, (V/V_l)^m changes K_ID by < 1e-7.
VELOCITY_INDEPENDENT_V_L_M_S = 1.0e6


def _tissue(ds: Dataset, up: dict, cfg: PipelineConfig) -> tuple[TissueParams, dict, dict]:
    cut, rel = up["cutting"], up["relaxation"]
    start = rel.start
    bf = dict(cut.best_fit)
    vl = bf.get("limiting_crack_speed_m_s")
    if vl is None or not math.isfinite(float(vl)):      # velocity-independent cutting force
        bf["limiting_crack_speed_m_s"] = VELOCITY_INDEPENDENT_V_L_M_S
    tissue = TissueParams(
        name=str(ds.phantom.get("tissue") or ds.name),
        stiffness_Ks_N_m2=float(start["K_s_N_m2"]["value"]),
        damping_Cs_Ns_m2=float(start["C_s_Ns_m2"]["value"]),
        youngs_modulus_Pa=float(cut.E_Pa), poisson_ratio=float(ds.phantom.get("poisson_ratio") or 0.49),
        limiting_crack_speed_m_s=float(bf["limiting_crack_speed_m_s"]),
        K_I0_Pa_sqrt_m=float(bf["K_I0_Pa_sqrt_m"]), crack_exponent_m=float(bf["crack_exponent_m"]),
        friction=up["friction"].lugre,
        source=f"identified from dataset '{ds.name}' by needle-id ({cfg.name})")
    keys = {"stiffness_Ks_N_m2": "K_s_N_m2", "damping_Cs_Ns_m2": "C_s_Ns_m2"}
    st, bd = {}, {}
    for f in cfg.free:
        if f in keys:
            e = start[keys[f]]
            st[f], bd[f] = float(e["value"]), (float(e["min"]), float(e["max"]))
        else:  # K_I0: start from the cutting fit, a factor 3 either way
            v = getattr(tissue, f)
            st[f], bd[f] = v, (v / 3, v * 3)
    return tissue, st, bd


def _measurements(ds: Dataset, ctx: StageContext, cfg: PipelineConfig):
    """Measurements per condition of the tracked insertions (see :func:`insertions.measurements`)."""
    return _insertion_measurements(ds, ctx.upstream, cfg, ctx.upstream_file, ctx.upstream_keys)


def _final_fit(ds: Dataset, cfg: PipelineConfig):
    def run(ctx: StageContext) -> FinalFitResult:
        from ..identify.final_stage import run_final_fit
        from ..identify.problem import DeflectionProblem

        tissue, start, bounds = _tissue(ds, ctx.upstream, cfg)
        found = _measurements(ds, ctx, cfg)
        meas = found.items
        cal = tuple(m for m in meas if _is_calibration(m.condition, cfg))
        if not cal:
            raise StageError(f"final fit: no insertion of '{ds.name}' matches the calibration set of "
                             f"pipeline '{cfg.name}' (velocities {cfg.calibration_velocities_mm_s} mm/s)")
        model = _model(ds, tissue, cfg)
        fit, extra = run_final_fit(DeflectionProblem(model, cal), {"cutting": ctx.upstream["cutting"].to_dict()},
                                   start, bounds, all_measurements=meas, n_starts=cfg.n_starts, seed=cfg.seed,
                                   profile_intervals=cfg.profile_intervals,
                                   insertion_forces=force_records(found, {m.condition.name for m in cal}),
                                   design_target=cfg.design_target)
        rows = [dict(condition=m.condition.name, depth_mm=1e3 * d, mean_mm=1e3 * w, std_mm=1e3 * s,
                     n_repeats=m.n_repeats)
                for m in meas for d, w, s in zip(m.depth_m, m.deflection_m, m.std_m)]
        pd.DataFrame(rows).to_csv(ctx.out_dir / "measured_deflection.csv", index=False, float_format="%.6g")
        fit.to_pandas().to_csv(ctx.out_dir / "tissue_fit.csv", index=False)
        return FinalFitResult(fit=fit.to_dict(), values=dict(fit.values), stderr=dict(fit.stderr),
                              intervals={k: [float(v[0]), float(v[1])] if v else None
                                         for k, v in fit.intervals.items()},
                              tissue=dataclasses.replace(tissue, **fit.values),
                              calibration_conditions=[m.condition.name for m in cal],
                              conditions=[dataclasses.asdict(m.condition) for m in meas],
                              dropped=dict(found.dropped), extra=extra)
    return run


def build_stages(ds: Dataset, cfg: PipelineConfig, out_root: Path | None = None) -> list[Stage]:
    """All stages of ``needle-id fit`` for one dataset (``out_root`` is not used; kept for callers)."""
    from .validation_stage import validation_stage

    manifest = (ds.root / "manifest.toml",)

    def files(kind: str, keys: tuple[str, ...]) -> tuple[Path, ...]:
        return tuple(Path(e.file(k)) for e in ds.experiments(kind=kind) for k in keys)

    stages = [
        Stage("friction", _friction(ds), inputs=files("friction", ("ft", "robot")) + manifest,
              describe=f"friction experiments of {ds.root}", code=STAGE_CODE["friction"]),
        Stage("relaxation", _relaxation(ds), inputs=files("relaxation", ("force",)) + manifest,
              describe=f"relaxation experiments of {ds.root}", code=STAGE_CODE["relaxation"]),
        Stage("cutting", _cutting(ds, cfg), depends_on=("friction", "relaxation"),
              inputs=files("cutting", ("ft", "robot")) + manifest,
              settings=dict(friction_removal=cfg.cutting_friction_removal),
              describe=f"cutting experiments of {ds.root}", code=STAGE_CODE["cutting"]),
    ]
    cal = ds.calibration()
    stages.append(Stage("camera", _camera(ds),
                        inputs=tuple(cal.images()) if cal is not None else (),
                        settings=dict(calibration=None if cal is None else dict(cal.settings)),
                        describe=f"calibration images of {ds.root}", code=STAGE_CODE["camera"]))
    track_names = []
    cam = _jsonable(ds.manifest.camera)
    for exp in ds.experiments(kind="insertion"):
        name = f"track-{exp.id}"
        track_names.append(name)
        stages.append(Stage(name, _track(ds, exp, cfg), depends_on=("camera",),
                            inputs=tuple(Path(exp.file(k)) for k in ("frames", "frame_times", "robot")),
                            settings=dict(axis=cfg.tracking_axis, camera=cam, experiment=dict(exp.settings)),
                            describe=f"insertion '{exp.id}'", code=STAGE_CODE["track"]))
    fit_settings = cfg.as_settings()
    stages.append(Stage("final-fit", _final_fit(ds, cfg),
                        depends_on=("friction", "relaxation", "cutting", *track_names),
                        tolerate=tuple(track_names),
                        inputs=manifest + _optional_files(ds, "insertion", "ft"), settings=fit_settings,
                        describe="tracked insertions", code=STAGE_CODE["final-fit"]))
    stages.append(Stage("validation", validation_stage(ds, cfg),
                        depends_on=("final-fit", "friction", "relaxation", "cutting", *track_names),
                        tolerate=tuple(track_names), inputs=manifest,
                        settings=fit_settings, describe="all insertions", code=STAGE_CODE["validation"]))
    return stages
