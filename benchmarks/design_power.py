"""Empirical power of the separating experiment's count (``needle_id/diagnose/design.py``), over many draws.

    nice -n 10 python benchmarks/design_power.py [--cases torsion_lag,strain_stiffening,sls_springs] [--draws 10]
                                                 [--variants truth,chosen] [--cache DIR] [--full-json FILE]
                                                 [--json out.json] [--report out.json]

When the diagnosis ties two candidates (``Attribution.tied``) it suggests one insertion condition and a count
``N``: "N insertions for alpha at 80 % power" (one-sided alpha / 2, the tie test's p being doubled; alpha 1 %).
This checks that claim on the withheld-effects harness's tie cases (``benchmarks/withheld_effects.py``, 4
repeats, identified upstream, its stage cache):

1. each case's recorded data are diagnosed once (``run_case``) with the candidates restricted to the tied set
   (the chosen candidate and those tied with it; no second effect): the tie, its apart p and its designs.  With
   ``--full-json`` (a ``withheld_effects.py --json`` run of the same cases with the full catalogue) the restricted
   run's tie and apart p are printed beside the full run's (the designs depend only on the tied fits);
2. per suggested condition (designs of one case sharing the condition and count are drawn once), ``--draws``
   independent sets of the suggested ``N`` insertions (insertion indices ``1000 + 100 * draw + 1..N``, disjoint
   from the harness's 1-4 and ``--resolve-ties``' 101-...), added to the held-out insertions (what the count is
   for) and the case rediagnosed (restricted candidates; the separating designs of the rerun are not scored:
   ``_tie_designs`` is switched off in this process);
3. two variants of where the extra insertions come from: ``truth`` (the rig truth of the case, its withheld
   effect) and ``chosen`` (the design's own assumption: the chosen fitted candidate is the truth -- the rig
   renders them with the fit's tissue, the identified upstream values with the fitted K_s, C_s, and the fitted
   effect parameters as simulator options; the rig's per-trial scatter, numerics, carrier and noise as usual).

Per draw: the pair's apart p (``stats[other]["apart_p"]`` against the chosen one; None when the pair is no
longer held-out equivalent or significant), whether the pair is told apart (exactly one of the two in the
answer), whether the answer is the right effect, the verdict; and the new condition alone, scored as the design
assumes: the held-out deviance gain of its mean, the chosen fit against the other (held-out weights and repeat
noise of the recorded data, :mod:`needle_id.diagnose.design`), in units of its predicted sd,
``z = G / (2 sqrt(V1 / N))`` (sd 1 over the draws when the pooled noise ``V1`` is right), and ``G / S`` (S: its
predicted mean when the chosen fit is the truth).
Printed per design: claimed N (with the other fit refitted, and held), the claimed power at N, the empirical
rate of "told apart" with a Wilson 95 % interval, the rate of "right and told apart", the rate of the new
condition's own z above ``z_{1-alpha/2}``, and the mean of ``G / S``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import withheld_effects as we  # noqa: E402
from needle_id.data.rig.truth import Truth  # noqa: E402
from needle_id.diagnose import attribution as _attribution  # noqa: E402
from needle_id.diagnose import design as _design  # noqa: E402
from needle_id.diagnose import implemented_effects  # noqa: E402
from needle_id.diagnose.effects import _same_tissue  # noqa: E402
from needle_id.model import SimulationSettings  # noqa: E402
from needle_id.params import TissueParams  # noqa: E402
from withheld_data import CASES, Case, StageCache, _null_case, phantom_truth, upstream_stages  # noqa: E402

__all__ = ["ALPHA", "FitTruth", "wilson", "effect_options", "chosen_truth", "pair_outcome", "new_condition_z",
           "main"]

ALPHA = 0.01
POWER = 0.8
DEFAULT_CASES = ("torsion_lag", "strain_stiffening", "sls_springs")
_LAST: dict[str, Any] = {}


def _capture(*args, **kwargs):
    """``run_diagnosis`` that keeps the Diagnosis (run_case returns only a summary dict)."""
    from needle_id.diagnose import run_diagnosis

    d = run_diagnosis(*args, **kwargs)
    _LAST.update(diagnosis=d, measurements=list(args[3]), roles=dict(args[4]),
                 streams=list(kwargs.get("streams") or ()))
    return d


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial rate ``k / n`` (95 % for ``z = 1.96``)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, c - h), min(1.0, c + h))


@dataclass(frozen=True)
class FitTruth(Truth):
    """A rig truth whose nominal tissue is a fitted one (the per-trial scatter of the truth still applies)."""

    fitted: TissueParams | None = None

    def tissue_params(self) -> TissueParams:
        return self.fitted if self.fitted is not None else super().tissue_params()


def effect_options(effect, values: dict[str, float]) -> dict[str, Any]:
    """The ``SimulationSettings`` options a fitted settings-effect sets (its hook applied to the defaults)."""
    # camera effects and tissue rescales are not simulator options; pre_curvature's camera hook (the deflection
    # from the entry point) is what the rig's tip path does anyway
    if effect.physical_class.startswith("measurement") or effect.tissue is not _same_tissue:
        raise ValueError(f"design_power: effect {effect.name!r} is not a simulator option; not rendered")
    s0 = SimulationSettings()
    s = effect.settings(values, s0)
    return {f.name: getattr(s, f.name) for f in dataclasses.fields(s) if getattr(s, f.name) != getattr(s0, f.name)}


def chosen_truth(case: Case, truth: Truth, tissue: TissueParams, cand, effect) -> tuple[FitTruth, Case]:
    """The rig truth and case of the ``chosen`` variant: the fitted tissue and the fitted effect as options."""
    fitted = dataclasses.replace(tissue, **{f: cand.values[f] for f in ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")})
    ft = FitTruth(**{f.name: getattr(truth, f.name) for f in dataclasses.fields(Truth)}, fitted=fitted)
    return ft, dataclasses.replace(_null_case(case), options=effect_options(effect, cand.values))


def pair_outcome(a, x: str, y: str, expect: tuple[str, ...]) -> dict[str, Any]:
    """The pair (x chosen on the recorded data, y tied with it) in a rerun's attribution ``a``."""
    ans = set((a.best_single, *a.tied)) if a.best_single else set()
    p = None
    for u, v in ((x, y), (y, x)):
        s = a.stats.get(v) or {}
        if s.get("apart_from") == u:
            p = s.get("apart_p")
    apart = (x in ans) != (y in ans)
    right = bool(ans) and all(n in expect for n in ans)
    return dict(apart_p=p, told_apart=bool(apart), right=right, right_apart=bool(apart and right),
                best=a.best_single, tied=list(a.tied),
                significant={n: bool((a.stats.get(n) or {}).get("significant")) for n in (x, y)},
                gap_closed={n: (a.stats.get(n) or {}).get("gap_closed") for n in (x, y)},
                p={n: (a.stats.get(n) or {}).get("p") for n in (x, y)},
                reason={n: (a.stats.get(n) or {}).get("reason") for n in (x, y)})


