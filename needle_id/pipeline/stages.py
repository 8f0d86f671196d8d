"""The stages of ``needle-id fit``: each is a function of its inputs (dataset files, settings,
upstream results) and writes only into its own stage folder.

Order: friction, relaxation, cutting (needs friction, and E from relaxation when the
manifest has none), camera calibration, one tracking stage per insertion, the
final fit through the simulator, validation (Tables III and IV, base forces).
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..data import Dataset, Experiment
from ..errors import StageError
from ..params import LuGreParams, TissueParams
from .config import PipelineConfig
from .runner import Stage, StageContext

__all__ = ["build_stages", "condition_of", "insertion_curve"]


def condition_of(exp: Experiment):
    """The :class:`InsertionCondition` of an insertion experiment (repeats share it)."""
    from ..identify.problem import InsertionCondition

    s = exp.settings
    rot = tuple(1e-3 * float(d) for d in s.get("rotations_mm", ()))
    v = float(s["velocity_mm_s"])
    name = f"v{v:02g}" + ("-rot" + "-".join(f"{1e3 * d:g}" for d in rot) if rot else "") \
        + ("-tpl" if s.get("template") else "")
    return InsertionCondition(name, 1e-3 * v, 1e-3 * float(s["depth_mm"]), rot, bool(s.get("template")))


def insertion_curve(tip_track_csv: Path, min_depth_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Tracked (depth [m], deflection [m]) of the advancing part of one insertion."""
    df = pd.read_csv(tip_track_csv).dropna(subset=["tip_depth_mm", "tip_deflection_mm"])
    if df.empty:
        raise StageError(f"{tip_track_csv}: no frame with a tip")
    d = df["tip_depth_mm"].to_numpy()
    w = df["tip_deflection_mm"].to_numpy()
    end = int(np.argmax(d >= d.max() - 0.2)) + 1          # up to the first arrival at full depth
    d, w = d[:end], w[:end]
    keep = (d >= min_depth_mm) & (d >= np.maximum.accumulate(d) - 0.5)
    return 1e-3 * d[keep], 1e-3 * w[keep]


def _stage_dir(out_root: Path, name: str) -> Path:
    return out_root / "stages" / name


def _friction(ds: Dataset):
    def run(ctx: StageContext) -> dict:
        from ..identify import run_friction

        fit = run_friction(ds, ctx.out_dir / "report")
        return dict(lugre=dataclasses.asdict(fit.lugre_params()), rmse_N=fit.rmse,
                    table=fit.to_dict())
    return run


def _relaxation(ds: Dataset):
    def run(ctx: StageContext) -> dict:
        from ..identify import run_relaxation
        from ..identify.runners import relaxation_long_time_modulus

        fits = run_relaxation(ds, ctx.out_dir / "report")
        start = tomllib.loads((ctx.out_dir / "report" / "tissue_start.toml").read_text())
        return dict(start=start, E_long_time_Pa=relaxation_long_time_modulus(ds, fits),
                    kv_rmse_N=[f.rmse for f in fits], sls_rmse_N=[f.sls.rmse for f in fits])
    return run


def _cutting(ds: Dataset):
    def run(ctx: StageContext) -> dict:
        from ..identify import run_cutting

        fr = LuGreParams(**ctx.upstream["friction"]["lugre"])
        e_fb = ctx.upstream["relaxation"].get("E_long_time_Pa")
        fit = run_cutting(ds, ctx.out_dir / "report", friction=fr, youngs_modulus_Pa=e_fb)
        e_used = float(ds.phantom.get("youngs_modulus_Pa") or e_fb)
        est = {p.name: dict(value=p.value, stderr=p.stderr, identifiable=p.identifiable, note=p.note)
               for p in fit.parameters}
        cov = getattr(fit, "covariance_internal", None)
        return dict(best_fit=dict(fit.best_fit), estimates=est, rmse_N=fit.rmse, E_Pa=e_used,
                    covariance_internal=None if cov is None else np.asarray(cov).tolist(),
                    vmax_m_s=getattr(fit, "vmax_m_s", None),
                    velocities_m_s=fit.data.velocity_m_s.tolist(), mean_N=fit.data.mean_N.tolist(),
                    std_N=[None if not np.isfinite(x) else float(x) for x in fit.data.std_N],
                    n_trials=fit.data.n_trials.tolist(),
                    E_source="manifest" if ds.phantom.get("youngs_modulus_Pa") else "relaxation (SLS long-time)")
    return run


