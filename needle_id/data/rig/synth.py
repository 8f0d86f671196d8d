"""Orchestration of the virtual rig: truth in, a complete raw dataset folder out."""

from __future__ import annotations

import dataclasses
import zlib
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from ... import __version__
from ...io import atomic_output_dir
from ...model import (
    InsertionProfile,
    RotationSchedule,
    SimulationResult,
    SimulationSettings,
    simulate,
)
from ...params import CarrierParams, TissueParams
from ...io.toml import dumps_toml
from .camera import (
    Scene,
    board_poses,
    make_scene,
    needle_outline_mm,
    render_board,
    render_frame,
)
from .protocol import ExperimentSpec, experiment_specs
from .relaxation import relaxation_record
from .sensors import (
    MotionPlan,
    default_formats,
    encoder_columns,
    ft_columns,
    trapezoid_moves,
    write_csv_gz,
)
from .truth import Truth, load_truth, truth_to_dict
from .truth_model import ForeignRun, TruthModelInput, run_truth_model

__all__ = [
    "experiment_rng",
    "manifest_dict",
    "motion_plan",
    "plan_profile",
    "simulate_experiment",
    "synthesize_dataset",
    "synthesize_from_truth",
    "trial_tissue",
]


def experiment_rng(seed: int, key: str) -> np.random.Generator:
    """Independent, order-free random stream for one experiment (``key``) of a seeded dataset."""
    return np.random.default_rng([int(seed), zlib.crc32(key.encode("utf-8"))])


def trial_tissue(truth: Truth, seed: int, exp_id: str, *, cutting_only: bool = False,
                 friction_only: bool = False) -> TissueParams:
    """Per-trial tissue: K_s, C_s, K_I0 and the friction levels scattered as the truth says."""
    base = truth.tissue_params()
    sc = truth.scatter
    z = experiment_rng(seed, "scatter/" + exp_id).standard_normal(4)
    fr = base.friction
    f = 1.0 + sc.friction_rel * z[3]
    friction = dataclasses.replace(fr, coulomb_N_m=fr.coulomb_N_m * f, static_N_m=fr.static_N_m * f,
                                   viscous_Ns_m2=fr.viscous_Ns_m2 * f)
    ks = base.stiffness_Ks_N_m2 * (1.0 + sc.Ks_rel * z[0])
    cs = base.damping_Cs_Ns_m2 * (1.0 + sc.Cs_rel * z[1])
    k0 = base.K_I0_Pa_sqrt_m * (1.0 + sc.K_I0_rel * z[2])
    if friction_only:
        ks, cs, k0 = base.stiffness_Ks_N_m2, base.damping_Cs_Ns_m2, base.K_I0_Pa_sqrt_m
    if cutting_only:
        ks, cs = base.stiffness_Ks_N_m2, base.damping_Cs_Ns_m2
    return dataclasses.replace(base, stiffness_Ks_N_m2=ks, damping_Cs_Ns_m2=cs, K_I0_Pa_sqrt_m=k0,
                               friction=friction)


def motion_plan(truth: Truth, spec: ExperimentSpec) -> MotionPlan:
    """True carrier motion of an experiment (1 kHz), including the rest before and after."""
    p, s, acc = truth.protocol, spec.settings, 1e-3 * truth.encoder.acceleration_mm_s2
    if spec.kind in ("cutting", "insertion"):
        return trapezoid_moves([(p.pre_s, 1e-3 * s["depth_mm"], 1e-3 * s["velocity_mm_s"]),
                                (p.post_s, 1e-3 * s["depth_mm"], 0.0)], acc)
    if spec.kind != "friction":
        raise ValueError(f"no motion plan for kind {spec.kind!r}")
    f = p.friction
    top = 1e-3 * (f.mean_depth_mm + f.amplitude_mm)
    pre = trapezoid_moves([(p.pre_s, top, 1e-3 * f.pre_velocity_mm_s), (f.pause_s, top, 0.0)], acc)
    n = int(round(f.duration_s * 1000.0))
    tau = np.arange(1, n + 1) / 1000.0
    w0, w1, T = 2 * np.pi * f.f_start_Hz, 2 * np.pi * f.f_end_Hz, f.duration_s
    ph = w0 * tau + 0.5 * (w1 - w0) * tau**2 / T
    om = w0 + (w1 - w0) * tau / T
    a, mid = 1e-3 * f.amplitude_mm, 1e-3 * f.mean_depth_mm
    x = mid + a * np.cos(ph)
    v = -a * om * np.sin(ph)
    ac = -a * om**2 * np.cos(ph) - a * (w1 - w0) / T * np.sin(ph)
    npost = int(round(p.post_s * 1000.0))
    t = np.concatenate([pre.time_s, pre.time_s[-1] + np.arange(1, n + npost + 1) / 1000.0])
    return MotionPlan(t, np.concatenate([pre.position_m, x, np.full(npost, x[-1])]),
                      np.concatenate([pre.velocity_m_s, v, np.zeros(npost)]),
                      np.concatenate([pre.acceleration_m_s2, ac, np.zeros(npost)]))


