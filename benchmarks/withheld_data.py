"""Data of the withheld-effects harness (``benchmarks/withheld_effects.py``): cases, truth, insertions.

The protocol (``Run``, ``CALIBRATION``, ``HELDOUT``), the withheld-effect datasets
(``Case``, ``CASES``), the phantoms and their upstream sub-model values, the
insertions with every stream the recording has (``generate``) and the
detectability-in-principle check (``detectability``).  Stages that are costly and
do not depend on the diagnosis code are content-addressed in a cache folder
(``StageCache``): the upstream identification per phantom and each case's data.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import math
import os
import pickle
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from needle_id.data.rig.family import DEMO, phantom_family, small_protocol
from needle_id.data.rig.synth import experiment_rng, motion_plan, plan_profile, trial_tissue
from needle_id.data.rig.truth import InsertionRun, Truth, truth_from_dict
from needle_id.data.rig.protocol import ExperimentSpec
from needle_id.diagnose.evidence import FORCE_STREAMS, StreamSeries
from needle_id.identify.problem import DeflectionMeasurement, InsertionCondition
from needle_id.model import InsertionProfile, RotationSchedule, SimulationSettings, simulate
from needle_id.params import CarrierParams, tissue_preset

__all__ = ["Case", "CASES", "Run", "REPEATS", "CALIBRATION", "HELDOUT", "FREE", "FIT_MODES", "FIT_STEP_M",
           "DATA_CONSTANTS", "NOTHING", "NOGAP", "UNEXPLAINED", "phantom_truth", "upstream_tissue", "upstream_stages",
           "generate", "detectability", "is_detectable", "counted_right", "StageCache", "code_hash"]

FREE = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")
TRACKING_NOISE_M = 3e-5
FRAME_STEP_M = 6e-4
DEPTH_MM = 100.0
FIT_MODES = 8
FIT_STEP_M = 4e-4   # fixed step of the fitted model: final tip 0.6 um off the 0.2 mm step's (noise 30 um)
# robot depths of the base-force streams: the grid of generate() (written out there: its source keys the data cache)
FORCE_WINDOW_M = (3e-3, 1e-3 * DEPTH_MM - 3e-3)
DATA_CONSTANTS = (TRACKING_NOISE_M, FRAME_STEP_M, DEPTH_MM)      # part of the data stage's cache key
# repeats of every condition (the first 3 insertions of a condition are the same at any count: seeded by their
# index).  4, was 3: with 3 the replicate test's Welch-Satterthwaite dof were ~3-5 (of 12) in a smooth candidate's
# direction and a withheld effect at one standard error (torsion_lag) sat on alpha; 5 raised the decision test's
# pure-noise level to 1.8 % at 1 % (the held-out half, see withheld_effects' docstring and docs/diagnosis.md)
REPEATS = 4
NOTHING, NOGAP, UNEXPLAINED = "nothing significant", "nothing: no gap", "nothing: not explained"


@dataclass(frozen=True)
class Run(InsertionRun):
    """One insertion condition of the harness protocol (the rig's run, plus the fit's condition), ``REPEATS``
    repeats unless given."""

    repeats: int = REPEATS

    @property
    def condition(self) -> InsertionCondition:
        """The condition the fit sees (commanded velocity and rotations; :func:`generate` adds the stage's
        acceleration)."""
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
    # four more seeds of pure noise: the level of the decision rule on no-effect data (8 datasets)
    Case("none-a5", "none", (), "no effect", phantom=0, seed=5),
    Case("none-b6", "none", (), "no effect", phantom=1, seed=6),
    Case("none-a7", "none", (), "no effect", phantom=0, seed=7),
    Case("none-b8", "none", (), "no effect", phantom=1, seed=8),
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
    Case("tissue_gradient", "tissue_gradient", DEPTH_TISSUE, "K_s exp(6/m d) (below the standard error in every "
         "stream at this protocol: not detectable in principle)", False, 0, 15,
         options=dict(stiffness_gradient_1_m=6.0)),
    Case("tissue_gradient-10", "tissue_gradient", DEPTH_TISSUE, "K_s exp(10/m d): K_s 2.7x deeper at 100 mm "
         "(a graded phantom, fat over muscle)", False, 0, 25, options=dict(stiffness_gradient_1_m=10.0)),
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
    # a small one: 30 % more friction in full insertions than in the friction test (fresh tissue against the
    # friction test's worked path), a few times the friction stage's uncertainty (3-8 % at these velocities)
    Case("insertion_friction-1.3", "insertion_friction", ("insertion_friction",),
         "friction levels x1.3 during insertions only", False, 0, 26, friction_scale=1.3),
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


def upstream_tissue(truth: Truth, seed: int, mode: str, workdir: Path, cache: StageCache | None = None):
    """Sub-model values the fit uses: identified from the rig's raw records, or the gelatin preset
    (the tissue of :func:`upstream_stages`)."""
    return upstream_stages(truth, seed, mode, workdir, cache)[0]


def upstream_stages(truth: Truth, seed: int, mode: str, workdir: Path, cache: StageCache | None = None):
    """``(tissue, uncertainty)``: the sub-model values the fit uses and the upstream uncertainty the
    diagnosis needs (``{"friction": FrictionLevel}``; empty for ``mode="nominal"``, taken as exact).

    ``mode="identified"``: from the rig's raw records through the runners of ``needle-id fit`` (the
    friction level's uncertainty includes the trial-to-trial scatter the cutting trials show, as the
    fit report's friction interval does); ``"nominal"``: the gelatin preset.  ``cache``: the result
    is kept under the hash of the truth, the seed and the code of the rig, the identification
    runners, the simulator and the diagnosis' upstream module (several minutes per phantom).
    """
    if mode == "identified" and cache is not None and cache.folder is not None:
        parts = (repr(truth), seed, code_hash("data", "identify", "model", "params", "diagnose/upstream.py",
                                              funcs=(upstream_stages,)))
        return cache.get_or_make("upstream", parts, lambda: upstream_stages(truth, seed, mode, workdir))[0]
    if mode == "nominal":
        t = tissue_preset("gelatin")
        return dataclasses.replace(t, K_I0_Pa_sqrt_m=DEMO["K_I0_Pa_sqrt_m"]), {}
    from needle_id.data import open_dataset
    from needle_id.data.rig import synthesize_from_truth
    from needle_id.diagnose.upstream import CuttingLevel, FrictionLevel, model_axial_at_rest_N
    from needle_id.identify.runners import relaxation_long_time_modulus, run_cutting, run_friction, run_relaxation
    from needle_id.identify.trial_friction import friction_between_trials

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
    tissue = dataclasses.replace(base, K_I0_Pa_sqrt_m=float(bf["K_I0_Pa_sqrt_m"]),
                                 limiting_crack_speed_m_s=float(bf["limiting_crack_speed_m_s"]),
                                 crack_exponent_m=float(bf["crack_exponent_m"]),
                                 youngs_modulus_Pa=float(e_lt) if e_lt else base.youngs_modulus_Pa,
                                 friction=fr.lugre_params())
    lvl = FrictionLevel.from_stage(fr.to_dict(), friction_between_trials(cut.data, fr.lugre_params()))
    if lvl is not None:
        # the cutting law's error, which k absorbs in Fx: the refit's Fx window is generate()'s force grid
        cl = CuttingLevel.from_stage(dict(best_fit=bf, covariance_internal=cut.covariance_internal,
                                          vmax_m_s=cut.vmax_m_s), model_axial_at_rest_N(tissue, truth.needle_params()))
        lvl = lvl.with_cutting(cl, FORCE_WINDOW_M)
    return tissue, ({"friction": lvl} if lvl is not None else {})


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
    # the fit's conditions carry the stage's acceleration (the encoder's, 1000 mm/s^2 here), as `needle-id fit`
    # reads it from the robot log: with the ideal constant-velocity start instead, the rig's trapezoid was a
    # base-model error in every dataset that a flexible candidate described: on the no-effect twin of the 6 /m
    # gradient dataset pre_curvature was claimed at p = 1.3e-4 (0.08 with the acceleration)
    acc = 1e-3 * truth.encoder.acceleration_mm_s2
    for role, group in zip(("calibration", "validation"), runs):
        for run in group:
            cond = dataclasses.replace(run.condition, acceleration_m_s2=acc)
            reps = [_insertion(truth, case, run, k, noise) for k in range(1, run.repeats + 1)]
            m = DeflectionMeasurement.from_repeats(cond, [(r["d"], r["w"]) for r in reps], 1e-3, 3e-3)
            meas.append(m)
            roles[cond.name] = role
            streams.append(StreamSeries.from_repeats("depth_error_m", cond,
                                                     [(r["d"], r["depth_error_m"]) for r in reps], m.depth_m))
            for col in FORCE_STREAMS:
                streams.append(StreamSeries.from_repeats(col, cond, [(r["robot_m"], r[col]) for r in reps],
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


# ---- content-addressed stage cache -------------------------------------------------------------

def code_hash(*packages: str, funcs: tuple[Callable, ...] = ()) -> str:
    """SHA-256 (16 hex) of the source of needle-id subpackages (``"model"``, ``"data/rig"``, a file) and of
    the harness functions ``funcs``.

    A cache entry keyed with it is invalid as soon as the code that made it changes.
    """
    root = Path(__file__).resolve().parents[1] / "needle_id"
    h = hashlib.sha256()
    for f in funcs:
        h.update(inspect.getsource(f).encode())
    for p in packages:
        for f in sorted((root / p).rglob("*.py")) if (root / p).is_dir() else [root / p]:
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class StageCache:
    """A folder of pickled stage results, each under the hash of everything it depends on.

    ``folder=None``: no caching (every stage is computed).  Entries are written atomically
    (temporary file, then rename), so two harness processes may share the folder.
    """

    folder: Path | None

    def key(self, stage: str, *parts: Any) -> str:
        """The entry name of ``stage`` for inputs ``parts`` (their ``repr``, which is deterministic here)."""
        return f"{stage}-" + hashlib.sha256(repr(parts).encode()).hexdigest()[:20]

    def get_or_make(self, stage: str, parts: tuple, make: Callable[[], Any]) -> tuple[Any, bool]:
        """``(value, hit)``: the cached value of ``stage`` for ``parts``, or ``make()`` stored."""
        if self.folder is None:
            return make(), False
        path = Path(self.folder) / (self.key(stage, *parts) + ".pkl")
        if path.exists():
            try:
                return pickle.loads(path.read_bytes()), True
            except Exception:  # a truncated or stale entry is recomputed
                pass
        value = make()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}-{id(value)}")
        tmp.write_bytes(pickle.dumps(value))
        tmp.replace(path)
        return value, False
