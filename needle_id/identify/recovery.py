"""Recovery of one virtual-rig phantom: synthesize, identify, compare with the truth.

Used by ``benchmarks/recovery.py`` and ``tests/test_recovery.py``.

What is in the loop: the rig's friction, cutting and relaxation records (F/T and
encoder CSVs with noise, bias, drift and per-trial scatter, 8 modes and 0.05 mm
steps) go through the same runners as ``needle-id fit`` (friction, relaxation,
cutting), then :func:`~needle_id.identify.final_stage.run_final_fit` with the
paper-protocol settings (8 modes, 0.2 mm step). What is **skipped**, to keep one
phantom well under a minute: the camera and tip tracking. The insertion tip
curves are the rig's simulated tip (per-trial K_s, C_s, K_I0 and friction
scatter, the rig's trapezoidal motion, 8 modes, 0.05 mm step) sampled every
0.6 mm of tip travel (the rig's frame rule) with 0.03 mm white tracking noise
(about 0.2 px, the tracking benchmark's sub-pixel accuracy). Tracking errors
beyond white noise are therefore not in this benchmark. The stage acceleration
of each condition is fitted to the insertions' encoder logs (the rig's robot
log, with its quantisation and servo jitter), as ``needle-id fit`` does.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..data import open_dataset
from ..errors import ParameterError
from ..data.rig import synthesize_from_truth
from ..data.rig.truth import truth_from_dict
from ..data.rig.protocol import experiment_specs
from ..data.rig.sensors import encoder_columns, ft_columns
from ..data.rig.synth import _loads, experiment_rng, simulate_experiment, trial_tissue
from ..model import MAX_MODES, SimulationSettings
from ..model.forces import cutting_force_N
from .checks import pooled_spread_mm
from .final_fit import fit_tissue
from .final_stage import run_final_fit
from .heldout_forces import heldout_force_rows
from .insertion_force import InsertionForceRecord, attach_insertion_forces
from .problem import (DeflectionMeasurement, DeflectionProblem, InsertionCondition, TissueModel,
                      stage_acceleration_m_s2)
from .trial_friction import friction_between_trials, friction_interval_sd
from .tissue_design import TARGET_REL_HALF_WIDTH
from .runners import (relaxation_long_time_modulus, relaxation_modulus_rel_sd, run_cutting, run_friction,
                      run_relaxation)

__all__ = ["recover_phantom", "dense_insertions", "TRACKING_NOISE_M"]

#: White noise added to the rig's tip deflection (stands in for tip tracking).
TRACKING_NOISE_M = 3e-5


def _condition(s: dict[str, Any]) -> InsertionCondition:
    rot = tuple(1e-3 * float(d) for d in s.get("rotations_mm", ()))
    v = float(s["velocity_mm_s"])
    name = f"v{v:02g}" + ("-rot" + "-".join(f"{1e3 * d:g}" for d in rot) if rot else "") \
        + ("-tpl" if s.get("template") else "")
    return InsertionCondition(name, 1e-3 * v, 1e-3 * float(s["depth_mm"]), rot, bool(s.get("template")))


def _insertion_measurements(truth, seed: int, min_depth_m: float = 3e-3
                            ) -> tuple[list[DeflectionMeasurement], dict[str, list[InsertionForceRecord]]]:
    """Tip curves per condition and each insertion's robot/F-T record (position and base Fx on
    the robot clock, as :func:`~needle_id.identify.runners._robot_ft` reads a dataset); the stage
    acceleration is fitted to each insertion's robot log."""
    groups: dict[str, tuple[InsertionCondition, list, list]] = {}
    records: dict[str, list[InsertionForceRecord]] = {}
    step = truth.camera.min_tip_step_mm * 1e-3
    for spec in experiment_specs(truth):
        if spec.kind != "insertion":
            continue
        tissue = trial_tissue(truth, seed, spec.id)
        plan, prof, res, rot_t = simulate_experiment(truth, spec, tissue)
        log = encoder_columns(experiment_rng(seed, "encoder/" + spec.id), plan, rot_t, truth.encoder)
        loads = _loads(plan, prof, res, truth.phantom.carrier_mass_kg, truth.needle_params().mass_per_length_kg_m)
        ft = ft_columns(experiment_rng(seed, "ft/" + spec.id), plan.time_s, loads, truth.ft)
        c = _condition(spec.settings)
        d = np.arange(0.0, c.depth_m + 1e-12, step)
        w = res.tip_deflection_at_depth(d)
        w = w + experiment_rng(seed, "tracking/" + spec.id).normal(0.0, TRACKING_NOISE_M, d.size)
        g = groups.setdefault(c.name, (c, [], []))
        g[1].append((d, w))
        g[2].append(stage_acceleration_m_s2(log["time_s"], 1e-3 * log["position_mm"]))
        records.setdefault(c.name, []).append(InsertionForceRecord(
            log["time_s"], 1e-3 * log["position_mm"], np.interp(log["time_s"], ft["time_s"], ft["Fx_N"]),
            label=spec.id))
    meas = [DeflectionMeasurement.from_repeats(
        dataclasses.replace(c, acceleration_m_s2=float(f"{float(np.median(acc)):.3g}")), reps,
        min_depth_m=min_depth_m) for c, reps, acc in groups.values()]
    return meas, records