def plan_profile(plan: MotionPlan) -> InsertionProfile:
    """Simulator profile through the plan's samples (knots only where the velocity changes)."""
    acc = plan.acceleration_m_s2 != 0.0
    keep = acc.copy()
    keep[1:] |= acc[:-1]
    keep[:-1] |= acc[1:]
    keep[0] = keep[-1] = True
    return InsertionProfile.from_samples(plan.time_s[keep], plan.position_m[keep])


def simulate_experiment(truth: Truth, spec: ExperimentSpec, tissue: TissueParams
                        ) -> tuple[MotionPlan, InsertionProfile, SimulationResult, NDArray[np.float64]]:
    """Simulate one friction, cutting or insertion experiment at the rig's fine settings.

    Returns
    -------
    plan : MotionPlan
        True motion.
    profile : InsertionProfile
        The simulator's profile through the plan.
    result : SimulationResult or ForeignRun
        Simulator output on its own time grid (DAQ clock, t = 0 at the start of the record);
        a :class:`~needle_id.data.rig.truth_model.ForeignRun` when the truth names a
        ``[model] callable``.
    rotation_times_s : ndarray
        Times of the 180-degree rotations.
    """
    plan = motion_plan(truth, spec)
    prof = plan_profile(plan)
    s = spec.settings
    needle = truth.needle_params(s.get("needle_length_mm") if spec.kind == "cutting" else None)
    rot = RotationSchedule.at_depths_mm(*s.get("rotations_mm", []))
    templ = truth.template_params() if s.get("template") else None
    effects = truth.effects.options()
    if spec.kind == "friction":
        # the friction test moves back and forth in the cut path, which the SLS path springs do
        # not support (no Maxwell state for withdrawn tissue); it records the axial friction,
        # which the lateral springs do not load, so it is rendered with Kelvin-Voigt springs
        effects = {k: v for k, v in effects.items() if k not in ("sls_tau_s", "sls_ratio")}
    settings = SimulationSettings(n_modes=truth.simulation.n_modes, step_m=truth.simulation.step_m,
                                  **effects)
    carrier = CarrierParams(mass_kg=truth.phantom.carrier_mass_kg)
    if truth.model.callable:
        inp = TruthModelInput(kind=spec.kind, experiment_id=spec.id, needle=needle, tissue=tissue,
                              profile=prof, rotations=rot, template=templ, carrier=carrier,
                              options=settings.split()[0], n_modes=truth.simulation.n_modes,
                              step_m=truth.simulation.step_m, parameters=dict(truth.model.parameters))
        return plan, prof, run_truth_model(truth.model.callable, inp), rot.event_times_s(prof)
    res = simulate(needle, tissue, prof, rotations=rot, template=templ, carrier=carrier, settings=settings)
    return plan, prof, res, rot.event_times_s(prof)