def new_condition_z(a, noise, x: str, y: str, m_new, s_new) -> dict[str, float]:
    """The new condition alone, as the design scores it: ``z = G / (2 sqrt(V1 / N))`` and ``G / S``.

    ``G``: its mean's held-out deviance gain of the chosen fit ``x`` over ``y`` (the rerun's stored predictions and
    residuals); ``S = sum w |Delta|^2`` its mean when ``x`` is the truth; ``V1`` the recorded repeats' noise
    (``noise``: design.noise_model of the recorded data with its attribution's held-out weights)."""
    hw = noise.weights
    cx, cy = a.get(x), a.get(y)
    nm = m_new.condition.name
    if cx is None or cy is None or nm not in cx.predictions:
        return dict(z=math.nan, g_over_s=math.nan, z_expected=math.nan)
    diff = {"deflection": cx.predictions[nm] - cy.predictions[nm]}
    gain = hw["deflection"] * float(np.sum((m_new.deflection_m - cy.predictions[nm]) ** 2)
                                    - np.sum((m_new.deflection_m - cx.predictions[nm]) ** 2))
    grids = {"deflection": np.asarray(m_new.depth_m, float)}
    for ss in s_new:
        k = (ss.stream, nm)
        if ss.stream not in noise.weights or k not in cx.stream_residuals or k not in cy.stream_residuals:
            continue
        rx, ry = cx.stream_residuals[k], cy.stream_residuals[k]
        d = ry - rx
        if ss.stream == "depth_error_m":
            d = d - float(np.mean(d))
        diff[ss.stream] = d
        grids[ss.stream] = np.asarray(ss.grid_m, float)
        gain += noise.weights[ss.stream] * float(ry @ ry - rx @ rx)
    (d1, _, _, _, v1), _ = _design._score(noise, m_new.condition, diff, grids)
    s_tot = sum(noise.weights[s_] * float(v @ v) for s_, v in diff.items())
    n = m_new.n_repeats
    sd = 2.0 * math.sqrt(v1 / n) if v1 > 0 else math.nan
    return dict(z=gain / sd, g_over_s=gain / s_tot if s_tot > 0 else math.nan, z_expected=s_tot / sd,
                delta1=d1)