def _camera(ds: Dataset, out_root: Path):
    def run(ctx: StageContext) -> dict:
        from ..tracking.calibration import calibrate_board

        cal = ds.calibration()
        if cal is None:
            raise StageError(f"camera: dataset '{ds.name}' has no calibration experiment")
        s = cal.settings
        c = calibrate_board(cal.images(), tuple(s["inner_corners"]), float(s["square_mm"]),
                            cal.plane_image(), board=s.get("board", "checkerboard"))
        c.save(ctx.out_dir / "calibration.json")
        return dict(file=str(_stage_dir(out_root, "camera") / "calibration.json"),
                    mm_per_px=c.mm_per_px, reprojection_error_px=c.reprojection_error_px)
    return run


def _track(ds: Dataset, exp: Experiment, cfg: PipelineConfig, out_root: Path):
    def run(ctx: StageContext) -> dict:
        from ..tracking import track
        from ..tracking.calibration import Calibration

        cam = ds.manifest.camera
        calib = Calibration.load(ctx.upstream["camera"]["file"])
        res = track(exp, ctx.out_dir / "track", calibration=calib,
                    axis=None if cfg.tracking_axis == "auto" else cfg.tracking_axis,
                    entry_mm=cam.entry_point_mm, direction=cam.insertion_direction)
        found = res.found
        return dict(experiment=exp.id, n_frames=int(found.size), n_found=int(found.sum()),
                    tip_track=str(_stage_dir(out_root, f"track-{exp.id}") / "track" / "tip_track.csv"),
                    clock_offset_s=None if res.sync is None else res.sync.offset_s,
                    sync_rms_mm=None if res.sync is None else res.sync.rms_mm)
    return run