def _loads(plan: MotionPlan, prof: InsertionProfile, res: SimulationResult,
           mass_kg: float, needle_mass_per_length: float) -> dict[str, NDArray]:
    """Carrier loads at 1 kHz; the simulator's grid inertia is replaced by the plan's acceleration."""
    t = res.time_s
    # replace the simulator's carrier acceleration (the profile's knot estimate) by the
    # plan's exact 1 kHz acceleration
    acc_n = prof.acceleration(t)
    acc_1k = plan.acceleration_m_s2
    fx = res.Fx_N - mass_kg * acc_n
    if isinstance(res, ForeignRun):
        wint = res.deflection_integral()                             # int_0^l w dx
    else:
        xs = np.linspace(0.0, res.modes.length_m, 801)
        a0l = np.trapezoid(res.modes.W(xs), xs, axis=0)             # int_0^l W_i dx
        wint = res.phi @ a0l
    rho_a = needle_mass_per_length
    mz = res.Mz_Nm + rho_a * acc_n * wint
    mz_1k = np.interp(plan.time_s, t, mz) - rho_a * acc_1k * np.interp(plan.time_s, t, wint)
    return {"Fx_N": np.interp(plan.time_s, t, fx) + mass_kg * acc_1k,
            "Fy_N": np.interp(plan.time_s, t, res.Fy_N),
            "Mz_Nm": mz_1k}


def _write_ft_robot(root: Path, truth: Truth, spec: ExperimentSpec, plan: MotionPlan,
                    loads: dict[str, NDArray], rot_times: NDArray, rng: np.random.Generator) -> None:
    fmt = default_formats(truth.ft, truth.encoder)
    cols = ft_columns(rng, plan.time_s, loads, truth.ft)
    (root / spec.files["ft"]).parent.mkdir(parents=True, exist_ok=True)
    write_csv_gz(root / spec.files["ft"], cols, fmt)
    write_csv_gz(root / spec.files["robot"], encoder_columns(rng, plan, rot_times, truth.encoder), fmt)


def _tip_plane_mm(truth: Truth, res: SimulationResult, t: NDArray) -> NDArray:
    cam = truth.camera
    X = np.interp(t, res.time_s, res.depth_m)
    # from the entry point: a pre-curved needle's tip touches the surface off the clamp axis
    w = np.interp(t, res.time_s, res.tip_deflection_m) - res.tip_deflection_m[0]
    d = np.asarray(cam.insertion_direction, float)
    d = d / np.linalg.norm(d)
    return np.asarray(cam.entry_point_mm) + 1e3 * X[:, None] * d + 1e3 * w[:, None] * np.array([-d[1], d[0]])


def frame_schedule(truth: Truth, res: SimulationResult, duration_s: float) -> tuple[NDArray, NDArray]:
    """Camera frames kept for an insertion: (frame indices, DAQ times).

    Camera frame ``k`` is exposed at camera time ``k / fps``, i.e. DAQ time
    ``k / fps - clock_offset_s``.  A frame is kept when the tip moved at least
    ``min_tip_step_mm`` since the last kept frame, or ``static_frame_interval_s``
    passed (so the rests before and after the motion are seen too).
    """
    cam = truth.camera
    k0 = int(np.ceil(cam.clock_offset_s * cam.fps - 1e-9))
    k1 = int(np.floor((duration_s + cam.clock_offset_s) * cam.fps + 1e-9))
    ks = np.arange(k0, k1 + 1)
    td = ks / cam.fps - cam.clock_offset_s
    tips = _tip_plane_mm(truth, res, td)
    keep = np.zeros(ks.size, bool)
    last, last_t = None, -np.inf
    for i in range(ks.size):
        if (last is None or np.hypot(*(tips[i] - last)) >= cam.min_tip_step_mm
                or td[i] - last_t >= cam.static_frame_interval_s - 1e-9):
            keep[i], last, last_t = True, tips[i], td[i]
    return ks[keep], td[keep]