@contextlib.contextmanager
def _designs_off():
    """The reruns' attribution without separating designs (this process only): they are not scored here."""
    _attribution._tie_designs = lambda *args, **kwargs: []
    try:
        yield
    finally:
        _attribution._tie_designs = _ORIG_TIE_DESIGNS


def _commit() -> str:
    try:
        here = Path(__file__).resolve().parents[1]
        c = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        d = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True)
        return c.stdout.strip() + ("+dirty" if d.stdout.strip() else "")
    except OSError:
        return "unknown"


def _groups(r: dict[str, Any]) -> list[dict[str, Any]]:
    """The case's designs grouped by (condition, count): one set of draws serves every pair of a group."""
    out: dict[tuple, dict[str, Any]] = {}
    for z in r.get("designs") or []:
        if not z.get("condition"):
            continue
        key = (z["condition"], z["repeats"])
        g = out.setdefault(key, dict(condition=z["condition"], repeats=z["repeats"], design=z, pairs=[]))
        g["pairs"].append(z)
    return list(out.values())


def claimed_power(z: dict[str, Any]) -> float:
    """The design's own power at its count for held-out insertions (what this benchmark adds; nothing refits):
    ``Phi(sqrt(N) delta1 - z_{1-alpha/2})`` with the held ``delta1`` (``noncentrality``).  (Before the
    count became the larger of the held and refit counts, this read the refit ``delta1`` at the refit count:
    the 89-100 % of docs/diagnosis.md's first table.)"""
    d1 = z["noncentrality"]
    return float(stats.norm.cdf(math.sqrt(z["repeats"]) * d1 - stats.norm.isf(ALPHA / 2)))