def dense_insertions(protocol: dict[str, Any], velocities_mm_s: Sequence[float], repeats: int
                     ) -> list[dict[str, Any]]:
    """The ``insertions`` of ``protocol`` with its calibration runs (no rotation, no template)
    replaced by ``repeats`` repeats at each of ``velocities_mm_s``; held-out runs at other
    velocities are kept (for :func:`recover_phantom`'s ``insertions`` option)."""
    if repeats < 2 or not velocities_mm_s:
        raise ParameterError(f"dense_insertions: need >= 2 repeats and a velocity, got {repeats}, {velocities_mm_s}")
    cal = [float(v) for v in velocities_mm_s]
    keep = [dict(r) for r in protocol["insertions"]
            if r.get("rotations_mm") or r.get("template")
            or not any(abs(float(r["velocity_mm_s"]) - v) < 1e-9 for v in cal)]
    return [dict(velocity_mm_s=v, repeats=int(repeats)) for v in cal] + keep


def recover_phantom(truth_dict: dict[str, Any], *, seed: int = 1, workdir: str | Path | None = None,
                    calibration_velocities_mm_s: tuple[float, ...] = (10.0, 20.0, 50.0),
                    n_modes: int = MAX_MODES, step_m: float = 2e-4, reference: bool = False,
                    insertion_forces: bool = True, insertions: Sequence[dict[str, Any]] | None = None,
                    design_target: float = TARGET_REL_HALF_WIDTH,
                    design_protocols: Sequence[dict[str, Any]] = (), advise: bool = True) -> dict[str, Any]:
    """Synthesize one phantom (no camera), identify it, and compare with its truth.

    ``insertions`` replaces the ``[[protocol.insertions]]`` of the truth (e.g.
    :func:`dense_insertions`: more repeats or velocities; the calibration set is then
    ``calibration_velocities_mm_s``); ``design_target`` is the half-width the final fit's
    design advice aims at, ``design_protocols`` protocols it predicts
    (:func:`~needle_id.identify.tissue_design.tissue_design`); ``advise=False`` skips the
    design advice (``design_advice``, ``tissue_design`` and its advice are then empty).

    ``insertion_forces=True`` (default): each calibration condition is simulated with the
    cutting force its own insertions measured (base Fx, :mod:`~needle_id.identify.insertion_force`);
    ``False``: the cutting stage's law for all (the previous behaviour).

    ``reference=True`` also fits K_s, C_s to the same calibration curves with every
    upstream parameter (K_I0, V_l, m, E, friction) at the truth and the rig's own
    number of modes: the ideal pipeline on these trials. Its error is the sampling
    error of the trials (each has its own K_s, C_s, K_I0, friction); the pipeline's
    distance from it is the error the identification chain adds.

    Returns
    -------
    dict
        ``truth``, ``estimate``, ``ci95``, ``identifiable`` per parameter (K_s, C_s,
        K_I0, V_l, m, E, Coulomb, viscous), per-condition ``rmse_mm`` / ``spread_mm``
        / ``role``, ``seconds``, the final fit's notes, and ``reference`` (K_s, C_s
        of the reference fit) when asked for.
    """
    t0 = time.perf_counter()
    d = dict(truth_dict)
    proto = dict(d["protocol"])
    if insertions is not None:
        proto["insertions"] = [dict(r) for r in insertions]
        d["protocol"] = proto
    ins_proto = dict(proto, calibration=False)
    truth = truth_from_dict(d)
    no_ins = truth_from_dict(dict(d, protocol=dict(ins_proto, insertions=[])))
    tmp = tempfile.TemporaryDirectory(dir=workdir)
    try:
        root = Path(tmp.name)
        ds = open_dataset(synthesize_from_truth(no_ins, root / "data", seed=seed))
        t_synth = time.perf_counter() - t0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fr = run_friction(ds, root / "friction")
            rel = run_relaxation(ds, root / "relaxation")
            e_lt = relaxation_long_time_modulus(ds, rel)
            e_sd = relaxation_modulus_rel_sd(ds, rel)
            cut = run_cutting(ds, root / "cutting", friction=fr.lugre_params(), youngs_modulus_Pa=e_lt,
                              youngs_modulus_rel_sd=e_sd)
            fr_scatter = friction_between_trials(cut.data, fr.lugre_params())
        meas, records = _insertion_measurements(truth, seed)
        t_data = time.perf_counter() - t0
        bf = cut.best_fit
        tp = truth.tissue_params()
        e_used = float(e_lt) if e_lt else tp.youngs_modulus_Pa
        base = dataclasses.replace(tp, K_I0_Pa_sqrt_m=float(bf["K_I0_Pa_sqrt_m"]),
                                   limiting_crack_speed_m_s=float(bf["limiting_crack_speed_m_s"]),
                                   crack_exponent_m=float(bf["crack_exponent_m"]), youngs_modulus_Pa=e_used,
                                   friction=fr.lugre_params(), stiffness_Ks_N_m2=1e5, damping_Cs_Ns_m2=1e4)
        model = TissueModel(truth.needle_params(), base, template=truth.template_params(),
                            settings=SimulationSettings(n_modes=n_modes, step_m=step_m))
        cal = tuple(m for m in meas if not m.condition.rotation_depths_m and not m.condition.template
                    and any(abs(1e3 * m.condition.velocity_m_s - v) < 1e-6 for v in calibration_velocities_mm_s))
        upstream = {"cutting": dict(best_fit=dict(bf), covariance_internal=cut.covariance_internal,
                                    vmax_m_s=cut.vmax_m_s, velocities_m_s=cut.data.velocity_m_s.tolist(),
                                    mean_N=cut.data.mean_N.tolist(), std_N=cut.data.std_N.tolist(),
                                    n_trials=cut.data.n_trials.tolist())}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            fit, extra = run_final_fit(DeflectionProblem(model, cal), upstream, {}, {}, all_measurements=meas,
                                       insertion_forces=records if insertion_forces else None,
                                       design_target=design_target, design_protocols=design_protocols,
                                       advise=advise)
        vals = [fit.values[n] for n in model.free]
        rows = []
        spread = pooled_spread_mm(meas)
        forced = extra["calibration_cutting_force_N"]
        for m in meas:
            # calibration conditions as the fit simulated them (their measured force); held-out ones
            # predicted with the cutting law
            c = dataclasses.replace(m.condition, cutting_force_N=forced[m.condition.name]) \
                if m in cal and m.condition.name in forced else m.condition
            sim = model.simulate(vals, c, m.depth_m)
            rows.append(dict(condition=m.condition.name, role="calibration" if m in cal else "validation",
                             rmse_mm=float(1e3 * np.sqrt(np.mean((sim - m.deflection_m) ** 2))),
                             spread_mm=spread[m.condition.name]))
        # held-out conditions also with each one's own measured cutting force (tests the tissue model,
        # not the cutting law's scatter); rmse_mm above stays the law's prediction
        held = {r["condition"]: r for r in heldout_force_rows(model, vals, [m for m in meas if m not in cal],
                                                                   records, spread)}
        for r in rows:
            h = held.get(r["condition"])
            if h is not None:
                r.update(rmse_measured_force_mm=h["rmse_measured_force_mm"], force_reason=h["reason"],
                         cutting_force_measured_N=h["cutting_force_measured_N"],
                         cutting_force_law_N=h["cutting_force_law_N"])
        ref = None
        if reference:
            rmod = TissueModel(truth.needle_params(), dataclasses.replace(tp, stiffness_Ks_N_m2=1e5,
                                                                          damping_Cs_Ns_m2=1e4),
                               template=truth.template_params(),
                               settings=SimulationSettings(n_modes=truth.simulation.n_modes, step_m=step_m))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                rprob = DeflectionProblem(rmod, cal)
                rf = fit_tissue(rprob, n_starts=1)
                ref = {"K_s": rf.values["stiffness_Ks_N_m2"], "C_s": rf.values["damping_Cs_Ns_m2"]}
                if insertion_forces:
                    tv = [tp.stiffness_Ks_N_m2, tp.damping_Cs_Ns_m2]
                    fprob, _ = attach_insertion_forces(rprob, records, tv)
                    rf2 = fit_tissue(fprob, n_starts=1)
                    ref.update(K_s_forces=rf2.values["stiffness_Ks_N_m2"], C_s_forces=rf2.values["damping_Cs_Ns_m2"],
                               forces_true={m.condition.name: float(np.mean([
                                   cutting_force_N(m.condition.velocity_m_s, trial_tissue(truth, seed, r.label),
                                                   truth.needle_params()) for r in records[m.condition.name]]))
                                   for m in cal},
                               forces_measured={m.condition.name: m.condition.cutting_force_N
                                                for m in fprob.measurements})
    finally:
        tmp.cleanup()
    est = {p.name: p for p in cut.parameters}
    fp = {p.name: p for p in fr.parameters}

    def rec(name: str, true: float, value: float | None, ci, ident: bool) -> dict[str, Any]:
        return dict(parameter=name, truth=float(true), value=None if value is None else float(value),
                    ci95=None if ci is None or ci[0] is None else (float(ci[0]), float(ci[1])),
                    identifiable=bool(ident))
    out = [rec("K_s", tp.stiffness_Ks_N_m2, fit.values["stiffness_Ks_N_m2"], fit.intervals["stiffness_Ks_N_m2"],
               fit.identifiable["stiffness_Ks_N_m2"]),
           rec("C_s", tp.damping_Cs_Ns_m2, fit.values["damping_Cs_Ns_m2"], fit.intervals["damping_Cs_Ns_m2"],
               fit.identifiable["damping_Cs_Ns_m2"])]
    for key, short in (("K_I0_Pa_sqrt_m", "K_I0"), ("limiting_crack_speed_m_s", "V_l"), ("crack_exponent_m", "m")):
        p = est[key]
        out.append(rec(short, getattr(tp, key), p.value, p.ci95 if p.ci95 and None not in p.ci95 else
                       ((p.value - 2 * p.stderr, p.value + 2 * p.stderr) if p.value is not None and p.stderr else None),
                       p.identifiable))
    e_ci = (e_used * math.exp(-1.96 * e_sd), e_used * math.exp(1.96 * e_sd)) if e_lt and e_sd else None
    out.append(rec("E", tp.youngs_modulus_Pa, e_used, e_ci, True))
    # friction: the fit's noise standard error plus the trial-to-trial scatter seen in the
    # cutting trials (one friction trial cannot show how far its own level is from the mean)
    for key, short in (("coulomb_N_m", "Coulomb"), ("viscous_Ns_m2", "viscous")):
        p = fp[key]
        sd = friction_interval_sd(p.value, p.stderr, fr_scatter, key)
        ci = (p.value - 1.96 * sd, p.value + 1.96 * sd) if sd else None
        out.append(rec(short, getattr(tp.friction, key), p.value, ci, p.identifiable))
    return dict(name=d.get("name", "?"), parameters=out, conditions=rows, notes=dict(fit.notes),
                friction_between_trials=fr_scatter, E_rel_sd=e_sd, reference=ref,
                acceleration_m_s2={m.condition.name: m.condition.acceleration_m_s2 for m in meas},
                warnings=extra["final_fit_warnings"], design_advice=extra["design_advice"],
                tissue_design=extra["tissue_design"], tissue_design_advice=extra["tissue_design_advice"],
                calibration=[dict(condition=m.condition.name, velocity_mm_s=1e3 * m.condition.velocity_m_s,
                                  repeats=int(m.n_repeats)) for m in cal],
                uncertainty=fit.uncertainty, seconds=time.perf_counter() - t0, synth_seconds=t_synth,
                data_seconds=t_data, fit_seconds=fit.fit_time_s, n_calls=fit.n_calls,
                insertion_cutting_forces=extra["insertion_cutting_forces"], calibration_cutting_force_N=forced)
