"""Recovery benchmark over a seeded family of virtual-rig phantoms (issue 9).

    nice -n 10 python benchmarks/recovery.py [--n 12] [--seed 2026] [--only 1,6] [--no-reference]
                                             [--json out.json] [--dense [--dense-velocities 5,10,15,...,50]
                                             [--dense-repeats 10]]

Each phantom (``needle_id.data.rig.family``: K_s 0.3-5x, C_s 0.2-10x, E 0.3-4x the
demo, V_l 0.08-0.5 m/s, m 0.6-1.6, K_I0 and friction over similar spreads) is
synthesized with the reduced protocol (camera and tracking skipped, see
``needle_id.identify.recovery``), identified with the paper-protocol fit
settings, and compared with its truth. Printed: per parameter the error
distribution over the phantoms where it is reported identifiable, how many
phantoms report it not identifiable, and how often the 95 % interval covers
the truth (over every phantom that gives an interval); per phantom the held-out
RMSE against the repeat spread (pooled over conditions, see
``needle_id.identify.checks.pooled_spread_mm``), and (unless ``--no-reference``)
the K_s, C_s error of the *reference fit*: the same calibration curves fitted
with every upstream parameter at the truth and the rig's own number of modes,
i.e. the sampling error of the trials themselves (each trial has its own K_s,
C_s, K_I0 and friction), which no identification chain can remove.

Also printed: the final fit's design advice for K_s, C_s per phantom
(``needle_id.identify.tissue_design``). ``--dense`` runs every phantom a second time
with a dense calibration protocol (default 5, 10, 15, ..., 50 mm/s x 10
repeats, 100 insertions; held-out runs at other velocities kept; not slower than 5 mm/s, the
slowest insertion of the default protocol: at 2 mm/s the measured per-trial
cutting forces scattered 0.5-2.0 N on family-06), prints its tables (the 5 % target
counted where the reported 95 % half-width is <= 5 %) and the default fit's
predicted half-width for that protocol against the achieved one.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from needle_id.data.rig.family import phantom_family  # noqa: E402
from needle_id.identify.recovery import dense_insertions, recover_phantom  # noqa: E402

TARGET_REL = {"K_s": 0.05, "C_s": 0.05}


def summarize(results: list[dict]) -> str:
    """The tables as Markdown; with ``--dense`` results also the dense protocol's and the design check."""
    out = _tables(results)
    if any(r.get("tissue_design") for r in results):
        out += "\n\n" + _design_section(results)
    dense = [r["dense"] for r in results if r.get("dense")]
    if dense:
        c = dense[0]["calibration"]
        out += ("\n\n## Dense protocol: calibration " + ", ".join(f"{q['velocity_mm_s']:g}" for q in c)
                + f" mm/s x {c[0]['repeats']} repeats (same phantoms and data seeds, more trials)\n\n"
                + _tables(dense) + "\n\n" + _design_check(results))
    return out


def _hw(q: dict) -> float | None:
    return None if not q["ci95"] else (q["ci95"][1] - q["ci95"][0]) / 2 / q["value"]


def _design_section(results: list[dict]) -> str:
    """Per phantom: the final fit's half-width of K_s, C_s, the design advice's scatter model and recommendation."""
    lines = ["Design advice for K_s, C_s (`identify/tissue_design.py`, target "
             f"{100 * results[0]['tissue_design']['target']:g} %):", "",
             "| phantom | half-width K_s / C_s (fit) | same, scatter model | per-trial sd K_s / C_s seen | "
             "recommended (fewest insertions reaching the target) | floor of 'more repeats' K_s / C_s |",
             "|---|---|---|---|---|---|"]
    for r in results:
        d = r.get("tissue_design")
        if not d:
            continue
        cur = d["current"]
        rec = d["options"][d["recommended"]] if d["recommended"] is not None else None
        rtxt = "none within the search" if rec is None else (
            f"{rec['label']}, {max(rec['repeats'])} repeats ({rec['n_insertions']} insertions): "
            f"{100 * rec['rel_half_width'][0]:.1f} / {100 * rec['rel_half_width'][1]:.1f} %")
        fl = d["options"][0]["floor_rel_half_width"]
        fh = ["-" if h is None else f"{100 * h:.1f}" for h in cur["fit_rel_half_width"]]
        lines.append(f"| {r['name']} | {fh[0]} / {fh[1]} % | "
                     f"{100 * cur['model_rel_half_width'][0]:.1f} / {100 * cur['model_rel_half_width'][1]:.1f} % | "
                     f"{100 * d['trial_sd'][0]:.1f} / {100 * d['trial_sd'][1]:.1f} % | {rtxt} | "
                     f"{100 * fl[0]:.1f} / {100 * fl[1]:.1f} % |")
    return "\n".join(lines)


