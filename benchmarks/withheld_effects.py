"""Withheld-effects harness of the sim-to-real diagnosis (issue 11, section 4).

    nice -n 10 python benchmarks/withheld_effects.py [--cases a,b,...] [--quick] [--workers 2] [--json out.json]

Virtual-rig insertion data are generated with one withheld effect each (every
implemented catalogue effect that data can carry, at a realistic magnitude),
with none (several phantoms and seeds), and with one effect the catalogue does
not contain; the fit and the diagnosis then run **blind**: they get the tracked
tip curves, the conditions and the sub-model (friction, cutting, relaxation)
values identified from the rig's raw records, never the truth.  Printed: the
confusion matrix (true effect x first-ranked accepted effect, or "nothing
significant" split into "no gap" / "not explained") and per dataset the
held-out gap closed.

Data (what is and is not in the loop):

* phantoms: the demo gelatin truth and member 1 of the recovery family
  (``needle_id.data.rig.family``), K_s/C_s/K_I0/friction scattered per trial as
  the rig does (4 %, 5 %, 2 %, 3 %);
* insertions: the rig's trapezoidal motion simulated at its fine numerics
  (8 modes, 0.05 mm fixed step) with the withheld effect, the tip sampled every
  0.6 mm of travel (the rig's frame rule) with 0.03 mm white tracking noise --
  the camera rendering and tip tracking are skipped (as in
  ``benchmarks/recovery.py``), so camera effects are applied to the tip path;
* upstream (``--upstream identified``, default): the rig's friction, cutting and
  relaxation records, once per phantom, through the same runners as
  ``needle-id fit``; ``--upstream nominal`` uses the gelatin preset instead
  (quick runs and the test suite: then only K_s and C_s differ from the truth);
* fit: K_s and C_s on the calibration conditions with the paper-protocol
  numerics (7 modes, 0.2 mm fixed step); diagnosis: every implemented candidate,
  ``needle_id.diagnose.run_diagnosis``.

Protocol (100 mm, 1 mm grid, 3 repeats each): calibration v10, v20, v50,
v05-rot40, v20-rot50, v10-tpl; held out v30, v10-rot60, v05-rot40-70, v20-tpl.
(With 2 repeats the per-condition repeat spread, hence the noise floor, was
too noisy an estimate: a held-out condition whose two repeats happened to agree
looked like a gap.)  Rotation and template insertions calibrate too: the refit is on
calibration insertions only, so an effect that acts only after rotations or in
the template could not be fitted otherwise (the paper protocol's calibration
has neither; docs/diagnosis.md says what that means for the demo).

Cases whose truth has another form than the candidate expected to explain it
(``differs``) are marked in the table; see ``CASES`` and docs/diagnosis.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from needle_id.data.rig.family import DEMO, phantom_family, small_protocol  # noqa: E402
from needle_id.data.rig.synth import experiment_rng, motion_plan, plan_profile, trial_tissue  # noqa: E402
from needle_id.data.rig.truth import Truth, truth_from_dict  # noqa: E402
from needle_id.data.rig.protocol import ExperimentSpec  # noqa: E402
from needle_id.diagnose import implemented_effects, run_diagnosis  # noqa: E402
from needle_id.diagnose.evidence import FORCE_STREAMS, StreamSeries, pooled_floor  # noqa: E402
from needle_id.diagnose.model_adapter import ModelSpec, refit  # noqa: E402
from needle_id.identify.problem import DeflectionMeasurement, InsertionCondition  # noqa: E402
from needle_id.model import InsertionProfile, RotationSchedule, SimulationSettings, simulate  # noqa: E402
from needle_id.params import CarrierParams, tissue_preset  # noqa: E402

__all__ = ["Case", "CASES", "Run", "CALIBRATION", "HELDOUT", "generate", "run_case", "confusion", "main"]

FREE = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")
TRACKING_NOISE_M = 3e-5
FRAME_STEP_M = 6e-4
DEPTH_MM = 100.0
FIT_MODES = 8
NOTHING, NOGAP, UNEXPLAINED = "nothing significant", "nothing: no gap", "nothing: not explained"


@dataclass(frozen=True)
class Run:
    """One insertion condition of the harness protocol."""

    velocity_mm_s: float
    rotations_mm: tuple[float, ...] = ()
    template: bool = False
    repeats: int = 3

    @property
    def condition(self) -> InsertionCondition:
        """The condition the fit sees (constant velocity, commanded rotations)."""
        name = f"v{self.velocity_mm_s:02g}" + ("-rot" + "-".join(f"{r:g}" for r in self.rotations_mm)
                                               if self.rotations_mm else "") + ("-tpl" if self.template else "")
        return InsertionCondition(name, 1e-3 * self.velocity_mm_s, 1e-3 * DEPTH_MM,
                                  tuple(1e-3 * r for r in self.rotations_mm), self.template)


CALIBRATION = (Run(10), Run(20), Run(50), Run(5, (40,)), Run(20, (50,)), Run(10, (), True))
HELDOUT = (Run(30), Run(10, (60,)), Run(5, (40, 70)), Run(20, (), True))


@dataclass(frozen=True)
class Case:
    """One withheld-effect dataset.

    Attributes
    ----------
    name : str
        Dataset label.
    truth : str
        The withheld effect (``"none"``, a catalogue name, or ``"ooc:<what>"``).
    expect : tuple of str
        Accepted first-ranked effects; ``()``: nothing significant; ``("not explained",)``: out of catalogue.
    form : str
        How the truth makes the effect.
    differs : bool
        The truth's form differs from the candidate expected to explain it.
    phantom, seed : int
        Phantom (0 demo gelatin, 1 family member 1) and data seed.
    options : dict
        Constant ``SimulationSettings`` fields of the truth simulation.
    """

    name: str
    truth: str
    expect: tuple[str, ...]
    form: str
    differs: bool = False
    phantom: int = 0
    seed: int = 1
    options: dict[str, Any] = field(default_factory=dict)
    per_trial: dict[str, tuple[float, float]] = field(default_factory=dict)   # option -> uniform (lo, hi) per insertion
    torsion_time_s: tuple[float, float] | None = None                        # (delay, duration) of the turn in time
    friction_scale: float = 1.0
    slip_mm: tuple[float, float] | None = None                                # uncommanded flip: (depth, jitter)
    scale_xy: tuple[float, float] = (0.0, 0.0)
    rotation_rad: float = 0.0
    clock_s: float = 0.0


DEPTH_TISSUE = ("tissue_layer", "tissue_gradient")
CASES: tuple[Case, ...] = (
    Case("none-a1", "none", (), "no effect", phantom=0, seed=1),
    Case("none-b2", "none", (), "no effect", phantom=1, seed=2),
    Case("none-a3", "none", (), "no effect", phantom=0, seed=3),
    Case("none-b4", "none", (), "no effect", phantom=1, seed=4),
    Case("camera_scale", "camera_scale", ("camera_scale",),
         "anisotropic: depth +8 %, deflection +6 % (board square 6.5 mm entered as 6.0, fy 2 % off fx)", True,
         0, 11, scale_xy=(0.08, 0.06)),
    Case("camera_rotation", "camera_rotation", ("camera_rotation",), "tip path turned by 0.015 rad", False, 0, 12,
         rotation_rad=0.015),
    Case("clock_offset", "clock_offset", ("clock_offset",),
         "depth read from the robot 0.2 s late, through the real trapezoidal motion (not V tau)", True, 0, 13,
         clock_s=0.2),
    Case("torsion_lag", "torsion_lag", ("torsion_lag",),
         "the bevel turn starts 0.2 s late and takes 0.8 s (a depth lag growing with velocity)", True, 0, 14,
         torsion_time_s=(0.2, 0.8)),
    Case("tissue_gradient", "tissue_gradient", DEPTH_TISSUE, "K_s exp(6/m d)", False, 0, 15,
         options=dict(stiffness_gradient_1_m=6.0)),
    Case("tissue_layer", "tissue_layer", DEPTH_TISSUE,
         "2x stiffer below an uneven interface: depth uniform 35-55 mm per insertion site", True, 0, 16,
         options=dict(layer_ratio=2.0), per_trial=dict(layer_depth_m=(0.035, 0.055))),
    Case("strain_stiffening", "strain_stiffening", ("strain_stiffening",), "K_s u (1 + 3e5/m^2 u^2)", False, 0, 17,
         options=dict(stiffening_1_m2=3e5)),
    Case("pre_curvature", "pre_curvature", ("pre_curvature",), "rest curvature 0.2 /m", False, 0, 18,
         options=dict(pre_curvature_1_m=0.2)),
    Case("template_clearance", "template_clearance", ("template_clearance",),
         "free play uniform 0.1-0.3 mm per insertion (worn hole)", True, 0, 19,
         per_trial=dict(template_clearance_m=(1e-4, 3e-4))),
    Case("material_damping", "material_damping", ("material_damping",), "damping_frame = material", False, 0, 20,
         options=dict(damping_frame="material")),
    Case("follower_tip_force", "follower_tip_force", ("follower_tip_force",), "tip_force = follower", False, 0, 21,
         options=dict(tip_force="follower")),
    Case("insertion_friction", "insertion_friction", ("insertion_friction",),
         "friction levels x2.5 during insertions only", False, 0, 22, friction_scale=2.5),
    Case("sls_springs", "sls_springs", ("sls_springs",),
         "standard linear solid path springs: 30 % of K_s relaxes with tau 1 s", False, 0, 24,
         options=dict(sls_tau_s=1.0, sls_ratio=0.3)),
    Case("ooc-collet-slip", "ooc:collet slip", ("not explained",),
         "uncommanded 180 deg bevel flip at 65 +- 3 mm in every insertion (the collet slips)", True, 0, 23,
         slip_mm=(65.0, 3.0)),
)


# ---- truth and upstream ------------------------------------------------------------------------

def phantom_truth(k: int) -> Truth:
    """Phantom ``k``: 0 the demo gelatin truth (small protocol), 1 member 1 of the recovery family."""
    proto = small_protocol(insertions=False, calibration=False)
    if k == 0:
        return truth_from_dict(dict(name="withheld-gelatin", protocol=proto,
                                    tissue=dict(preset="gelatin", K_I0_Pa_sqrt_m=DEMO["K_I0_Pa_sqrt_m"])))
    d = phantom_family(k, seed=2026, protocol=small_protocol())[k - 1]
    return truth_from_dict(dict(d, protocol=proto))


def upstream_tissue(truth: Truth, seed: int, mode: str, workdir: Path):
    """Sub-model values the fit uses: identified from the rig's raw records, or the gelatin preset."""
    if mode == "nominal":
        t = tissue_preset("gelatin")
        return dataclasses.replace(t, K_I0_Pa_sqrt_m=DEMO["K_I0_Pa_sqrt_m"])
    from needle_id.data import open_dataset
    from needle_id.data.rig import synthesize_from_truth
    from needle_id.identify.runners import relaxation_long_time_modulus, run_cutting, run_friction, run_relaxation

    root = workdir / f"upstream-{truth.name}-{seed}"
    ds = open_dataset(synthesize_from_truth(truth, root / "data", seed=seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fr = run_friction(ds, root / "friction")
        rel = run_relaxation(ds, root / "relaxation")
        e_lt = relaxation_long_time_modulus(ds, rel)
        cut = run_cutting(ds, root / "cutting", friction=fr.lugre_params(), youngs_modulus_Pa=e_lt)
    bf = cut.best_fit
    base = tissue_preset("gelatin")
    return dataclasses.replace(base, K_I0_Pa_sqrt_m=float(bf["K_I0_Pa_sqrt_m"]),
                               limiting_crack_speed_m_s=float(bf["limiting_crack_speed_m_s"]),
                               crack_exponent_m=float(bf["crack_exponent_m"]),
                               youngs_modulus_Pa=float(e_lt) if e_lt else base.youngs_modulus_Pa,
                               friction=fr.lugre_params())


# ---- data --------------------------------------------------------------------------------------

def _profile(truth: Truth, run: Run) -> InsertionProfile:
    spec = ExperimentSpec("x", "insertion", {}, dict(depth_mm=DEPTH_MM, velocity_mm_s=float(run.velocity_mm_s)))
    return plan_profile(motion_plan(truth, spec))


def _insertion(truth: Truth, case: Case, run: Run, k: int, noise: bool = True) -> dict[str, np.ndarray]:
    """One insertion with the case's withheld effect: every stream the recording has.

    Returns ``d``, ``w`` (tracked depth and deflection [m]), ``depth_error_m`` (the camera's
    tip depth minus the robot's depth at the frame's time stamp, at ``d``), and against
    ``robot_m`` (the robot's depth on the frame grid) the base force/torque ``Fx_N``,
    ``Fy_N``, ``Mz_Nm`` with the sensor's noise.  ``noise=False``: no tracking/sensor noise
    (the per-trial tissue scatter stays), for the detectability check.
    """
    eid = f"{run.condition.name}-r{k}"
    rng = experiment_rng(case.seed, "withheld/" + eid)
    tissue = trial_tissue(truth, case.seed, eid)
    if case.friction_scale != 1.0:
        f, s = tissue.friction, case.friction_scale
        tissue = dataclasses.replace(tissue, friction=dataclasses.replace(
            f, coulomb_N_m=s * f.coulomb_N_m, static_N_m=s * f.static_N_m, viscous_Ns_m2=s * f.viscous_Ns_m2))
    opts = dict(case.options)
    for name, (lo, hi) in case.per_trial.items():
        opts[name] = float(rng.uniform(lo, hi))
    if case.torsion_time_s is not None:
        v = 1e-3 * run.velocity_mm_s
        opts.update(rotation_delay_m=v * case.torsion_time_s[0], rotation_span_m=v * case.torsion_time_s[1])
    rot = list(run.rotations_mm)
    if case.slip_mm is not None:
        rot = sorted(rot + [case.slip_mm[0] + float(rng.uniform(-1, 1)) * case.slip_mm[1]])
    settings = SimulationSettings(n_modes=truth.simulation.n_modes, step_m=truth.simulation.step_m, **opts)
    res = simulate(truth.needle_params(), tissue, _profile(truth, run), rotations=RotationSchedule.at_depths_mm(*rot),
                   template=truth.template_params() if run.template else None,
                   carrier=CarrierParams(mass_kg=truth.phantom.carrier_mass_kg), settings=settings)
    x = np.maximum.accumulate(res.depth_m)
    keep = np.concatenate([[True], np.diff(x) > 0])
    d_true = np.arange(0.0, 1e-3 * DEPTH_MM + 1e-12, FRAME_STEP_M)           # a frame per 0.6 mm of tip travel
    t = np.interp(d_true, x[keep], res.time_s[keep])
    w = np.interp(d_true, x[keep], res.tip_deflection_m[keep]) - res.tip_deflection_m[0]   # from the entry point
    robot = np.interp(t + case.clock_s, res.time_s, x) if case.clock_s else d_true   # robot depth at the stamp
    cam_d, w_cam = d_true, w
    if case.rotation_rad:
        c, s = math.cos(case.rotation_rad), math.sin(case.rotation_rad)
        cam_d, w_cam = c * d_true - s * w, s * d_true + c * w
    cam_d, w_cam = (1 + case.scale_xy[0]) * cam_d, (1 + case.scale_xy[1]) * w_cam
    sd = TRACKING_NOISE_M if noise else 0.0
    cam_d = cam_d + rng.normal(0.0, sd, cam_d.size)
    w_cam = w_cam + rng.normal(0.0, sd, w_cam.size)
    # the deflection is labelled with the camera's depth, or the robot's when the clock case reads it
    d = robot if case.clock_s else cam_d
    out = dict(d=d, w=w_cam, depth_error_m=cam_d - robot, robot_m=d_true)
    # one sensor sample per grid point (no averaging over the 1 kHz samples: conservative)
    fn, tn = (truth.ft.force_noise_N, truth.ft.torque_noise_Nm) if noise else (0.0, 0.0)
    for col, sig in (("Fx_N", fn), ("Fy_N", fn), ("Mz_Nm", tn)):
        out[col] = np.interp(d_true, x[keep], np.asarray(getattr(res, col))[keep]) + rng.normal(0.0, sig, t.size)
    return out


def generate(case: Case, truth: Truth | None = None,
             runs: tuple[tuple[Run, ...], tuple[Run, ...]] = (CALIBRATION, HELDOUT), noise: bool = True,
             with_streams: bool = False):
    """Measured conditions (mean over repeats on a 1 mm grid from 3 mm) and their roles.

    ``with_streams``: also the other streams (``StreamSeries``: the depth stream on the
    deflection's grid, the base forces on a 1 mm robot-depth grid 3-97 mm, clear of the
    robot's acceleration phases) as a third return value.
    """
    truth = truth or phantom_truth(case.phantom)
    meas, roles, streams = [], {}, []
    force_grid = np.arange(3e-3, 1e-3 * DEPTH_MM - 3e-3 + 1e-12, 1e-3)
    for role, group in zip(("calibration", "validation"), runs):
        for run in group:
            reps = [_insertion(truth, case, run, k, noise) for k in range(1, run.repeats + 1)]
            m = DeflectionMeasurement.from_repeats(run.condition, [(r["d"], r["w"]) for r in reps], 1e-3, 3e-3)
            meas.append(m)
            roles[run.condition.name] = role
            streams.append(StreamSeries.from_repeats("depth_error_m", run.condition,
                                                     [(r["d"], r["depth_error_m"]) for r in reps], m.depth_m))
            for col in FORCE_STREAMS:
                streams.append(StreamSeries.from_repeats(col, run.condition, [(r["robot_m"], r[col]) for r in reps],
                                                         force_grid))
    return (meas, roles, streams) if with_streams else (meas, roles)


def _null_case(case: Case) -> Case:
    """The same dataset (phantom, seed, per-trial scatter) with the withheld effect switched off."""
    return dataclasses.replace(case, options={}, per_trial={}, torsion_time_s=None, friction_scale=1.0, slip_mm=None,
                               scale_xy=(0.0, 0.0), rotation_rad=0.0, clock_s=0.0)


def is_detectable(det: dict[str, float], repeats: int) -> bool:
    """Detectable in principle: in some stream the effect moves the mean curve by more than its
    standard error, RMS(on - off) > sigma / sqrt(repeats) (``det`` holds RMS(on - off) / sigma)."""
    return bool(max(det.values()) > 1.0 / math.sqrt(repeats))


def counted_right(right: bool, detectable: bool | None, best_single: str | None, expect: tuple[str, ...]) -> bool:
    """Right when counting detectability: the right effect, or nothing claimed for an effect no stream can see."""
    if right or detectable is not False or expect in ((), ("not explained",)):
        return right
    return best_single is None


def detectability(case: Case, truth: Truth, runs, floors: dict[str, float]) -> dict[str, float]:
    """Per stream: RMS of (effect-on minus effect-off truth, noise-free means) over its pooled repeat spread.

    The same insertions (phantom, seed, per-trial tissue scatter) are simulated with and
    without the withheld effect, without tracking or sensor noise; a ratio above
    ``1 / sqrt(repeats)`` means the effect moves that stream's mean curve by more than its
    standard error at this protocol (:func:`is_detectable`; for the deflection before any
    refit: a K_s/C_s refit may still absorb it).
    """
    if case.truth == "none":
        return {}
    on_m, _, on_s = generate(case, truth, runs, noise=False, with_streams=True)
    off_m, _, off_s = generate(_null_case(case), truth, runs, noise=False, with_streams=True)
    out: dict[str, float] = {}
    d = [np.interp(a.depth_m, b.depth_m, b.deflection_m) - a.deflection_m for a, b in zip(on_m, off_m)]
    out["deflection"] = float(np.sqrt(np.mean(np.concatenate(d) ** 2))) / floors["deflection"]
    for name in ("depth_error_m", *FORCE_STREAMS):
        a_ = [x for x in on_s if x.stream == name]
        b_ = [x for x in off_s if x.stream == name]
        d = [np.interp(a.grid_m, b.grid_m, b.mean) - a.mean for a, b in zip(a_, b_)]
        out[name] = float(np.sqrt(np.mean(np.concatenate(d) ** 2))) / floors[name] if floors.get(name) else math.nan
    return out


# ---- fit and blind diagnosis ------------------------------------------------------------------

def run_case(case: Case, base_tissue, truth: Truth | None = None, *, workers: int = 2, effects=None,
             runs: tuple[tuple[Run, ...], tuple[Run, ...]] = (CALIBRATION, HELDOUT), n_second: int = 1,
             streams: bool = True, detect: bool = True) -> dict[str, Any]:
    """Generate the case, fit K_s and C_s blind, run the diagnosis; the verdict against ``case.expect``.

    ``streams``: score the candidates jointly on the depth stream and the base forces as
    well as the deflection (default); ``detect``: also simulate the same insertions
    without the effect and report, per stream, whether the effect is detectable in
    principle (:func:`detectability`).
    """
    t0 = time.perf_counter()
    truth = truth or phantom_truth(case.phantom)
    meas, roles, series = generate(case, truth, runs, with_streams=True)
    floors = {"deflection": float(np.sqrt(np.mean(np.concatenate([m.std_m for m in meas]) ** 2)))}
    floors.update({n: pooled_floor([x for x in series if x.stream == n]) for n in ("depth_error_m", *FORCE_STREAMS)})
    det = detectability(case, truth, runs, floors) if detect else {}
    t_data = time.perf_counter() - t0
    spec = ModelSpec(truth.needle_params(), base_tissue, FREE,
                     SimulationSettings(n_modes=FIT_MODES, step_m=2e-4, stepping="fixed"), truth.template_params())
    cal = [m for m in meas if roles[m.condition.name] == "calibration"]
    start = {"stiffness_Ks_N_m2": 1e5, "damping_Cs_Ns_m2": 1e4}
    jf, _ = refit(spec, (), cal, start, {"stiffness_Ks_N_m2": (1e3, 1e7), "damping_Cs_Ns_m2": (10.0, 1e6)},
                  max_nfev=80)
    values = {f: jf.values[f] for f in FREE}
    spec = dataclasses.replace(spec, tissue=dataclasses.replace(base_tissue, **values))
    bounds = {f: (v / 5, v * 5) for f, v in values.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = run_diagnosis(spec, values, bounds, meas, roles, effects or implemented_effects(), workers=workers,
                          name=case.name, n_second=n_second, streams=series if streams else ())
    a = d.attribution
    ranked = [c.name for c in a.singles if c.status == "ok"]
    # some stream's held-out base RMSE beyond its pooled repeat spread (the diagnosis' "gap" in its own words)
    excess = {"deflection": a.base.heldout_rmse_m / a.noise_floor_m}
    for sname in a.streams:
        fl = {x.condition.name: x.grid_m.size for x in series if x.stream == sname
              and roles[x.condition.name] == "validation"}
        num = sum(n * a.base.stream_rmse[sname][k] ** 2 for k, n in fl.items())
        excess[sname] = math.sqrt(num / sum(fl.values())) / a.stream_floors[sname]
    if a.best_single:
        verdict = a.best_single
    else:
        verdict = NOGAP if not max(excess.values()) > 1.0 else UNEXPLAINED
    if case.expect == ():
        right = a.best_single is None
    elif case.expect == ("not explained",):
        right = verdict == UNEXPLAINED
    else:
        right = verdict in case.expect
    detectable = is_detectable(det, min(r.repeats for g in runs for r in g)) if det else None
    right_detectable = counted_right(right, detectable, a.best_single, case.expect)
    closed = {n: 100 * a.stats[n]["gap_closed"] for n in case.expect if n in a.stats}
    dw = d.slices["depth_window"]
    dw = dw[dw["role"] == "validation"].sort_values("rmse_m", ascending=False)
    worst_window = str(dw["slice"].iloc[0]) if len(dw) else ""
    visible = bool(max(excess.values()) > 1.0 or a.best_single)
    return dict(case=case.name, truth=case.truth, visible=visible, detectable=detectable, detect=det,
                right_detectable=bool(right_detectable),
                excess=excess, stream_gaps=dict(a.stream_gaps),
                expect=list(case.expect), form=case.form, differs=case.differs,
                verdict=verdict, right=bool(right), ranked=ranked[:4], first=ranked[0] if ranked else None,
                best_pair=a.best_pair, gap_mm=1e3 * a.heldout_gap_m, floor_mm=1e3 * a.noise_floor_m,
                closed_pct=max(closed.values()) if closed else None,
                first_closed_pct=100 * a.stats[ranked[0]]["gap_closed"] if ranked else None,
                stats={n: {k: a.stats[n].get(k) for k in ("lr_p", "delta_bic", "gap_closed", "joint_gap_closed",
                                                           "closed_stream", "stream_gaps", "reason")}
                       for n in ranked},
                values={n: {k: float(v) for k, v in a.get(n).values.items()} for n in ranked[:2]},
                worst_window=worst_window, summary=d.summary, messages=d.messages,
                n_calls=d.n_calls, seconds=time.perf_counter() - t0, data_seconds=t_data)


def confusion(results: list[dict[str, Any]]) -> str:
    """The confusion matrix (rows: withheld effect; columns: the diagnosis' answer) as Markdown."""
    cols: list[str] = []
    for r in results:
        if r["verdict"] not in cols:
            cols.append(r["verdict"])
    cols = sorted([c for c in cols if not c.startswith("nothing")]) + [c for c in (NOGAP, UNEXPLAINED) if c in cols]
    rows: dict[str, dict[str, int]] = {}
    for r in results:
        rows.setdefault(r["truth"], {}).setdefault(r["verdict"], 0)
        rows[r["truth"]][r["verdict"]] += 1
    out = ["| withheld \\ answer | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for t, row in rows.items():
        out.append(f"| {t} | " + " | ".join(str(row.get(c, "")) for c in cols) + " |")
    return "\n".join(out)


def scores(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The four targets of issue 11 on this harness."""
    eff = [r for r in results if r["truth"] != "none" and not r["truth"].startswith("ooc")]
    none = [r for r in results if r["truth"] == "none"]
    ooc = [r for r in results if r["truth"].startswith("ooc")]
    closed = [r["closed_pct"] if r["closed_pct"] is not None else 0.0 for r in eff if r["right"]]
    vis = [r for r in eff if r["visible"]]
    det = [r for r in eff if r.get("detectable")]
    und = [r for r in eff if r.get("detectable") is False]
    return dict(effect_right=f"{sum(r['right'] for r in eff)}/{len(eff)}",
                effect_right_where_visible=f"{sum(r['right'] for r in vis)}/{len(vis)}",
                effect_right_where_detectable=f"{sum(r['right'] for r in det)}/{len(det)}",
                not_detectable=[(r["case"], r["verdict"]) for r in und],
                right_counting_not_detectable_as_nothing=f"{sum(r.get('right_detectable', r['right']) for r in eff)}"
                                                         f"/{len(eff)}",
                invisible=[r["case"] for r in eff if not r["visible"]],
                none_right=f"{sum(r['right'] for r in none)}/{len(none)}",
                mean_closed_pct=float(np.mean(closed)) if closed else float("nan"),
                ooc=[(r["case"], r["verdict"], r["worst_window"]) for r in ooc])


def detect_table(results: list[dict[str, Any]]) -> str:
    """Per effect dataset and stream: effect-on minus effect-off truth over the repeat spread."""
    names = ("deflection", "depth_error_m", *FORCE_STREAMS)
    out = ["| dataset | " + " | ".join(names) + " | detectable in principle | answer |",
           "|---" * (len(names) + 3) + "|"]
    for r in results:
        if not r.get("detect"):
            continue
        cells = [f"{r['detect'].get(n, float('nan')):.2g}" for n in names]
        out.append(f"| {r['case']} | " + " | ".join(cells) + f" | {'yes' if r['detectable'] else 'no'} | "
                   f"{r['verdict']} |")
    return "\n".join(out)


def table(results: list[dict[str, Any]]) -> str:
    """Per dataset: answer, first-ranked candidate, gap and gap closed."""
    out = ["| dataset | form differs | visible | answer | right | first ranked | held-out deflection gap beyond "
           "noise [mm] | joint gap per stream [noise units] | closed by the right effect | worst held-out depth "
           "window | s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        cp = f"{r['closed_pct']:.0f} %" if r["closed_pct"] is not None else "-"
        out.append(f"| {r['case']} | {'yes' if r['differs'] else ''} | {'yes' if r['visible'] else 'no'} | {r['verdict']} | {'yes' if r['right'] else 'NO'}"
                   f" | {r['first']} | {r['gap_mm']:.3f} (floor {r['floor_mm']:.3f}) | "
                   f"{', '.join(f'{k[:5]} {v:.2g}' for k, v in r.get('stream_gaps', {}).items() if v > 0) or '-'} | "
                   f"{cp} | {r['worst_window']} | "
                   f"{r['seconds']:.0f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--quick", action="store_true",
                    help="a subset (none-a1, tissue_layer, torsion_lag, camera_scale, ooc-collet-slip) with the "
                         "nominal upstream")
    ap.add_argument("--upstream", choices=("identified", "nominal"), default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--deflection-only", action="store_true",
                    help="score candidates on the tip deflection only (the method before the joint streams)")
    ap.add_argument("--json", default=None, help="write every result here (after each dataset)")
    ap.add_argument("--workdir", default=None, help="folder for the upstream raw records (default: a temp dir)")
    ap.add_argument("--merge", default=None,
                    help="comma-separated --json files of earlier runs: print their tables (later files win per "
                         "case; detectability re-evaluated with this script's rule), run nothing")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    if args.merge:
        merged: dict[str, dict[str, Any]] = {}
        for f in args.merge.split(","):
            for r in json.loads(Path(f).read_text()):
                if r.get("detect"):
                    r["detectable"] = is_detectable(r["detect"], min(x.repeats for x in CALIBRATION + HELDOUT))
                r["right_detectable"] = counted_right(r["right"], r.get("detectable"), None if
                                                      r["verdict"].startswith("nothing") else r["verdict"],
                                                      tuple(r["expect"]))
                merged[r["case"]] = r
        order = [c.name for c in CASES]
        res = sorted(merged.values(), key=lambda r: order.index(r["case"]) if r["case"] in order else 99)
        print(confusion(res), "", table(res), "", detect_table(res), "", "targets: " + json.dumps(scores(res),
              default=float), sep="\n")
        return 0
    cases = list(CASES)
    if args.quick:
        cases = [c for c in CASES if c.name in ("none-a1", "tissue_layer", "torsion_lag", "camera_scale",
                                                 "ooc-collet-slip")]
    if args.cases:
        want = [n.strip() for n in args.cases.split(",") if n.strip()]
        unknown = set(want) - {c.name for c in CASES}
        if unknown:
            ap.error(f"unknown case(s) {sorted(unknown)}; known: {', '.join(c.name for c in CASES)}")
        cases = [c for c in CASES if c.name in want]
    mode = args.upstream or ("nominal" if args.quick else "identified")
    import tempfile

    tmp = tempfile.TemporaryDirectory(dir=args.workdir)
    results, ups, t0 = [], {}, time.perf_counter()
    try:
        for i, case in enumerate(cases):
            truth = phantom_truth(case.phantom)
            if case.phantom not in ups:
                tu = time.perf_counter()
                ups[case.phantom] = upstream_tissue(truth, 100 + case.phantom, mode, Path(tmp.name))
                print(f"upstream of phantom {case.phantom} ({mode}): {time.perf_counter() - tu:.0f} s", flush=True)
            r = run_case(case, ups[case.phantom], truth, workers=args.workers, streams=not args.deflection_only)
            results.append(r)
            print(f"[{i + 1}/{len(cases)}] {case.name}: {r['verdict']} ({'right' if r['right'] else 'WRONG'}; "
                  f"first {r['first']}, gap {r['gap_mm']:.3f} mm, closed {r['closed_pct']}) {r['seconds']:.0f} s, "
                  f"{r['n_calls']} simulator calls", flush=True)
            if args.json:
                Path(args.json).write_text(json.dumps(results, indent=1, default=float))
    finally:
        tmp.cleanup()
    print()
    print(f"withheld-effects harness: {len(results)} datasets, upstream {mode}, {time.perf_counter() - t0:.0f} s")
    print(confusion(results))
    print()
    print(table(results))
    print()
    print("detectability (RMS of effect-on minus effect-off truth / pooled repeat spread, per stream):")
    print(detect_table(results))
    print()
    print("targets:", json.dumps(scores(results), default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