def _write_frames(root: Path, truth: Truth, spec: ExperimentSpec, scene: Scene, res: SimulationResult,
                  duration_s: float, needle_radius_mm: float, rng: np.random.Generator) -> int:
    cam = truth.camera
    ks, td = frame_schedule(truth, res, duration_s)
    l = float(res.length_m if isinstance(res, ForeignRun) else res.modes.length_m)
    x = np.concatenate([np.linspace(0.0, l - 0.02, 60), np.linspace(l - 0.02, l, 41)[1:]])
    e, d = np.asarray(cam.entry_point_mm, float), np.asarray(cam.insertion_direction, float)
    occ = []
    if spec.settings.get("template"):
        tp = truth.template
        dn = d / np.linalg.norm(d)
        nn = np.array([-dn[1], dn[0]])
        s0, s1 = -1e3 * (tp.distance_m + tp.length_m), -1e3 * tp.distance_m
        occ.append(np.array([e + s0 * dn - 18 * nn, e + s1 * dn - 18 * nn, e + s1 * dn + 18 * nn,
                             e + s0 * dn + 18 * nn]))
    path = root / spec.files["frames"]
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*cam.codec), cam.fps,
                             (cam.width_px, cam.height_px), False)
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write {cam.codec} video to {path}")
    try:
        for t in td:
            X = float(np.interp(t, res.time_s, res.depth_m))
            centre = needle_outline_mm(e, d, x, res.shape(x, float(t)), X, l)
            writer.write(render_frame(scene, cam, centre, needle_radius_mm, rng, occ))
    finally:
        writer.release()
    # ``frame`` numbers the frames in file order (the loader's contract); ``time_s`` is the
    # camera-clock time of each, k / fps for the camera's own frame counter k
    write_csv_gz(root / spec.files["frame_times"],
                 {"frame": np.arange(ks.size, dtype=float), "time_s": ks / cam.fps},
                 {"frame": "%.0f", "time_s": "%.6f"})
    return int(ks.size)


