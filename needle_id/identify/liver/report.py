"""Markdown summary and report, and writing of the result folder."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from ...errors import ParameterError
from ...io import atomic_output_dir, provenance, write_json
from .force_diagnosis import force_diagnosis_markdown
from .settings import QUANTITIES, LiverSettings

if TYPE_CHECKING:  # pragma: no cover
    from .summary import LiverAnalysis


__all__: list[str] = []          # helpers of the package's other modules only


def _f(x: Any, d: int = 3) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "-"
    return "-" if not math.isfinite(x) else f"{x:.{d}g}"


def _summary_md(a: LiverAnalysis) -> str:
    s = a.summary_long()
    out = [("| quantity | unit | liver 1: median [q25, q75] | liver 2: median [q25, q75] | "
           "all: median [q25, q75] |"), "|---|---|---|---|---|"]
    for q, (unit, text) in QUANTITIES.items():
        cells = []
        for g in ("liver 1", "liver 2", "all"):
            r = s[(s.quantity == q) & (s.group == g)].iloc[0]
            cells.append(f"{_f(r['median'])} [{_f(r['q25'])}, {_f(r['q75'])}] (n={r['n']})")
        out.append(f"| {q} | {unit} | " + " | ".join(cells) + " |")
    out += ["", "| parameter | value | note |", "|---|---|---|"]
    out += [f"| {p.name} | not identifiable | {p.note} |" for p in a.not_identifiable]
    return "\n".join(out) + "\n"


def _report_md(a: LiverAnalysis) -> str:
    df = a._trials
    ok = df[df["status"] == "ok"]
    pu = a._punctures
    n = ok["n_punctures"].astype(int) if len(ok) else pd.Series(dtype=int)
    counts = n.value_counts().sort_index()
    sls_better = int((ok["sls_rmse_N"] < ok["kv_rmse_N"]).sum()) if len(ok) else 0
    lines = [
        "# Ex-vivo human liver (de Jong & Dankelman 2017): friction, cutting, punctures, relaxation",
        "",
        (f"Dataset `{a.root}`: {len(df)} sampled trials, {len(ok)} analysed, {len(df) - len(ok)} failed; "
        f"runtime {a.runtime_s:.1f} s. Methods: module docstring of `needle_id.identify.liver`."),
        "",
        "## Summary (median and interquartile range per liver)", "", _summary_md(a),
        "## Findings", "",
        (f"- Friction per unit length at 5 mm/s (slope of -F = f0 + qL over the steady retraction): "
        f"median {_f(ok['friction_N_per_m'].median())} N/m, range {_f(ok['friction_N_per_m'].min())}"
        f"-{_f(ok['friction_N_per_m'].max())} N/m. Only this level q = F_C + sigma_2|v| is identifiable "
        "(one speed); Coulomb and viscous parts are not."),
        (f"- The retraction line does not pass through zero: it extrapolates to -f0 (median "
        f"{_f(-ok['friction_offset_N'].median())} N) at L = 0, and a force of median "
        f"{_f(ok['post_retraction_force_N'].median())} N remains after the needle is out (tissue drag "
        "at the entry or sensor hysteresis). This part does not scale with the inserted length, so it "
        "is kept out of q; the through-origin estimate median(-F/L) is therefore higher (median "
        f"{_f(ok['friction_origin_N_per_m'].median())} N/m)."),
        (f"- Punctures: {len(pu)} in total; per trial {dict(counts.items())} "
        f"(count: trials); {int((n >= 1).sum())}/{len(ok)} trials have at least one. Drop sizes: "
        f"median {_f(pu['drop_N'].median()) if len(pu) else '-'} N, "
        f"max {_f(pu['drop_N'].max()) if len(pu) else '-'} N."),
        (f"- Cutting force trend with depth (insertion minus qL vs L): median "
        f"{_f(ok['cutting_trend_N_per_m'].median())} N/m -- a non-zero trend means friction while "
        "inserting differs from friction while retracting (or the cutting force changes with depth)."),
        (f"- Relaxation: SLS RMSE below Kelvin-Voigt in {sls_better}/{len(ok)} trials (Kelvin-Voigt is a "
        f"constant during a hold and cannot relax); median RMSE ratio KV/SLS "
        f"{_f(ok['kv_over_sls_rmse'].median())}; the 2-term Prony fit is better still (median RMSE "
        f"{_f(ok['prony2_rmse_N'].median())} N vs SLS {_f(ok['sls_rmse_N'].median())} N)."),
        (f"- Hold force steps (sudden slips, fitted as Heaviside steps): "
        f"{int((ok['n_hold_steps'] > 0).sum())}/{len(ok)} trials, {int(ok['n_hold_steps'].sum())} in total."),
        ("- V_l and m of the fracture model: **not identifiable** (one velocity). K_I0: not given; "
        "only K_I0/sqrt(E') at 5 mm/s assuming V << V_l, w_c = 1.26 mm and alpha = 20 deg."),
        "",
    ]
    lines += force_diagnosis_markdown(ok)
    fails = df[df["status"] != "ok"]
    if len(fails):
        lines += ["## Failed trials", "", "| trial | reason |", "|---|---|"]
        lines += [f"| {k} | {str(r['reason']).replace('|', '/')} |" for k, r in fails.iterrows()]
        lines.append("")
    lines += ["## Files", "", ("- `trials.csv` (per trial), `punctures.csv` (per puncture), "
              "`summary.csv` (per liver and all), `summary.md`, `parameters.json` (with provenance)"),
              "- `summary_boxplots.png`, `punctures.png`, `example_trial.png`", ""]
    return "\n".join(lines)



def _write(a: LiverAnalysis, out: Path, trials: list[Any]) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    inputs = [p for tr in trials for p in (tr.force_path, tr.displacement_path,
                                           tr.metadata.json_path if tr.metadata else None)
              if p is not None and Path(p).is_file()]
    with atomic_output_dir(out) as tmp:
        a._trials.to_csv(tmp / "trials.csv")
        a._punctures.to_csv(tmp / "punctures.csv", index=False)
        both = pd.concat([a.summary("liver"), a.summary(None)])
        both.to_csv(tmp / "summary.csv")
        a.summary_long().to_csv(tmp / "summary_long.csv", index=False)
        (tmp / "summary.md").write_text("# Liver summary (median [q25, q75])\n\n" + _summary_md(a))
        plots = {}
        for kind, fname in (("summary", "summary_boxplots.png"), ("punctures", "punctures.png"),
                            ("example", "example_trial.png")):
            try:
                fig = a.plot(kind)
            except ParameterError:
                continue
            fig.savefig(tmp / fname, dpi=110)
            plt.close(fig)
            plots[kind] = fname
        (tmp / "report.md").write_text(_report_md(a))
        ok = a._trials[a._trials["status"] == "ok"]
        doc = {
            "schema": "needle-id liver analysis v1",
            "dataset": "de Jong & Dankelman 2017, ex-vivo human liver, 18G trocar (DOI 10.1016/j.dib.2017.01.018)",
            "settings": _settings_dict(a.settings),
            "assumptions": {"cutting_width_m": a.settings.cutting_width_m,
                            "tip_angle_deg": a.settings.tip_angle_deg,
                            "K_I0": "apparent K_I0/sqrt(E') at 5 mm/s, V << V_l, E unknown",
                            "friction": "q = F_C + sigma_2 |v| at 5 mm/s only; same in both directions"},
            "not_identifiable": {p.name: p.to_dict() for p in a.not_identifiable},
            "summary": a.summary_long().to_dict(orient="records"),
            "trials": {"n": len(a._trials), "ok": len(ok),
                       "failed": {k: r["reason"] for k, r in a._trials.iterrows() if r["status"] != "ok"}},
            "plots": plots,
            "provenance": provenance(inputs),
        }
        write_json(tmp / "parameters.json", doc)


def _settings_dict(cfg: LiverSettings) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(cfg)