def _design_check(results: list[dict]) -> str:
    """Predicted (from the default protocol's fit) against achieved (dense fit) half-widths."""
    lines = ["Design prediction (from the default protocol's fit) against the dense protocol's fit:", "",
             "| phantom | K_s half-width predicted / achieved | C_s half-width predicted / achieved | "
             "K_s err (dense) | C_s err (dense) |", "|---|---|---|---|---|"]
    ratios = []
    for r in results:
        d, dn = r.get("tissue_design"), r.get("dense")
        if not d or not dn or not d.get("predicted"):
            continue
        pred = d["predicted"][0]["rel_half_width"]
        p = {q["parameter"]: q for q in dn["parameters"]}
        ach = [_hw(p["K_s"]), _hw(p["C_s"])]
        ratios += [a / b for a, b in zip(ach, pred) if a and b]
        lines.append(f"| {r['name']} | {100 * pred[0]:.1f} / {100 * ach[0]:.1f} % | {100 * pred[1]:.1f} / "
                     f"{100 * ach[1]:.1f} % | {100 * (p['K_s']['value'] / p['K_s']['truth'] - 1):+.1f} % | "
                     f"{100 * (p['C_s']['value'] / p['C_s']['truth'] - 1):+.1f} % |")
    if ratios:
        lines += ["", f"achieved / predicted half-width: median {float(np.median(ratios)):.2f}, range "
                  f"{min(ratios):.2f}-{max(ratios):.2f} over {len(ratios)} (parameter, phantom) pairs"]
    return "\n".join(lines)