def run(cases: list[str], draws: int, variants: list[str], cache_dir: str, full_json: str | None,
        json_path: str | None, full_draws: int = 0) -> dict[str, Any]:
    """Every case's recorded run, then the draws of each design group and variant (results rewritten to
    ``json_path`` after every draw).  ``full_draws``: the first draws of the ``truth`` variant are also
    rediagnosed with the full catalogue (a second effect as in the harness), to check the restriction."""
    warnings.simplefilter("ignore")
    we.run_diagnosis = _capture      # this process only: run_case's diagnosis kept for the draws' scoring
    cache = StageCache(Path(cache_dir))
    by_name = {e.name: e for e in implemented_effects()}
    full = {r["case"]: r for r in json.loads(Path(full_json).read_text())} if full_json else {}
    out: dict[str, Any] = dict(commit=_commit(), alpha=ALPHA, power=POWER, draws=draws, variants=variants,
                               cases={})

    def save() -> None:
        if json_path:
            tmp = Path(json_path).with_suffix(".tmp")
            tmp.write_text(json.dumps(out, indent=1, default=float))
            tmp.replace(json_path)

    import tempfile

    tmp = tempfile.TemporaryDirectory()
    try:
        for name in cases:
            case = next(c for c in CASES if c.name == name)
            truth = phantom_truth(case.phantom)
            tissue, unc = upstream_stages(truth, 100 + case.phantom, "identified", Path(tmp.name), cache)
            f = full.get(name)
            tie_set = None
            if f is not None and f.get("tied"):
                chosen0 = next(n for n in f["verdict"].split(" ~ ") if n not in f["tied"])
                tie_set = [chosen0, *f["tied"]]
            if tie_set is None:          # no full run given: the harness' final-matrix ties
                tie_set = dict(torsion_lag=["torsion_lag", "tissue_layer", "tissue_gradient"],
                               strain_stiffening=["strain_stiffening", "tissue_gradient"],
                               sls_springs=["pre_curvature", "sls_springs", "camera_rotation"])[name]
            effs = [by_name[n] for n in tie_set]
            t0 = time.perf_counter()
            r0 = we.run_case(case, tissue, truth, workers=2, effects=effs, n_second=0, cache=cache, upstream=unc)
            d0 = _LAST["diagnosis"]
            a0 = d0.attribution
            rec = dict(tie_set=tie_set, verdict=r0["verdict"], seconds=time.perf_counter() - t0,
                       apart_p={n: r0["stats"][n].get("apart_p") for n in r0["stats"]},
                       designs=r0["designs"], full=(dict(verdict=f["verdict"], seconds=f["seconds"],
                                                         apart_p={n: f["stats"][n].get("apart_p")
                                                                  for n in tie_set if n in f["stats"]},
                                                         designs=f.get("designs"))
                                                    if f else None), groups=[])
            out["cases"][name] = rec
            print(f"{name}: restricted to {', '.join(tie_set)}: {r0['verdict']}, apart p "
                  f"{ {n: p for n, p in rec['apart_p'].items() if p is not None} }, {rec['seconds']:.0f} s"
                  + (f"; full catalogue: {f['verdict']}, apart p {rec['full']['apart_p']}" if f else ""), flush=True)
            for z in r0["designs"]:
                print(f"  design {z['pair']}: {z['label']} x {z['repeats']}", flush=True)
            save()
            if not a0.tied:
                continue
            meas0, _, series0 = _recorded()
            # the recorded data's repeat noise, weighted as its attribution weighed the held-out streams: once
            noise0 = _design.noise_model(meas0, series0, a0.heldout_weights)
            names = {m.condition.name for m in meas0}
            chosen = a0.best_single
            for g in _groups(r0):
                grec = dict(condition=g["condition"], repeats=g["repeats"],
                            pairs=[dict(pair=z["pair"], other=z["pair"].split(" ~ ")[1],
                                        repeats=z["repeats"], noncentrality=z["noncentrality"],
                                        refit_noncentrality=z["refit_noncentrality"],
                                        repeats_held=_held(a0, z), claimed_power=claimed_power(z))
                                   for z in g["pairs"]], draws={v: [] for v in variants})
                rec["groups"].append(grec)
                for v in variants:
                    if v == "truth":
                        rtruth, rcase = truth, case
                    else:
                        rtruth, rcase = chosen_truth(case, truth, tissue, a0.get(chosen), by_name[chosen])
                    for j in range(draws):
                        t1 = time.perf_counter()
                        m_new, s_new = we.extra_condition(rcase, rtruth, g["design"], names, k0=1000 + 100 * j)
                        with _designs_off():
                            rr = we.run_case(case, tissue, truth, workers=2, effects=effs, n_second=0, cache=cache,
                                             upstream=unc, extra=((m_new, s_new),), extra_role="validation")
                        a = _LAST["diagnosis"].attribution
                        dr = dict(draw=j, verdict=rr["verdict"], right=rr["right"],
                                  seconds=time.perf_counter() - t1, pairs={},
                                  gap_mm=rr["gap_mm"], floor_mm=rr["floor_mm"],
                                  candidates={n: dict(significant=bool((a.stats.get(n) or {}).get("significant")),
                                                      p=(a.stats.get(n) or {}).get("p"),
                                                      gap_closed=(a.stats.get(n) or {}).get("gap_closed"),
                                                      reason=(a.stats.get(n) or {}).get("reason"))
                                              for n in tie_set})
                        for p in grec["pairs"]:
                            o = pair_outcome(a, chosen, p["other"], case.expect)
                            o.update(new_condition_z(a, noise0, chosen, p["other"], m_new, s_new))
                            dr["pairs"][p["other"]] = o
                        if v == "truth" and j < full_draws:   # the same draw with the full catalogue
                            t2 = time.perf_counter()
                            with _designs_off():
                                rf = we.run_case(case, tissue, truth, workers=2, cache=cache, upstream=unc,
                                                 extra=((m_new, s_new),), extra_role="validation")
                            af = _LAST["diagnosis"].attribution
                            dr["full"] = dict(verdict=rf["verdict"], seconds=time.perf_counter() - t2,
                                              pairs={p["other"]: pair_outcome(af, chosen, p["other"], case.expect)
                                                     for p in grec["pairs"]})
                            print(f"    full catalogue, same draw: {rf['verdict']} ("
                                  + "; ".join(f"{k}: p {_f(o['apart_p'])} apart {o['told_apart']}"
                                              for k, o in dr["full"]["pairs"].items())
                                  + f") {dr['full']['seconds']:.0f} s", flush=True)
                        grec["draws"][v].append(dr)
                        print(f"  {g['condition']} x {g['repeats']} [{v}] draw {j}: {rr['verdict']} "
                              + "; ".join(f"{k}: p {_f(o['apart_p'])} apart {o['told_apart']} z {o['z']:.2f} "
                                          f"(exp {o['z_expected']:.2f}) G/S {o['g_over_s']:.2f}"
                                          for k, o in dr["pairs"].items())
                              + f"; gap {rr['gap_mm']:.3f} mm (floor {rr['floor_mm']:.3f}); "
                              + ", ".join(f"{n} {'sig' if c['significant'] else 'n.s.'} p {_f(c['p'])} closed "
                                          f"{_f(c['gap_closed'])}" for n, c in dr["candidates"].items())
                              + f" ({dr['seconds']:.0f} s)", flush=True)
                        save()
    finally:
        tmp.cleanup()
    return out