def _run(root: Path, truth: Truth, spec: ExperimentSpec, seed: int, scene: Scene | None) -> dict[str, Any]:
    """Synthesise one experiment into ``root``; returns its per-trial truth record."""
    rng = experiment_rng(seed, spec.id)
    rec: dict[str, Any] = {"id": spec.id, "kind": spec.kind}
    if spec.kind == "relaxation":
        tp = truth.tissue_params()
        cols = relaxation_record(rng, spec.settings["depth_mm"], spec.settings["velocity_mm_s"],
                                 spec.settings["hold_s"], truth.protocol.pre_s, tp.youngs_modulus_Pa,
                                 tp.poisson_ratio, truth.relaxation)
        (root / spec.files["force"]).parent.mkdir(parents=True, exist_ok=True)
        write_csv_gz(root / spec.files["force"], cols, default_formats(truth.ft, truth.encoder))
        rec.update(youngs_modulus_Pa=tp.youngs_modulus_Pa, contact_time_s=truth.protocol.pre_s)
        return rec
    if spec.kind == "calibration":
        folder = root / spec.files["images"]
        folder.mkdir(parents=True, exist_ok=True)
        for i, (rv, tv) in enumerate(board_poses(truth.camera, truth.board, rng)):
            img = render_board(truth.camera, truth.board, rv, tv, rng)
            if i == 0:
                cv2.imwrite(str(folder / "board-00.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
            else:
                cv2.imwrite(str(folder / f"board-{i:02d}.jpg"), img,
                            [cv2.IMWRITE_JPEG_QUALITY, truth.board.jpeg_quality])
            rec[f"pose_{i:02d}"] = {"rvec": [float(v) for v in rv], "tvec_mm": [float(v) for v in tv]}
        return rec
    tissue = trial_tissue(truth, seed, spec.id, cutting_only=spec.kind == "cutting",
                          friction_only=spec.kind == "friction")
    plan, prof, res, rot_t = simulate_experiment(truth, spec, tissue)
    needle = truth.needle_params(spec.settings.get("needle_length_mm") if spec.kind == "cutting" else None)
    loads = _loads(plan, prof, res, truth.phantom.carrier_mass_kg, needle.mass_per_length_kg_m)
    _write_ft_robot(root, truth, spec, plan, loads, rot_t, rng)
    fr = tissue.friction
    rec.update(stiffness_Ks_N_m2=tissue.stiffness_Ks_N_m2, damping_Cs_Ns_m2=tissue.damping_Cs_Ns_m2,
               K_I0_Pa_sqrt_m=tissue.K_I0_Pa_sqrt_m, coulomb_N_m=fr.coulomb_N_m, static_N_m=fr.static_N_m,
               viscous_Ns_m2=fr.viscous_Ns_m2, rotation_times_s=[float(v) for v in rot_t],
               final_tip_deflection_mm=1e3 * res.final_tip_deflection_m)
    if spec.kind == "cutting" and res.cutting_axial_N is not None:
        i = int(np.argmin(np.abs(res.depth_m - 0.75 * res.depth_m.max())))
        rec.update(cutting_axial_N_at_75pct=float(res.cutting_axial_N[i]))
    if spec.kind == "insertion":
        radius = 1e3 * truth.needle_params().outer_radius_m
        rec["n_frames"] = _write_frames(root, truth, spec, scene, res, plan.duration_s, radius, rng)
    return rec


def manifest_dict(truth: Truth, specs: list[ExperimentSpec]) -> dict[str, Any]:
    """The dataset's ``manifest.toml`` content (schema version 1)."""
    cam = truth.camera
    tp = truth.tissue_params()
    has_calib = any(s.kind == "calibration" for s in specs)
    return {
        "schema_version": 1,
        "name": truth.name,
        "description": truth.description,
        "phantom": {"tissue": truth.phantom.tissue, "description": truth.phantom.description,
                    "poisson_ratio": tp.poisson_ratio},
        "needle": {"preset": truth.needle},
        "template": {"stiffness_N_m": truth.template.stiffness_N_m, "length_m": truth.template.length_m,
                     "distance_m": truth.template.distance_m},
        "camera": {"calibration": "calib" if has_calib else "none",
                   "entry_point_mm": list(cam.entry_point_mm),
                   "insertion_direction": list(cam.insertion_direction)},
        "experiments": [{"id": s.id, "kind": s.kind, "files": s.files, "settings": s.settings}
                        for s in specs],
    }


def synthesize_from_truth(truth: Truth, out_dir: str | Path, *, seed: int = 0,
                          progress: Callable[[str, int, int], None] | None = None) -> Path:
    """Synthesise a dataset from an in-memory :class:`Truth` (see :func:`synthesize_dataset`).

    ``progress(experiment_id, done, total)`` is called after each experiment.
    """
    specs = experiment_specs(truth)
    out = Path(out_dir)
    with atomic_output_dir(out) as root:
        scene = make_scene(truth.camera, experiment_rng(seed, "scene")) \
            if any(s.kind == "insertion" for s in specs) else None
        trials = []
        for k, spec in enumerate(specs):
            trials.append(_run(root, truth, spec, seed, scene))
            if progress is not None:
                progress(spec.id, k + 1, len(specs))
        header = ("needle-id virtual-rig dataset (synthetic).\n"
                  f"Regenerate: needle-id dataset synth --truth TRUTH_FILE --out DIR --seed {seed}")
        (root / "manifest.toml").write_text(dumps_toml(manifest_dict(truth, specs), header))
        tdict = {"seed": int(seed), "package_version": __version__, **truth_to_dict(truth),
                 "generated": {"opencv_version": cv2.__version__, "trials": trials}}
        (root / "truth.toml").write_text(dumps_toml(
            tdict, "GROUND TRUTH of the virtual rig. No needle-id pipeline reads this file;\n"
                   "the manifest does not reference it. Times are on the DAQ clock."))
    return out.resolve()


def synthesize_dataset(truth_path: str | Path, out_dir: str | Path, *, seed: int = 0,
                       progress: Callable[[str, int, int], None] | None = None) -> Path:
    """Make a complete raw dataset (``docs/datasets.md`` layout) from a truth TOML file.

    Parameters
    ----------
    truth_path : str or Path
        Ground-truth TOML (schema: :mod:`needle_id.data.rig.truth`).
    out_dir : str or Path
        Dataset folder to create or replace (written atomically).
    seed : int
        Seed of every random draw; the same seed gives byte-identical CSVs.
    progress : callable, optional
        ``progress(experiment_id, done, total)`` after each experiment (e.g. a progress bar).

    Returns
    -------
    Path
        The dataset folder.
    """
    return synthesize_from_truth(load_truth(truth_path), out_dir, seed=seed, progress=progress)
