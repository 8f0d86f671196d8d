"""Withheld-effects harness of the sim-to-real diagnosis (issue 11, section 4).

    nice -n 10 python benchmarks/withheld_effects.py [--cases a,b,...] [--quick] [--workers 2] [--json out.json]
                                                     [--cache DIR | --no-cache] [--repeats N] [--resolve-ties]

(``NEEDLE_ID_WITHHELD_DUMP=DIR``: each case's attribution, measurements and streams are also pickled
to ``DIR/<case>.pkl``, to rescore the candidate fits offline.)

Virtual-rig insertion data are generated with one withheld effect each (every
implemented catalogue effect that data can carry, at a realistic magnitude),
with none (several phantoms and seeds), and with one effect the catalogue does
not contain; the fit and the diagnosis then run **blind**: they get the tracked
tip curves, the conditions and the sub-model (friction, cutting, relaxation)
values identified from the rig's raw records, never the truth.  Printed: the
confusion matrix (true effect x first-ranked accepted effect, or "nothing
significant" split into "no gap" (every stream's pooled held-out base RMSE
inside its pooled repeat spread; the table prints the worst ratio: the gap
columns beside it are condition by condition and can be > 0 when it is < 1) /
"not explained"; a tie of candidates the
data cannot tell apart as ``a ~ b``, right only when every tied effect is an
accepted answer) and per dataset the held-out gap closed; for every tie, the
suggested separating experiment (``needle_id.diagnose.design``; not scored).
``--resolve-ties`` renders that condition from the truth (new insertions, the
suggested repeats), adds it to the calibration insertions (``--resolve-role
validation``: to the held-out ones, what the design's count predicts), reruns
the diagnosis and prints whether the tie resolves to the right effect.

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
* fit: K_s and C_s on the calibration conditions (with the stage's acceleration,
  as ``needle-id fit`` reads it from the robot log) with 8 modes and a 0.4 mm
  fixed step (final tip within 0.6 um of the 0.2 mm step, tracking noise 30 um);
  diagnosis: every implemented candidate, ``needle_id.diagnose.run_diagnosis``.

Run: the cases are tasks on a Dask ``LocalCluster`` (``--workers`` processes, one
case per worker at a time, the candidates of a case one after the other; the
upstream identification of a phantom is one task its cases wait for).  Stages
that do not depend on the diagnosis code are cached (``--cache``, default
``~/.cache/needle-id/withheld-effects``), keyed by their inputs and the source of
the code that makes them: the upstream values per phantom, each case's data with
its detectability, the blind K_s/C_s fit.

Protocol (100 mm, 1 mm grid, 4 repeats each, ``REPEATS``; ``--repeats N`` for
another count): calibration v10, v20, v50, v05-rot40, v20-rot50, v10-tpl; held
out v30, v10-rot60, v05-rot40-70, v20-tpl.  (With 2 repeats the per-condition
repeat spread, hence the noise floor, was too noisy an estimate: a held-out
condition whose two repeats happened to agree looked like a gap.  With 3 the
replicate test's Welch-Satterthwaite dof in a smooth candidate's direction were
3-5 of 12 -- one condition carries most of its variance -- and the withheld
torsion lag, one standard error in the deflection, sat on alpha: combined p
0.0104, calibration 0.016 at T^2 = 32.5 on 5.2 dof, 7e-4 on the over-counted 12.
At 4 its calibration p is 0.0019, at 5 7e-5.  5 was first not taken: on the
pure-noise model of tests/test_diagnose_replicate.py the decision test's level
at 1 % was 0.96 / 1.23 / 1.81 % at 3 / 4 / 5 repeats, 8000 trials, with the
held-out half treating the reference's prediction as exact.  With that error in
its variance (seventh session) it is 0.19 / 0.27 % at 4 / 5
(benchmarks/decision_level.py), and one full run at 5 (eighth session, README)
gave 12/15 as at 4, with other misses at the detection limit (torsion_lag right,
tissue_layer "not explained", sls_springs "no gap"), so 4 is kept.  Cost: the
refits fit the means, so only the data stage grows, ~linearly in the repeats.
More power also sees real model errors of the fit's upstream values: at 4,
phantom 1's identified friction (7-15 % low) is claimed as insertion_friction
on none-b2, none-b4 and none-b6, docs/diagnosis.md.)
The first 3 insertions of a condition are the same at any count (seeded by
their index).  Rotation and template insertions calibrate too: the refit is on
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
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from needle_id.diagnose import implemented_effects, run_diagnosis  # noqa: E402
from needle_id.diagnose.evidence import FORCE_STREAMS, pooled_floor  # noqa: E402
from needle_id.diagnose.model_adapter import ModelSpec, refit  # noqa: E402
from needle_id.data.rig.truth import Truth  # noqa: E402
from needle_id.model import SimulationSettings  # noqa: E402
from withheld_data import (CALIBRATION, CASES, DATA_CONSTANTS, DEPTH_MM, FIT_MODES, FIT_STEP_M, FREE, HELDOUT, REPEATS,  # noqa: E402
                           NOGAP, NOTHING, UNEXPLAINED, Case, Run, StageCache, _insertion, _null_case, _profile,
                           code_hash, counted_right, detectability, generate, is_detectable, phantom_truth,
                           upstream_stages, upstream_tissue)

__all__ = ["Case", "CASES", "Run", "REPEATS", "CALIBRATION", "HELDOUT", "protocol", "generate", "run_case", "confusion", "main",
           "phantom_truth", "upstream_tissue", "detectability", "NOTHING"]

def case_data(case: Case, truth: Truth, runs, detect: bool = True):
    """The case's measured conditions, roles, streams and per-stream detectability (not cached)."""
    meas, roles, series = generate(case, truth, runs, with_streams=True)
    floors = {"deflection": float(np.sqrt(np.mean(np.concatenate([m.std_m for m in meas]) ** 2)))}
    floors.update({n: pooled_floor([x for x in series if x.stream == n]) for n in ("depth_error_m", *FORCE_STREAMS)})
    det = detectability(case, truth, runs, floors) if detect else {}
    return meas, roles, series, det