_ORIG_TIE_DESIGNS = _attribution._tie_designs


def _f(p: float | None) -> str:
    return "n/a" if p is None else f"{p:.3g}"


def _held(a, z: dict[str, Any]) -> int | None:
    for d in a.designs:
        if f"{d.chosen} ~ {d.other}" == z["pair"] and d.best is not None:
            return d.best.repeats_held
    return None


def _recorded() -> tuple[list, dict, list]:
    """The recorded measurements, roles and streams the last diagnosis ran on (run_case's data stage)."""
    return _LAST["measurements"], _LAST["roles"], _LAST["streams"]


def _answers(ds: list[dict[str, Any]]) -> str:
    c: dict[str, int] = {}
    for d in ds:
        c[d["verdict"]] = c.get(d["verdict"], 0) + 1
    return "; ".join(f"{k} {v}" for k, v in sorted(c.items(), key=lambda kv: -kv[1]))


def merge(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Several runs' results as one (later runs win per case)."""
    out = dict(results[0], cases={})
    for r in results:
        out["cases"].update(r["cases"])
    out["commit"] = ", ".join(sorted({r["commit"] for r in results}))
    out["draws"] = ", ".join(str(d) for d in sorted({r["draws"] for r in results}))
    return out


def report(res: dict[str, Any]) -> str:
    """The table: per design and variant, claimed vs empirical power."""
    z_crit = stats.norm.isf(ALPHA / 2)
    lines = [f"design_power: code {res['commit']}, alpha {res['alpha']} (one-sided alpha/2 = {res['alpha'] / 2}, "
             f"z = {z_crit:.3f}), {res['draws']} draws per design and variant",
             "| case | pair | condition | N (held) | claimed power | variant | draws | told apart [95 % CI] | "
             "right and told apart | new condition z > z_crit | mean z (claimed) | sd z (claimed 1) | mean G/S | "
             "apart p median | s per draw | answers |", "|---" * 16 + "|"]
    for cname, rec in res["cases"].items():
        for g in rec["groups"]:
            for p in g["pairs"]:
                for v, ds in g["draws"].items():
                    if not ds:
                        continue
                    os_ = [d["pairs"][p["other"]] for d in ds]
                    n = len(os_)
                    k = sum(o["told_apart"] for o in os_)
                    kr = sum(o["right_apart"] for o in os_)
                    lo, hi = wilson(k, n)
                    zs = np.array([o["z"] for o in os_], float)
                    gs = np.array([o["g_over_s"] for o in os_], float)
                    ps = [o["apart_p"] for o in os_ if o["apart_p"] is not None]
                    lines.append(
                        f"| {cname} | {p['pair']} | {g['condition']} | {p['repeats']} ({p['repeats_held']}) | "
                        f"{100 * p['claimed_power']:.0f} % | {v} | {n} | {k}/{n} = {100 * k / n:.0f} % "
                        f"[{100 * lo:.0f}, {100 * hi:.0f}] | {kr}/{n} | {int(np.sum(zs > z_crit))}/{n} | "
                        f"{np.nanmean(zs):.2f} ({np.nanmean([o['z_expected'] for o in os_]):.2f}) | "
                        f"{np.nanstd(zs, ddof=1) if n > 1 else math.nan:.2f} | "
                        f"{np.nanmean(gs):.2f} | {_f(float(np.median(ps)) if ps else None)} ({len(ps)}/{n} tested) | "
                        f"{np.mean([d['seconds'] for d in ds]):.0f} | {_answers(ds)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(DEFAULT_CASES))
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--variants", default="truth,chosen", help="truth, chosen or both (comma-separated)")
    ap.add_argument("--cache", default=str(we.DEFAULT_CACHE), help="the withheld-effects harness's stage cache")
    ap.add_argument("--full-json", default=None, help="withheld_effects.py --json of the same cases (full catalogue)")
    ap.add_argument("--json", default=None, help="write every draw here (rewritten after each)")
    ap.add_argument("--full-draws", type=int, default=0,
                    help="rediagnose the first N draws of the truth variant with the full catalogue too")
    ap.add_argument("--report", default=None, help="print the table of earlier --json files (comma-separated), "
                                                   "run nothing")
    args = ap.parse_args(argv)
    if args.report:
        print(report(merge([json.loads(Path(f).read_text()) for f in args.report.split(",")])))
        return 0
    t0 = time.perf_counter()
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = set(variants) - {"truth", "chosen"}
    if bad:
        ap.error(f"unknown variant(s) {sorted(bad)}")
    res = run([c.strip() for c in args.cases.split(",") if c.strip()], args.draws, variants, args.cache,
              args.full_json, args.json, args.full_draws)
    print()
    print(report(res))
    print(f"\n{time.perf_counter() - t0:.0f} s (sequential, 2 candidate processes; under load of other jobs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