def _tables(results: list[dict]) -> str:
    """The two tables and the target lines as Markdown."""
    names = [p["parameter"] for p in results[0]["parameters"]]
    lines = ["| parameter | identified in | median abs error | max abs error | not identifiable | "
             "95 % interval covers truth |", "|---|---|---|---|---|---|"]
    for n in names:
        recs = [next(p for p in r["parameters"] if p["parameter"] == n) for r in results]
        errs = [abs(p["value"] / p["truth"] - 1) for p in recs if p["identifiable"] and p["value"] is not None]
        cis = [p for p in recs if p["ci95"] is not None and all(math.isfinite(c) or c in (math.inf, -math.inf)
                                                                 for c in p["ci95"])]
        cov = sum(1 for p in cis if p["ci95"][0] <= p["truth"] <= p["ci95"][1])
        lines.append(f"| {n} | {len(errs)}/{len(recs)} | "
                     + (f"{100 * float(np.median(errs)):.1f} % | {100 * max(errs):.1f} %" if errs else "- | -")
                     + f" | {sum(not p['identifiable'] for p in recs)} | {cov}/{len(cis)} |")
    lines += ["", "| phantom | K_s err | K_s 95 % interval / truth | K_s err of reference fit: law / measured forces | "
              "C_s err | C_s 95 % interval / truth | C_s err of reference fit: law / measured forces | "
              "C_s identifiable | worst held-out RMSE / spread: cutting law / measured forces | conditions over 1.5x "
              "(law) | time [s] |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:+.1f} %"

    def ci(q: dict) -> str:
        return "-" if not q["ci95"] else f"{q['ci95'][0] / q['truth']:.2f}-{q['ci95'][1] / q['truth']:.2f}"

    def refs(ref: dict, n: str, truth: float) -> str:
        if not ref:
            return "-"
        a = pct(ref[n] / truth - 1)
        return a + (f" / {pct(ref[n + '_forces'] / truth - 1)}" if n + "_forces" in ref else "")
    for r in results:
        p = {q["parameter"]: q for q in r["parameters"]}
        val = [c for c in r["conditions"] if c["role"] == "validation" and c["spread_mm"] and c["spread_mm"] > 0]
        ratios = [c["rmse_mm"] / c["spread_mm"] for c in val]
        rf = [c["rmse_measured_force_mm"] / c["spread_mm"] for c in val if c.get("rmse_measured_force_mm") is not None]
        over = [c["condition"] for c, q in zip(val, ratios) if q > 1.5]
        held = f"{max(ratios):.2f} / " + (f"{max(rf):.2f}" if rf else "-")
        ref = r.get("reference") or {}
        lines.append(f"| {r['name']} | {pct(p['K_s']['value'] / p['K_s']['truth'] - 1)} | {ci(p['K_s'])} | "
                     f"{refs(ref, 'K_s', p['K_s']['truth'])} | "
                     f"{pct(p['C_s']['value'] / p['C_s']['truth'] - 1)} | {ci(p['C_s'])} | "
                     f"{refs(ref, 'C_s', p['C_s']['truth'])} | "
                     f"{'yes' if p['C_s']['identifiable'] else 'no (flagged)'} | "
                     f"{held} | {', '.join(over) or '-'} | {r['seconds']:.0f} |")
    lines += ["", "Target: K_s and C_s within 5 % of the truth where the protocol identifies them to 5 % "
              "(here: reported identifiable with a 95 % interval of half-width <= 5 % of the value, "
              f"(hi - lo) / 2 <= {TARGET_REL['K_s']:.0%} x estimate):", ""]
    for n in ("K_s", "C_s"):
        recs = [next(q for q in r["parameters"] if q["parameter"] == n) for r in results]
        hit = [abs(q["value"] / q["truth"] - 1) <= TARGET_REL[n] for q in recs]
        narrow = [bool(q["identifiable"] and q["ci95"] and (q["ci95"][1] - q["ci95"][0]) / 2 <= TARGET_REL[n] * q["value"])
                  for q in recs]
        half = [100 * (q["ci95"][1] - q["ci95"][0]) / 2 / q["value"] for q in recs if q["ci95"]]
        lines.append(f"- {n}: within 5 % in {sum(hit)}/{len(recs)} phantoms overall; the protocol identifies it "
                     f"to 5 % in {sum(narrow)}/{len(recs)} (interval half-width median "
                     f"{float(np.median(half)):.1f} %, min {min(half):.1f} %), within 5 % there in "
                     f"{sum(h for h, w in zip(hit, narrow) if w)}/{sum(narrow)}")
        rf = [r["reference"] for r in results if r.get("reference") and n + "_forces" in r["reference"]]
        if rf:
            tr = [next(q for q in r["parameters"] if q["parameter"] == n)["truth"] for r in results
                  if r.get("reference") and n + "_forces" in r["reference"]]
            e_law = [abs(x[n] / t - 1) for x, t in zip(rf, tr)]
            e_f = [abs(x[n + "_forces"] / t - 1) for x, t in zip(rf, tr)]
            lines.append(f"  reference fit (upstream at truth, the rig's modes): median abs error "
                         f"{100 * float(np.median(e_law)):.1f} % with the cutting law, "
                         f"{100 * float(np.median(e_f)):.1f} % with the measured forces; within 5 % in "
                         f"{sum(e <= 0.05 for e in e_law)}/{len(rf)} and {sum(e <= 0.05 for e in e_f)}/{len(rf)}")
    for key, label in (("rmse_mm", "cutting law (the prediction)"), ("rmse_measured_force_mm", "measured forces")):
        worst = [max((c[key] / c["spread_mm"] for c in r["conditions"] if c["role"] == "validation"
                      and c["spread_mm"] and c.get(key) is not None), default=None) for r in results]
        worst = [w for w in worst if w is not None]
        if worst:
            lines.append(f"- held-out RMSE within 1.5x the repeat spread ({label}): "
                         f"{sum(w <= 1.5 for w in worst)}/{len(worst)} phantoms (worst ratio {max(worst):.2f})")
    refs_ = [r for r in results if r.get("reference")]
    if refs_:
        for n in ("K_s", "C_s"):
            key = n + "_forces" if all(n + "_forces" in r["reference"] for r in refs_) else n
            d = [abs(next(q for q in r["parameters"] if q["parameter"] == n)["value"] / r["reference"][key] - 1)
                 for r in refs_]
            lines.append(f"\n{n}: pipeline vs reference fit ({'measured forces' if key != n else 'cutting law'}): "
                         f"median {100 * float(np.median(d)):.1f} %, max {100 * max(d):.1f} % (what the "
                         "identification chain adds to the sampling error)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--seed", type=int, default=2026, help="seed of the phantom draw")
    ap.add_argument("--data-seed", type=int, default=1,
                    help="base seed of the synthetic records (phantom k uses 1000 x base + k: independent "
                         "per-trial scatter in every phantom)")
    ap.add_argument("--only", default=None, help="comma-separated phantom numbers (1-based) to run, e.g. 1,6")
    ap.add_argument("--no-reference", action="store_true",
                    help="skip the reference fit (upstream at truth, the rig's modes; ~20 s per phantom)")
    ap.add_argument("--json", default=None, help="write every result here")
    ap.add_argument("--from-json", default=None, help="only print the tables of a --json file written before")
    ap.add_argument("--dense", action="store_true",
                    help="also run every phantom with the dense calibration protocol (--dense-velocities x "
                         "--dense-repeats) and check the default fit's design prediction for it")
    ap.add_argument("--dense-velocities", default="5,10,15,20,25,30,35,40,45,50",
                    help="calibration velocities of the dense protocol [mm/s]")
    ap.add_argument("--dense-repeats", type=int, default=10, help="repeats per velocity of the dense protocol")
    ap.add_argument("--law", action="store_true",
                    help="use the cutting stage's law for every condition (no per-insertion measured force)")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    if args.from_json:
        print(summarize(json.loads(Path(args.from_json).read_text())))
        return 0
    fam = phantom_family(args.n, seed=args.seed)
    pick = [int(x) - 1 for x in args.only.split(",")] if args.only else list(range(len(fam)))
    results = []
    t0 = time.perf_counter()
    dv = tuple(float(v) for v in args.dense_velocities.split(","))
    dense = [dict(label="dense", velocities_mm_s=list(dv), repeats=args.dense_repeats)] if args.dense else []
    for k in pick:
        truth = fam[k]
        r = recover_phantom(truth, seed=1000 * args.data_seed + k, reference=not args.no_reference,
                           insertion_forces=not args.law, design_protocols=dense)
        if args.dense:
            r["dense"] = recover_phantom(truth, seed=1000 * args.data_seed + k, insertion_forces=not args.law,
                                         insertions=dense_insertions(truth["protocol"], dv, args.dense_repeats),
                                         calibration_velocities_mm_s=dv, advise=False)   # advice unused
            r["seconds_dense"] = r["dense"]["seconds"]
        results.append(r)
        p = {q["parameter"]: q for q in r["parameters"]}
        print(f"[{k + 1}/{len(fam)}] {r['name']}: K_s {100 * (p['K_s']['value'] / p['K_s']['truth'] - 1):+.1f} %, "
              f"C_s {100 * (p['C_s']['value'] / p['C_s']['truth'] - 1):+.1f} % ({r['seconds']:.0f} s)"
              + (f"; dense: K_s {100 * (r['dense']['parameters'][0]['value'] / p['K_s']['truth'] - 1):+.1f} %, "
                 f"C_s {100 * (r['dense']['parameters'][1]['value'] / p['C_s']['truth'] - 1):+.1f} % "
                 f"({r['seconds_dense']:.0f} s)" if r.get("dense") else ""), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1, default=float))
    print()
    print(f"recovery benchmark: {len(pick)} phantoms (family seed {args.seed}, data seed {args.data_seed}), "
          f"{time.perf_counter() - t0:.0f} s")
    print(summarize(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