def base_fit(spec: ModelSpec, cal) -> dict[str, float]:
    """K_s and C_s fitted blind on the calibration insertions (the ``needle-id fit`` step of the harness)."""
    start = {"stiffness_Ks_N_m2": 1e5, "damping_Cs_Ns_m2": 1e4}
    jf, _ = refit(spec, (), cal, start, {"stiffness_Ks_N_m2": (1e3, 1e7), "damping_Cs_Ns_m2": (10.0, 1e6)},
                  max_nfev=80)
    return {f: jf.values[f] for f in FREE}


def run_case(case: Case, base_tissue, truth: Truth | None = None, *, workers: Any = 2, effects=None,
             runs: tuple[tuple[Run, ...], tuple[Run, ...]] = (CALIBRATION, HELDOUT), n_second: int = 1,
             streams: bool = True, detect: bool = True, cache: StageCache | None = None,
             upstream: dict[str, Any] | None = None, extra: tuple = (),
             extra_role: str = "calibration") -> dict[str, Any]:
    """Generate the case, fit K_s and C_s blind, run the diagnosis; the verdict against ``case.expect``.

    ``streams``: score the candidates jointly on the depth stream and the base forces as
    well as the deflection (default); ``detect``: also simulate the same insertions
    without the effect and report, per stream, whether the effect is detectable in
    principle (:func:`detectability`).  ``cache``: the data (with detectability) and the
    blind K_s/C_s fit are kept under the hash of their inputs and of the code that makes
    them (rig, simulator, identification); the diagnosis always runs.  ``upstream``: the upstream
    stages' uncertainty (:func:`upstream_stages`) for the candidates that rescale them.  ``extra``:
    (DeflectionMeasurement, [StreamSeries]) of further conditions added to the calibration insertions
    (``--resolve-ties``, :func:`extra_condition`); the blind K_s/C_s of the recorded data only start the refits.
    """
    t0 = time.perf_counter()
    cache = cache or StageCache(None)
    truth = truth or phantom_truth(case.phantom)
    data_code = code_hash("data", "model", "params", "diagnose/evidence.py",
                          funcs=(case_data, generate, _insertion, _profile, detectability, _null_case, Run))
    (meas, roles, series, det), hit_data = cache.get_or_make(
        "data", (repr(case), repr(truth), repr(runs), detect, DATA_CONSTANTS, data_code),
        lambda: case_data(case, truth, runs, detect))
    if extra:
        meas, roles, series = list(meas), dict(roles), list(series)
        for m_, ss_ in extra:
            meas.append(m_)
            roles[m_.condition.name] = extra_role
            series.extend(ss_)
    t_data = time.perf_counter() - t0
    spec = ModelSpec(truth.needle_params(), base_tissue, FREE,
                     SimulationSettings(n_modes=FIT_MODES, step_m=FIT_STEP_M, stepping="fixed"),
                     truth.template_params())
    cal = [m for m in meas if roles[m.condition.name] == "calibration" and all(m is not e[0] for e in extra)]
    fit_code = code_hash("model", "params", "identify", "diagnose/model_adapter.py", funcs=(base_fit,))
    values, hit_fit = cache.get_or_make("basefit", (repr(case), repr(truth), repr(runs), repr(base_tissue),
                                                    repr(spec), data_code, fit_code),
                                        lambda: base_fit(spec, cal))
    t_fit = time.perf_counter() - t0 - t_data
    spec = dataclasses.replace(spec, tissue=dataclasses.replace(base_tissue, **values))
    bounds = {f: (v / 5, v * 5) for f, v in values.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = run_diagnosis(spec, values, bounds, meas, roles, effects or implemented_effects(), workers=workers,
                          name=case.name, n_second=n_second, streams=series if streams else (), upstream=upstream)
    a = d.attribution
    if os.environ.get("NEEDLE_ID_WITHHELD_DUMP"):  # development: every candidate's fit, to rescore offline
        import pickle
        dump = Path(os.environ["NEEDLE_ID_WITHHELD_DUMP"]) / f"{case.name}.pkl"
        dump.parent.mkdir(parents=True, exist_ok=True)
        dump.write_bytes(pickle.dumps(dict(attribution=a, measurements=meas, roles=roles, series=series)))
    ranked = [c.name for c in a.singles if c.status == "ok"]
    # some stream's held-out base RMSE beyond its pooled repeat spread (the diagnosis' "gap" in its own words)
    excess = {"deflection": a.base.heldout_rmse_m / a.noise_floor_m}
    for sname in a.streams:
        fl = {x.condition.name: x.grid_m.size for x in series if x.stream == sname
              and roles[x.condition.name] == "validation"}
        num = sum(n * a.base.stream_rmse[sname][k] ** 2 for k, n in fl.items())
        excess[sname] = math.sqrt(num / sum(fl.values())) / a.stream_floors[sname]
    # a tie (the data cannot tell the chosen effect apart from others: ``Attribution.tied``) is answered with all
    # of them; it is right only when every tied effect is an accepted one, never by the tie-break's coin flip
    answer = (a.best_single, *a.tied) if a.best_single else ()
    if a.best_single:
        verdict = " ~ ".join(sorted(answer)) if a.tied else a.best_single
    else:
        verdict = NOGAP if not max(excess.values()) > 1.0 else UNEXPLAINED
    if case.expect == ():
        right = a.best_single is None
    elif case.expect == ("not explained",):
        right = verdict == UNEXPLAINED
    else:
        right = bool(answer) and all(n in case.expect for n in answer)
    tied_with_right = bool(a.tied) and not right and any(n in case.expect for n in answer)
    n_rep = min(r.repeats for g in runs for r in g)
    detectable = is_detectable(det, n_rep) if det else None
    right_detectable = counted_right(right, detectable, a.best_single, case.expect)
    closed = {n: 100 * a.stats[n]["gap_closed"] for n in case.expect if n in a.stats}
    dw = d.slices["depth_window"]
    dw = dw[dw["role"] == "validation"].sort_values("rmse_m", ascending=False)
    worst_window = str(dw["slice"].iloc[0]) if len(dw) else ""
    # out of catalogue: the location is right when the worst held-out depth window starts at or after the
    # place the effect begins (the collet slip: 62 mm at the earliest, windows of 20 mm)
    location_right = (float(worst_window.split("-")[0]) >= 20 * math.floor((case.slip_mm[0] - case.slip_mm[1]) / 20)
                      if case.slip_mm and worst_window else None)
    visible = bool(max(excess.values()) > 1.0 or a.best_single)
    return dict(case=case.name, truth=case.truth, repeats=n_rep, visible=visible, detectable=detectable, detect=det,
                right_detectable=bool(right_detectable),
                excess=excess, stream_gaps=dict(a.stream_gaps),
                expect=list(case.expect), form=case.form, differs=case.differs,
                verdict=verdict, right=bool(right), tied=list(a.tied), tied_with_right=tied_with_right,
                best_single=a.best_single,
                ranked=ranked[:4], first=ranked[0] if ranked else None,
                best_pair=a.best_pair, gap_mm=1e3 * a.heldout_gap_m, floor_mm=1e3 * a.noise_floor_m,
                closed_pct=max(closed.values()) if closed else None,
                first_closed_pct=100 * a.stats[ranked[0]]["gap_closed"] if ranked else None,
                stats={n: {k: a.stats[n].get(k) for k in ("p", "lr_p", "replicate_p", "heldout_p", "heldout_variance",
                                                           "heldout_reference_variance", "replicate_t2", "delta_bic",
                                                           "gap_closed", "joint_gap_closed", "closed_stream",
                                                           "stream_gaps", "reason", "apart_p", "apart_p_reverse",
                                                           "apart_from", "upstream")}
                       for n in ranked},
                values={n: {k: float(v) for k, v in a.get(n).values.items()} for n in ranked[:2]},
                cost={c.name: (round(c.seconds, 1), c.n_calls) for c in (a.base, *a.singles, *a.pairs)},
                # the separating experiment of each tied pair (needle_id.diagnose.design): reported, not scored
                designs=[dict(pair=f"{z.chosen} ~ {z.other}", sentence=z.sentence(),
                              condition=z.best.condition.name if z.best else None,
                              label=z.best.condition.label if z.best else None,
                              rotations_mm=[1e3 * r for r in z.best.condition.rotation_depths_m] if z.best else [],
                              velocity_mm_s=1e3 * z.best.condition.velocity_m_s if z.best else None,
                              template=z.best.condition.template if z.best else None,
                              repeats=z.best.repeats if z.best else None,
                              max_difference_mm=1e3 * z.best.max_difference_m if z.best else None,
                              noncentrality=z.best.noncentrality if z.best else None,
                              refit_noncentrality=z.best.refit_noncentrality if z.best else None,
                              repeats_held=z.best.repeats_held if z.best else None,
                              repeats_refit=z.best.repeats_refit if z.best else None,
                              extrapolated=z.best.extrapolated if z.best else None, n_calls=z.n_calls)
                         for z in a.designs],
                worst_window=worst_window, location_right=location_right, summary=d.summary, messages=d.messages,
                n_calls=d.n_calls, seconds=time.perf_counter() - t0, data_seconds=t_data, fit_seconds=t_fit,
                cached=[n for n, h in (("data", hit_data), ("fit", hit_fit)) if h])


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
                # ties that name the right effect beside a wrong one: reported, not counted as right
                tied_with_right=[(r["case"], r["verdict"]) for r in eff if r.get("tied_with_right")],
                # the diagnosis' own first-named effect (a tie's chosen one: the pairwise apart tests' pick) is
                # an accepted answer, ties included: reported beside effect_right, which counts a tie as right
                # only when every tied effect is accepted (the harness' headline)
                effect_named_first=f"{sum(bool(r.get('best_single')) and r['best_single'] in r['expect'] for r in eff)}"
                                   f"/{len(eff)}",
                none_right=f"{sum(r['right'] for r in none)}/{len(none)}",
                mean_closed_pct=float(np.mean(closed)) if closed else float("nan"),
                ooc=[(r["case"], r["verdict"], r["worst_window"], r.get("location_right")) for r in ooc])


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


