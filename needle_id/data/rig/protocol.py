"""The experiments of a virtual-rig dataset (the paper's Section IV protocol)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .truth import Truth

__all__ = ["ExperimentSpec", "experiment_specs"]


@dataclass(frozen=True)
class ExperimentSpec:
    """One experiment: its manifest id, kind, files (relative paths) and settings."""

    id: str
    kind: str
    files: dict[str, str] = field(hash=False)
    settings: dict[str, Any] = field(hash=False)


def _v(v: float) -> str:
    return f"{v:02.0f}" if float(v).is_integer() else f"{v:04.1f}".replace(".", "p")


def experiment_specs(truth: Truth) -> list[ExperimentSpec]:
    """All experiments the truth's protocol asks for, in manifest order.

    Ids: ``friction-<k>``, ``cut-v<VV>-t<k>``, ``relax-d<DD>``,
    ``ins-v<VV>[-rot<a>[-<b>]][-tpl]-r<k>`` and ``calib``.
    """
    p = truth.protocol
    out: list[ExperimentSpec] = []
    f = p.friction
    for k in range(1, f.trials + 1):
        eid = f"friction-{k}"
        out.append(ExperimentSpec(eid, "friction",
                                  {"ft": f"friction/{eid}_ft.csv.gz", "robot": f"friction/{eid}_robot.csv.gz"},
                                  {"f_start_Hz": f.f_start_Hz, "f_end_Hz": f.f_end_Hz, "duration_s": f.duration_s,
                                   "amplitude_mm": f.amplitude_mm, "mean_depth_mm": f.mean_depth_mm,
                                   "trial": k}))
    c = p.cutting
    for v in c.velocities_mm_s:
        for k in range(1, c.trials + 1):
            eid = f"cut-v{_v(v)}-t{k}"
            out.append(ExperimentSpec(eid, "cutting",
                                      {"ft": f"cutting/{eid}_ft.csv.gz", "robot": f"cutting/{eid}_robot.csv.gz"},
                                      {"velocity_mm_s": float(v), "depth_mm": c.depth_mm, "trial": k,
                                       "needle_length_mm": c.needle_length_mm}))
    r = p.relaxation
    for d in r.depths_mm:
        eid = f"relax-d{_v(d)}"
        out.append(ExperimentSpec(eid, "relaxation", {"force": f"relaxation/{eid}.csv.gz"},
                                  {"depth_mm": float(d), "velocity_mm_s": r.velocity_mm_s, "hold_s": r.hold_s,
                                   "indenter": "flat",
                                   "indenter_diameter_mm": truth.relaxation.indenter_diameter_mm}))
    ext = "avi"
    for run in p.insertions:
        tag = f"ins-v{_v(run.velocity_mm_s)}"
        if run.rotations_mm:
            tag += "-rot" + "-".join(_v(a) for a in run.rotations_mm)
        if run.template:
            tag += "-tpl"
        for k in range(1, run.repeats + 1):
            eid = f"{tag}-r{k}"
            base = f"insertion/{eid}"
            out.append(ExperimentSpec(eid, "insertion",
                                      {"ft": f"{base}/ft.csv.gz", "robot": f"{base}/robot.csv.gz",
                                       "frames": f"{base}/frames.{ext}",
                                       "frame_times": f"{base}/frame_times.csv.gz"},
                                      {"velocity_mm_s": float(run.velocity_mm_s),
                                       "depth_mm": p.insertion_depth_mm,
                                       "rotations_mm": [float(a) for a in run.rotations_mm],
                                       "template": bool(run.template), "repeat": k}))
    if p.calibration:
        b = truth.board
        out.append(ExperimentSpec("calib", "calibration", {"images": "calibration"},
                                  {"board": "checkerboard", "inner_corners": list(b.inner_corners),
                                   "square_mm": b.square_mm, "plane_image": "board-00.png"}))
    ids = [e.id for e in out]
    if len(set(ids)) != len(ids):
        from ...errors import ParameterError
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ParameterError(f"truth: the protocol gives duplicate experiment ids {dup}")
    return out
