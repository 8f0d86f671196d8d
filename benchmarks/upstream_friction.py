"""The friction stage against the truth on the withheld-effects harness' phantoms (issue 11).

    nice -n 10 python benchmarks/upstream_friction.py [--phantoms 0,1] [--seeds 100,101,1,2,3] [--json out.json]

Per phantom and seed: the rig's friction and cutting records (no relaxation, no insertions;
E from the truth, it only scales K_I0), the friction stage (``run_friction``) and the
cutting trials' friction (``friction_between_trials``), as ``needle-id fit`` runs them.
Printed per friction level (Coulomb, static, viscous): the estimate over the truth, over
the friction trial's own level (the rig scatters each trial's friction by a common factor),
and ``z`` against the fit report's honest sd (``friction_interval_sd``: noise error,
trial-to-trial scatter, disagreement with the cutting trials' line) and against the noise
error alone; the steady friction ``q(V)`` over the truth at 5-50 mm/s, and the sd of the friction
scale ``k`` a refit would fit at those velocities as the diagnosis' upstream test uses it
(``FrictionLevel.rel_sd``: the friction part and the cutting part); the axial cutting force
``F_ax`` of the cutting stage over the truth, the ``dk`` that error moves a refit's ``k`` by over the
harness' Fx window (first order) and its ``z`` against the cutting part's sd.  About a minute per pair.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from needle_id.data import open_dataset  # noqa: E402
from needle_id.data.rig import synthesize_from_truth  # noqa: E402
from needle_id.data.rig.synth import trial_tissue  # noqa: E402
from needle_id.data.rig.truth import truth_from_dict, truth_to_dict  # noqa: E402
from needle_id.diagnose.upstream import CuttingLevel, FrictionLevel, model_axial_at_rest_N  # noqa: E402
from needle_id.identify.runners import run_cutting, run_friction  # noqa: E402
from needle_id.identify.trial_friction import friction_between_trials, friction_interval_sd  # noqa: E402
from needle_id.model.forces import cutting_force_N, lugre_steady_N_m  # noqa: E402
from withheld_data import FORCE_WINDOW_M, phantom_truth  # noqa: E402

LEVELS = ("coulomb_N_m", "static_N_m", "viscous_Ns_m2")
VELOCITIES_M_S = (0.005, 0.01, 0.02, 0.03, 0.05)


def measure(phantom: int, seed: int) -> dict:
    """The friction stage of ``phantom``'s records at ``seed`` against its truth."""
    truth = phantom_truth(phantom)
    d = truth_to_dict(truth)
    d["protocol"]["relaxation"]["depths_mm"] = []
    tp = truth.tissue_params()
    with tempfile.TemporaryDirectory() as td, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(synthesize_from_truth(truth_from_dict(d), Path(td) / "data", seed=seed))
        fr = run_friction(ds)
        cut = run_cutting(ds, friction=fr.lugre_params(), youngs_modulus_Pa=tp.youngs_modulus_Pa)
        between = friction_between_trials(cut.data, fr.lugre_params())
    trial = trial_tissue(truth, seed, "friction-1", friction_only=True).friction.coulomb_N_m / tp.friction.coulomb_N_m
    est = {p.name: p for p in fr.parameters}
    out = dict(phantom=phantom, seed=seed, trial_scale=trial, between=between)
    for k in LEVELS:
        p, t = est[k], getattr(tp.friction, k)
        c = est["coulomb_N_m"]
        sd = friction_interval_sd(p.value, p.stderr, between, k, coulomb=(c.value, c.stderr))
        out[k] = dict(truth=t, value=p.value, stderr=p.stderr, sd=sd, ratio=p.value / t,
                      ratio_to_trial=p.value / (t * trial), z=(p.value - t) / sd if sd else None,
                      z_noise_only=(p.value - t) / p.stderr if p.stderr else None)
    v = np.array(VELOCITIES_M_S)
    out["q_ratio"] = (lugre_steady_N_m(v, fr.lugre_params()) / lugre_steady_N_m(v, tp.friction)).tolist()
    lvl = FrictionLevel.from_stage(fr.to_dict(), between)
    # the cutting stage's law as the harness' refit uses it (its tissue: the identified K_I0, V_l, m)
    bf = cut.best_fit
    tissue = dataclasses.replace(tp, K_I0_Pa_sqrt_m=float(bf["K_I0_Pa_sqrt_m"]),
                                 limiting_crack_speed_m_s=float(bf["limiting_crack_speed_m_s"]),
                                 crack_exponent_m=float(bf["crack_exponent_m"]))
    needle = truth.needle_params()
    cl = CuttingLevel.from_stage(dict(best_fit=bf, covariance_internal=cut.covariance_internal,
                                      vmax_m_s=cut.vmax_m_s), model_axial_at_rest_N(tissue, needle))
    f_true = cutting_force_N(v, tp, needle) * math.sin(needle.bevel_angle_rad)
    out["fax_ratio"] = (cl.axial_N(v) / f_true).tolist() if cl is not None else None
    if lvl is not None:
        lvl = lvl.with_cutting(cl, FORCE_WINDOW_M)
        out["q_rel_sd"] = lvl.rel_sd(v)
        out["friction_sd"] = lvl.friction_sd(v)
        out["cutting_sd"] = lvl.cutting_sd(v)
        if cl is not None:
            # the k a refit over the harness' window would fit from this cutting error alone (first order)
            q = lvl.q_N_m(v)
            out["dk_cutting"] = float(lvl.window_lever_1_m() * (q @ (f_true - cl.axial_N(v))) / (q @ q))
            out["cutting_z"] = out["dk_cutting"] / out["cutting_sd"] if out["cutting_sd"] else None
    else:
        out["q_rel_sd"] = None
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phantoms", default="0,1")
    ap.add_argument("--seeds", default="100,101,1,2,3", help="100 + phantom is the harness' upstream seed")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    rows = []
    print("| phantom | seed | trial / mean | level | estimate / truth | / trial | z (honest sd) | z (noise only) |")
    print("|---|---|---|---|---|---|---|---|")
    for k in (int(x) for x in args.phantoms.split(",")):
        for s in (int(x) for x in args.seeds.split(",")):
            r = measure(k, s)
            rows.append(r)
            for lv in LEVELS:
                e = r[lv]
                z = f"{e['z']:.2f}" if e["z"] is not None else "-"
                zn = f"{e['z_noise_only']:.1f}" if e["z_noise_only"] is not None else "-"
                print(f"| {k} | {s} | {r['trial_scale']:.3f} | {lv} | {e['ratio']:.3f} | {e['ratio_to_trial']:.3f} "
                      f"| {z} | {zn} |")
            qs = f"{r['q_rel_sd']:.3f}" if r["q_rel_sd"] is not None else "-"
            print(f"| {k} | {s} | | q(5-50 mm/s) | {min(r['q_ratio']):.3f}-{max(r['q_ratio']):.3f} | | sd(k) {qs} | |",
                  flush=True)
            if r.get("fax_ratio") is not None:
                fs = f"{r['friction_sd']:.3f}" if r.get("friction_sd") is not None else "-"
                cs = f"{r['cutting_sd']:.4f}" if r.get("cutting_sd") is not None else "-"
                dk = f"{r['dk_cutting']:+.4f} (z {r['cutting_z']:.2f})" if r.get("cutting_z") is not None else "-"
                print(f"| {k} | {s} | | F_ax(5-50 mm/s) | {min(r['fax_ratio']):.4f}-{max(r['fax_ratio']):.4f} | "
                      f"dk {dk} | sd(k) friction {fs}, cutting {cs} | |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