def _tissue(ds: Dataset, up: dict, cfg: PipelineConfig) -> tuple[TissueParams, dict, dict]:
    cut, rel = up["cutting"], up["relaxation"]
    start = rel["start"]
    bf = cut["best_fit"]
    tissue = TissueParams(
        name=str(ds.phantom.get("tissue") or ds.name),
        stiffness_Ks_N_m2=float(start["K_s_N_m2"]["value"]),
        damping_Cs_Ns_m2=float(start["C_s_Ns_m2"]["value"]),
        youngs_modulus_Pa=float(cut["E_Pa"]), poisson_ratio=float(ds.phantom.get("poisson_ratio") or 0.49),
        limiting_crack_speed_m_s=float(bf["limiting_crack_speed_m_s"]),
        K_I0_Pa_sqrt_m=float(bf["K_I0_Pa_sqrt_m"]), crack_exponent_m=float(bf["crack_exponent_m"]),
        friction=LuGreParams(**up["friction"]["lugre"]),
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


def _measurements(ds: Dataset, up: dict, cfg: PipelineConfig):
    from ..identify.problem import DeflectionMeasurement

    groups: dict[str, tuple[Any, list]] = {}
    for exp in ds.experiments(kind="insertion"):
        tr = up.get(f"track-{exp.id}")
        if tr is None:
            continue
        c = condition_of(exp)
        d, w = insertion_curve(Path(tr["tip_track"]), cfg.min_depth_mm)
        groups.setdefault(c.name, (c, []))[1].append((d, w))
    return [DeflectionMeasurement.from_repeats(c, reps, grid_step_m=1e-3 * cfg.grid_step_mm,
                                               min_depth_m=1e-3 * cfg.min_depth_mm)
            for c, reps in groups.values()]


def _is_calibration(c, cfg: PipelineConfig) -> bool:
    v_ok = any(abs(1e3 * c.velocity_m_s - v) < 1e-6 for v in cfg.calibration_velocities_mm_s)
    return (v_ok and (bool(c.rotation_depths_m) == cfg.calibration_rotations)
            and (c.template == cfg.calibration_template))


def _model(ds: Dataset, tissue: TissueParams, cfg: PipelineConfig):
    from ..identify.problem import TissueModel
    from ..model import SimulationSettings

    return TissueModel(ds.needle(), tissue, free=cfg.free, template=ds.template(),
                       settings=SimulationSettings(n_modes=cfg.n_modes, step_m=1e-3 * cfg.step_mm,
                                                   entry=cfg.entry))


def _final_fit(ds: Dataset, cfg: PipelineConfig):
    def run(ctx: StageContext) -> dict:
        from ..identify.final_stage import run_final_fit
        from ..identify.problem import DeflectionProblem

        tissue, start, bounds = _tissue(ds, ctx.upstream, cfg)
        meas = _measurements(ds, ctx.upstream, cfg)
        cal = tuple(m for m in meas if _is_calibration(m.condition, cfg))
        if not cal:
            raise StageError(f"final fit: no insertion of '{ds.name}' matches the calibration set of "
                             f"pipeline '{cfg.name}' (velocities {cfg.calibration_velocities_mm_s} mm/s)")
        model = _model(ds, tissue, cfg)
        fit, extra = run_final_fit(DeflectionProblem(model, cal), ctx.upstream, start, bounds,
                                   all_measurements=meas, n_starts=cfg.n_starts, seed=cfg.seed,
                                   profile_intervals=cfg.profile_intervals)
        rows = [dict(condition=m.condition.name, depth_mm=1e3 * d, mean_mm=1e3 * w, std_mm=1e3 * s,
                     n_repeats=m.n_repeats)
                for m in meas for d, w, s in zip(m.depth_m, m.deflection_m, m.std_m)]
        pd.DataFrame(rows).to_csv(ctx.out_dir / "measured_deflection.csv", index=False, float_format="%.6g")
        fit.to_pandas().to_csv(ctx.out_dir / "tissue_fit.csv", index=False)
        return dict(fit=fit.to_dict(), values=fit.values, stderr=fit.stderr,
                    intervals={k: list(v) if v else None for k, v in fit.intervals.items()},
                    tissue=dataclasses.asdict(dataclasses.replace(tissue, **fit.values)),
                    calibration_conditions=[m.condition.name for m in cal], **extra,
                    conditions=[dataclasses.asdict(m.condition) for m in meas])
    return run


def build_stages(ds: Dataset, cfg: PipelineConfig, out_root: Path) -> list[Stage]:
    """All stages of ``needle-id fit`` for one dataset."""
    from .validation_stage import validation_stage

    def files(kind: str, keys: tuple[str, ...]) -> tuple[Path, ...]:
        return tuple(Path(e.file(k)) for e in ds.experiments(kind=kind) for k in keys)

    stages = [
        Stage("friction", _friction(ds), inputs=files("friction", ("ft", "robot")),
              describe=f"friction experiments of {ds.root}"),
        Stage("relaxation", _relaxation(ds), inputs=files("relaxation", ("force",)),
              describe=f"relaxation experiments of {ds.root}"),
        Stage("cutting", _cutting(ds), depends_on=("friction", "relaxation"),
              inputs=files("cutting", ("ft", "robot")), describe=f"cutting experiments of {ds.root}"),
    ]
    cal = ds.calibration()
    stages.append(Stage("camera", _camera(ds, out_root),
                        inputs=tuple(cal.images()) if cal is not None else (),
                        describe=f"calibration images of {ds.root}"))
    track_names = []
    for exp in ds.experiments(kind="insertion"):
        name = f"track-{exp.id}"
        track_names.append(name)
        stages.append(Stage(name, _track(ds, exp, cfg, out_root), depends_on=("camera",),
                            inputs=tuple(Path(exp.file(k)) for k in ("frames", "frame_times", "robot")),
                            settings=dict(axis=cfg.tracking_axis), describe=f"insertion '{exp.id}'"))
    fit_settings = cfg.as_settings()
    stages.append(Stage("final-fit", _final_fit(ds, cfg),
                        depends_on=("friction", "relaxation", "cutting", *track_names),
                        inputs=(ds.root / "manifest.toml",), settings=fit_settings,
                        describe="tracked insertions"))
    stages.append(Stage("validation", validation_stage(ds, cfg, _model, _measurements, _is_calibration),
                        depends_on=("final-fit", "friction", "relaxation", "cutting", *track_names),
                        settings=fit_settings, describe="all insertions"))
    return stages

