"""Insertions of a dataset as the final fit and validation see them: conditions, tracked
curves, the measurement per condition (with failed repeats dropped) and the model."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import pandas as pd

from ..data import Dataset, Experiment
from ..errors import StageError
from ..params import TissueParams
from .config import PipelineConfig

__all__ = ["condition_of", "insertion_curve", "Measurements", "measurements", "is_calibration",
           "build_model", "stage_acceleration_of", "force_records"]


def condition_of(exp: Experiment):
    """The :class:`InsertionCondition` of an insertion experiment (repeats share it)."""
    from ..identify.problem import InsertionCondition

    s = exp.settings
    rot = tuple(1e-3 * float(d) for d in s.get("rotations_mm", ()))
    v = float(s["velocity_mm_s"])
    name = f"v{v:02g}" + ("-rot" + "-".join(f"{1e3 * d:g}" for d in rot) if rot else "") \
        + ("-tpl" if s.get("template") else "")
    return InsertionCondition(name, 1e-3 * v, 1e-3 * float(s["depth_mm"]), rot, bool(s.get("template")))


def stage_acceleration_of(exps: list[Experiment]) -> float:
    """Median stage acceleration [m/s^2] of insertions from their robot logs (``inf``: a step start).

    See :func:`needle_id.identify.problem.stage_acceleration_m_s2`; rounded to 3 digits so
    that a condition's repeats share one value. An experiment without a usable robot log
    is skipped; none at all gives ``inf`` (constant velocity from the surface).
    """
    from ..identify.problem import stage_acceleration_m_s2

    vals = []
    for exp in exps:
        try:
            r = exp.load_robot()
            vals.append(stage_acceleration_m_s2(r["time_s"].to_numpy(float), 1e-3 * r["position_mm"].to_numpy(float)))
        except (OSError, KeyError, ValueError):     # no usable log (ParameterError is a ValueError)
            continue
    if not vals:
        return float("inf")
    a = float(np.median(vals))
    return a if not np.isfinite(a) else float(f"{a:.3g}")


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


@dataclass(frozen=True)
class Measurements:
    """One :class:`DeflectionMeasurement` per condition and the insertions left out (id -> reason)."""

    items: list[Any]
    dropped: dict[str, str] = field(default_factory=dict)
    experiments: dict[str, list[Experiment]] = field(default_factory=dict)


#: The last few :func:`measurements` of this process, by the bytes they read: the final fit and
#: the validation stage (run one after the other, usually by the same worker) need the same ones.
_MEASURED: "OrderedDict[str, Measurements]" = OrderedDict()
_MEASURED_KEEP = 4


def _measurements_key(ds: Dataset, upstream: Mapping[str, Any], cfg: PipelineConfig,
                      file_of: Callable[[str, str], Path], upstream_keys: Mapping[str, str] | None = None) -> str | None:
    """Hash of everything :func:`measurements` reads (None when a file cannot be read).

    A tracking stage's content key covers its track file and the robot log (inputs of the
    stage), so with the keys of the tracking stages only the manifest is hashed; without
    them (or for a stage without one) the track file and the robot log are.
    """
    from ..io.provenance import file_sha256

    keys = upstream_keys or {}
    h = hashlib.sha256(f"{ds.root}\0{cfg.grid_step_mm!r}\0{cfg.min_depth_mm!r}".encode())
    try:
        h.update(file_sha256(ds.manifest.path).encode())
        for exp in ds.experiments(kind="insertion"):
            stage = f"track-{exp.id}"
            tr = upstream.get(stage)
            h.update(f"\0{exp.id}\0".encode())
            if tr is None:
                h.update(b"-")
            elif key := keys.get(stage):
                h.update(f"key:{key}".encode())
            else:
                h.update(file_sha256(file_of(stage, tr.tip_track)).encode())
                h.update(file_sha256(exp.file("robot")).encode())
    except (OSError, ValueError, AttributeError):
        return None
    return h.hexdigest()


def measurements(ds: Dataset, upstream: Mapping[str, Any], cfg: PipelineConfig,
                 file_of: Callable[[str, str], Path], upstream_keys: Mapping[str, str] | None = None) -> Measurements:
    """Measured deflection per condition from the tracking stages' results.

    An insertion whose tracking stage failed (absent from ``upstream``) or whose
    track has no usable curve drops out of its condition with a reason; a
    condition with no usable repeat left raises :class:`StageError` naming its
    insertions.  ``file_of(stage, relative)`` resolves a stage's file.  A second
    call on the same inputs in this process (the tracking stages' content keys,
    ``upstream_keys``, or else the bytes of the track files and robot logs; and the
    manifest) reuses the first one's result (the validation stage after the final fit).
    """
    key = _measurements_key(ds, upstream, cfg, file_of, upstream_keys)
    if key is not None and key in _MEASURED:
        return _copy(_MEASURED[key])
    found = _measure(ds, upstream, cfg, file_of)
    if key is not None:
        _MEASURED[key] = _copy(found)
        while len(_MEASURED) > _MEASURED_KEEP:
            _MEASURED.popitem(last=False)
    return found


def _copy(m: Measurements) -> Measurements:
    """A copy whose measurements (and their arrays) are not shared with ``m``."""
    return Measurements(copy.deepcopy(m.items), dict(m.dropped), {k: list(v) for k, v in m.experiments.items()})


def _measure(ds: Dataset, upstream: Mapping[str, Any], cfg: PipelineConfig,
             file_of: Callable[[str, str], Path]) -> Measurements:
    from ..identify.problem import DeflectionMeasurement

    groups: dict[str, tuple[Any, list]] = {}
    exps: dict[str, list[Experiment]] = {}
    members: dict[str, list[str]] = {}
    dropped: dict[str, str] = {}
    for exp in ds.experiments(kind="insertion"):
        c = condition_of(exp)
        members.setdefault(c.name, []).append(exp.id)
        groups.setdefault(c.name, (c, []))
        stage = f"track-{exp.id}"
        tr = upstream.get(stage)
        if tr is None:
            dropped[exp.id] = f"stage {stage!r} failed"
            continue
        try:
            curve = insertion_curve(file_of(stage, tr.tip_track), cfg.min_depth_mm)
        except (StageError, OSError, KeyError, ValueError) as exc:
            dropped[exp.id] = f"unusable track: {exc}"
            continue
        if curve[0].size < 3:
            dropped[exp.id] = "fewer than 3 tracked points deeper than min_depth_mm"
            continue
        groups[c.name][1].append(curve)
        exps.setdefault(c.name, []).append(exp)
    empty = [n for n, (_, reps) in groups.items() if not reps]
    if empty:
        why = "; ".join(f"{n}: " + ", ".join(f"{e} ({dropped.get(e, '?')})" for e in members[n]) for n in empty)
        raise StageError(f"condition(s) with no usable repeat: {why}")
    # the stage's finite acceleration shapes the entry transient, which the cut path keeps
    items = [DeflectionMeasurement.from_repeats(
        dataclasses.replace(c, acceleration_m_s2=stage_acceleration_of(exps[n])), reps,
        grid_step_m=1e-3 * cfg.grid_step_mm, min_depth_m=1e-3 * cfg.min_depth_mm)
        for n, (c, reps) in groups.items()]
    return Measurements(items, dropped, exps)


def force_records(found: Measurements, names: Any = None) -> dict[str, list[Any]]:
    """Robot position and base ``Fx`` of every used insertion, per condition, in repeat order.

    For :func:`needle_id.identify.insertion_force.attach_insertion_forces` (each condition is
    then simulated with the cutting force its own insertions measured). A condition one of
    whose insertions has no usable robot or F/T record is left out (it keeps the cutting law).
    """
    from ..identify.insertion_force import InsertionForceRecord
    from ..identify.runners import _robot_ft

    out: dict[str, list[Any]] = {}
    for name, exps in found.experiments.items():
        if names is not None and name not in names:
            continue
        try:
            recs = []
            for exp in exps:
                t, x, f = _robot_ft(exp)
                recs.append(InsertionForceRecord(t, x, f, label=exp.id))
        except (OSError, KeyError, ValueError):      # no usable F/T or robot record (DatasetError is a ValueError)
            continue
        out[name] = recs
    return out


def is_calibration(c, cfg: PipelineConfig) -> bool:
    """Whether condition ``c`` belongs to the pipeline's calibration set."""
    v_ok = any(abs(1e3 * c.velocity_m_s - v) < 1e-6 for v in cfg.calibration_velocities_mm_s)
    return (v_ok and (bool(c.rotation_depths_m) == cfg.calibration_rotations)
            and (c.template == cfg.calibration_template))


def build_model(ds: Dataset, tissue: TissueParams, cfg: PipelineConfig):
    """The :class:`TissueModel` of the final fit (pipeline's free fields, numerics and model options)."""
    from ..identify.problem import TissueModel

    return TissueModel(ds.needle(), tissue, free=cfg.free, template=ds.template(),
                       settings=cfg.simulation_settings())