def _worst_excess(r: dict[str, Any]) -> str:
    ex = r.get("excess") or {}
    if not ex:
        return "-"
    k = max(ex, key=ex.get)
    return f"{ex[k]:.2f} ({k[:5]})"


def table(results: list[dict[str, Any]]) -> str:
    """Per dataset: answer, first-ranked candidate, gap and gap closed."""
    # "visible" and "no gap" read the pooled held-out RMSE over the pooled repeat spread (worst stream shown);
    # the gap columns are condition by condition (a condition inside its own spread adds nothing), so they can be
    # > 0 where the pooled RMSE is inside the pooled spread (torsion_lag at 3 repeats: 0.254 mm, RMSE/floor 0.99)
    out = ["| dataset | form differs | visible | answer | right | first ranked | held-out RMSE / floor (worst "
           "stream) | held-out deflection gap beyond noise [mm] | joint gap per stream [noise units] | closed by the "
           "right effect | worst held-out depth window | s |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        cp = f"{r['closed_pct']:.0f} %" if r["closed_pct"] is not None else "-"
        out.append(f"| {r['case']} | {'yes' if r['differs'] else ''} | {'yes' if r['visible'] else 'no'} | {r['verdict']} | {'yes' if r['right'] else 'NO'}"
                   f" | {r['first']} | {_worst_excess(r)} | {r['gap_mm']:.3f} (floor {r['floor_mm']:.3f}) | "
                   f"{', '.join(f'{k[:5]} {v:.2g}' for k, v in r.get('stream_gaps', {}).items() if v > 0) or '-'} | "
                   f"{cp} | {r['worst_window']} | "
                   f"{r['seconds']:.0f} |")
    return "\n".join(out)


def extra_condition(case: Case, truth: Truth, design: dict[str, Any], names: set[str], k0: int = 100):
    """The suggested condition of a tied pair's design rendered from the truth: (DeflectionMeasurement, streams).

    As :func:`generate` makes a condition (same rig, same effect, same streams and grids), with the design's
    repeats; its insertions are seeded by their index from ``k0 + 1`` on (the scheme of :func:`generate`,
    ``<condition>-r<k>``), so they are new insertions even where the condition was recorded; the condition is
    renamed ``<name>-extra`` when ``names`` (the recorded conditions) already hold its name."""
    from needle_id.diagnose.evidence import StreamSeries
    from needle_id.identify.problem import DeflectionMeasurement

    run = Run(float(design["velocity_mm_s"]), tuple(float(r) for r in design["rotations_mm"]),
              bool(design["template"]), repeats=int(design["repeats"]))
    cond = dataclasses.replace(run.condition, acceleration_m_s2=1e-3 * truth.encoder.acceleration_mm_s2)
    if cond.name in names:
        cond = dataclasses.replace(cond, name=cond.name + "-extra")
    reps = [_insertion(truth, case, run, k) for k in range(k0 + 1, k0 + 1 + run.repeats)]
    m = DeflectionMeasurement.from_repeats(cond, [(r["d"], r["w"]) for r in reps], 1e-3, 3e-3)
    force_grid = np.arange(3e-3, 1e-3 * DEPTH_MM - 3e-3 + 1e-12, 1e-3)
    ss = [StreamSeries.from_repeats("depth_error_m", cond, [(r["d"], r["depth_error_m"]) for r in reps], m.depth_m)]
    ss += [StreamSeries.from_repeats(c, cond, [(r["robot_m"], r[c]) for r in reps], force_grid)
           for c in FORCE_STREAMS]
    return m, ss


def resolve_ties(case: Case, base_tissue, truth: Truth, result: dict[str, Any], *, role: str = "calibration",
                 upstream=None,
                 cache: StageCache | None = None, runs=(CALIBRATION, HELDOUT), streams: bool = True
                 ) -> dict[str, Any] | None:
    """Add every suggested separating condition of a tied case to its insertions of ``role``, rerun.

    ``role``: ``"calibration"`` (the extra insertions are fitted: they enter the apart test's calibration
    half and move every refit) or ``"validation"`` (held out: what the design predicts, the held-out half's
    gain).

    Returns the rerun's result (:func:`run_case`) with ``added`` (the conditions and their insertions),
    or None when the case has no tie with a suggested condition.  Does not change the harness's scoring."""
    ds = [z for z in result.get("designs") or [] if z.get("condition")]
    if not ds:
        return None
    names = {r.condition.name for g in runs for r in g}
    extra, seen = [], set()
    for z in ds:
        key = (z["velocity_mm_s"], tuple(z["rotations_mm"]), z["template"])
        if key in seen:        # one condition for two pairs: the larger repeat count
            continue
        seen.add(key)
        same = [y for y in ds if (y["velocity_mm_s"], tuple(y["rotations_mm"]), y["template"]) == key]
        extra.append(extra_condition(case, truth, max(same, key=lambda y: y["repeats"]), names))
    r = run_case(case, base_tissue, truth, workers=2, runs=runs, streams=streams, cache=cache, upstream=upstream,
                 extra=tuple(extra), extra_role=role)
    r["added"] = [f"{m.condition.name} x {m.n_repeats} ({role})" for m, _ in extra]
    return r


def designs_table(results: list[dict[str, Any]]) -> str:
    """Per tied pair of a dataset: the suggested separating experiment (empty when no dataset ends in a tie)."""
    rows = [(r["case"], z) for r in results for z in r.get("designs") or []]
    if not rows:
        return ""
    out = ["| dataset | tied pair | suggested experiment | insertions for alpha at 80 % power (held out / "
           "fitted) | noise extrapolated | fits differ by up to [mm] | noise units per insertion (held out) |",
           "|---|---|---|---|---|---|---|"]
    for case, z in rows:
        counts = (f"{z['repeats']} ({z.get('repeats_held') or '-'} / {z.get('repeats_refit') or '-'})"
                  if z["repeats"] else "-")
        out.append(f"| {case} | {z['pair']} | {z['label'] or 'none on the menu'} | {counts} | "
                   + (f"{'yes' if z.get('extrapolated') else 'no'} | {z['max_difference_mm']:.3f} | "
                      f"{z['noncentrality']:.2g} |" if z["label"] else "- | - | - |"))
    return "\n".join(out)


DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "needle-id" / "withheld-effects"


def protocol(repeats: int | None = None) -> tuple[tuple[Run, ...], tuple[Run, ...]]:
    """The harness protocol (calibration, held out), every condition with ``repeats`` repeats (None: as defined)."""
    if repeats is None:
        return CALIBRATION, HELDOUT
    if repeats < 2:
        raise ValueError(f"withheld-effects harness: at least 2 repeats per condition, got {repeats}")
    return tuple(tuple(dataclasses.replace(r, repeats=repeats) for r in g) for g in (CALIBRATION, HELDOUT))


def _case_task(name: str, upstream: tuple, cache_dir: str | None, streams: bool,
               repeats: int | None = None) -> dict[str, Any]:
    """One case in a Dask worker (candidates one after the other: the cases are the parallel work)."""
    warnings.simplefilter("ignore")
    base_tissue, unc = upstream[0]
    case = next(c for c in CASES if c.name == name)
    return run_case(case, base_tissue, phantom_truth(case.phantom), workers=1, streams=streams,
                    runs=protocol(repeats), cache=StageCache(Path(cache_dir) if cache_dir else None), upstream=unc)


def _upstream_task(phantom: int, mode: str, workdir: str, cache_dir: str | None):
    warnings.simplefilter("ignore")
    t = time.perf_counter()
    out = upstream_stages(phantom_truth(phantom), 100 + phantom, mode, Path(workdir),
                          StageCache(Path(cache_dir) if cache_dir else None))
    return out, time.perf_counter() - t


def _report(i: int, n: int, r: dict[str, Any]) -> None:
    print(f"[{i}/{n}] {r['case']}: {r['verdict']} ({'right' if r['right'] else 'WRONG'}; first {r['first']}, "
          f"gap {r['gap_mm']:.3f} mm, closed {r['closed_pct']}) {r['seconds']:.0f} s (data {r['data_seconds']:.0f} s, "
          f"fit {r['fit_seconds']:.0f} s, cached: {', '.join(r['cached']) or 'none'}), {r['n_calls']} simulator calls",
          flush=True)


def run_cases(cases: list[Case], mode: str, *, workers: int = 2, cache_dir: str | None = None, workdir: str = ".",
              streams: bool = True, json_path: str | None = None, repeats: int | None = None) -> list[dict[str, Any]]:
    """Run ``cases``: on a Dask ``LocalCluster`` of ``workers`` processes (one case per worker at a time), or
    in this process for ``workers == 1``.  The upstream identification runs once per phantom, before its cases.
    Results come back in the order of ``cases``; ``json_path`` is rewritten as each case finishes.
    ``repeats``: repeats of every condition (None: the protocol's, :func:`protocol`)."""
    done: dict[str, dict[str, Any]] = {}

    def record(r: dict[str, Any]) -> None:
        done[r["case"]] = r
        _report(len(done), len(cases), r)
        if json_path:
            out = [done[c.name] for c in cases if c.name in done]
            tmp = Path(json_path).with_suffix(".tmp")
            tmp.write_text(json.dumps(out, indent=1, default=float))
            tmp.replace(json_path)

    phantoms = sorted({c.phantom for c in cases})
    if workers <= 1:
        ups = {}
        for k in phantoms:
            ups[k], sec = _upstream_task(k, mode, workdir, cache_dir)
            print(f"upstream of phantom {k} ({mode}): {sec:.0f} s", flush=True)
        for c in cases:
            tissue, unc = ups[c.phantom]
            record(run_case(c, tissue, phantom_truth(c.phantom), workers=2, streams=streams,
                            runs=protocol(repeats), cache=StageCache(Path(cache_dir) if cache_dir else None),
                            upstream=unc))
        return [done[c.name] for c in cases]
    from distributed import as_completed

    from needle_id.pipeline.executor import DaskExecutor

    here = Path(__file__).resolve()
    # the workers import this harness's modules and the needle_id of this checkout
    os.environ["PYTHONPATH"] = os.pathsep.join([str(here.parent), str(here.parents[1]),
                                                os.environ.get("PYTHONPATH", "")])
    # the tasks by reference to the importable module (not this script's __main__ copy, which would be
    # pickled by value, without its source for the cache keys)
    import withheld_effects as harness

    with DaskExecutor(workers=workers, dashboard=False) as ex:
        client = ex.client
        print(f"{ex.description}", flush=True)
        ups = {k: client.submit(harness._upstream_task, k, mode, workdir, cache_dir, pure=False, priority=100,
                                key=f"upstream-{k}") for k in phantoms}
        futs = {client.submit(harness._case_task, c.name, ups[c.phantom],
                              cache_dir, streams, repeats, pure=False, key=f"case-{c.name}", priority=len(cases) - i): c.name
                for i, c in enumerate(cases)}
        for k, f in ups.items():
            print(f"upstream of phantom {k} ({mode}): {f.result()[1]:.0f} s", flush=True)
        for f in as_completed(futs):
            try:
                record(f.result())
            except Exception as exc:  # a case that fails is reported, the others go on
                print(f"case {futs[f]} failed: {type(exc).__name__}: {exc}", flush=True)
    return [done[c.name] for c in cases if c.name in done]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--quick", action="store_true",
                    help="a subset (none-a1, tissue_layer, torsion_lag, camera_scale, ooc-collet-slip) with the "
                         "nominal upstream")
    ap.add_argument("--upstream", choices=("identified", "nominal"), default=None)
    ap.add_argument("--workers", type=int, default=2,
                    help="Dask LocalCluster worker processes; cases run in parallel, one per worker (1: in this "
                         "process, the candidates in parallel processes instead)")
    ap.add_argument("--deflection-only", action="store_true",
                    help="score candidates on the tip deflection only (the method before the joint streams)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="repeats of every condition (default: the protocol's, %d)" % CALIBRATION[0].repeats)
    ap.add_argument("--json", default=None, help="write every result here (after each dataset)")
    ap.add_argument("--workdir", default=None, help="folder for the upstream raw records (default: a temp dir)")
    ap.add_argument("--cache", default=str(DEFAULT_CACHE),
                    help="folder of cached stages (upstream per phantom, each case's data and blind fit), keyed by "
                         "their inputs and the code that makes them (default: %(default)s)")
    ap.add_argument("--no-cache", action="store_true", help="compute every stage")
    ap.add_argument("--resolve-ties", action="store_true",
                    help="for each tied case, render the suggested separating condition(s) from the truth (the "
                         "suggested repeats), add them to the calibration insertions, rerun the diagnosis and "
                         "print whether the tie resolves to the right effect (the scoring above is unchanged)")
    ap.add_argument("--resolve-role", choices=("calibration", "validation"), default="calibration",
                    help="where --resolve-ties adds the insertions: fitted (calibration) or held out (validation, "
                         "what the design's count predicts) (default: %(default)s)")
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
                    r["detectable"] = is_detectable(r["detect"], r.get("repeats") or 3)
                r["right_detectable"] = counted_right(r["right"], r.get("detectable"), None if
                                                      r["verdict"].startswith("nothing") else r["verdict"],
                                                      tuple(r["expect"]))
                merged[r["case"]] = r
        order = [c.name for c in CASES]
        res = sorted(merged.values(), key=lambda r: order.index(r["case"]) if r["case"] in order else 99)
        dz = designs_table(res)
        print(confusion(res), "", table(res), "", *(["separating experiments of the ties:", dz, ""] if dz else []),
              detect_table(res), "", "targets: " + json.dumps(scores(res), default=float), sep="\n")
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
    cache_dir = None if args.no_cache else args.cache
    t0 = time.perf_counter()
    try:
        results = run_cases(cases, mode, workers=args.workers, cache_dir=cache_dir, workdir=tmp.name,
                            streams=not args.deflection_only, json_path=args.json, repeats=args.repeats)
        resolved = []
        if args.resolve_ties:
            for r in results:
                c = next(x for x in CASES if x.name == r["case"])
                if not any(z.get("condition") for z in r.get("designs") or []):
                    continue
                truth = phantom_truth(c.phantom)
                tissue, unc = upstream_stages(truth, 100 + c.phantom, mode, Path(tmp.name),
                                              StageCache(Path(cache_dir) if cache_dir else None))
                rr = resolve_ties(c, tissue, truth, r, role=args.resolve_role, upstream=unc,
                                  runs=protocol(args.repeats),
                                  cache=StageCache(Path(cache_dir) if cache_dir else None),
                                  streams=not args.deflection_only)
                resolved.append((r, rr))
                print(f"resolve {c.name}: + {', '.join(rr['added'])} -> {rr['verdict']} "
                      f"({'right' if rr['right'] else 'wrong'}; was {r['verdict']}) {rr['seconds']:.0f} s", flush=True)
    finally:
        tmp.cleanup()
    print()
    n_rep = protocol(args.repeats)[0][0].repeats
    print(f"withheld-effects harness: {len(results)} datasets, {n_rep} repeats per condition, upstream {mode}, "
          f"{time.perf_counter() - t0:.0f} s")
    print(confusion(results))
    print()
    print(table(results))
    print()
    dz = designs_table(results)
    if dz:
        print("separating experiments of the ties (needle_id.diagnose.design; not scored):")
        print(dz)
        print()
    print("detectability (RMS of effect-on minus effect-off truth / pooled repeat spread, per stream):")
    print(detect_table(results))
    print()
    print("targets:", json.dumps(scores(results), default=float))
    if resolved:
        print()
        print("ties with the suggested experiment added to the calibration insertions (not scored above):")
        print("| dataset | was | added | answer | right |\n|---|---|---|---|---|")
        for r, rr in resolved:
            print(f"| {r['case']} | {r['verdict']} | {', '.join(rr['added'])} | {rr['verdict']} | "
                  f"{'yes' if rr['right'] else 'no'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
