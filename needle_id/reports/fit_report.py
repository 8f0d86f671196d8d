"""The report of ``needle-id fit``: params.json, Tables I/III/IV (CSV, Markdown, LaTeX),
report.md and a self-contained report.html, provenance.json, figures/.

A plain function of the stage outcomes (typed results of
:mod:`needle_id.pipeline.stage_results`); it never recomputes anything.  The
report is written into a folder given by the caller (see
:func:`needle_id.pipeline.fit.run_fit` for where a run's report goes).
"""

from __future__ import annotations

import base64
import html
import math
import shutil
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from ..io.atomic import write_json
from ..io.provenance import provenance
from .formats import format_value, to_latex, to_markdown
from .tables import table1

__all__ = ["write_fit_report", "parameter_records", "table1_entry", "ci95"]

_SHORT = {"stiffness_Ks_N_m2": ("K_s", "N/m^2"), "damping_Cs_Ns_m2": ("C_s", "N s/m^2"),
          "K_I0_Pa_sqrt_m": ("K_I0", "Pa sqrt(m)")}


def _res(outcomes: Mapping[str, Any], name: str) -> Any:
    o = outcomes.get(name)
    return o.result if o is not None and o.status in ("done", "cached") else None


def ci95(interval: Any) -> list[float] | None:
    """A 95 % interval as ``[lo, hi]``, or ``None`` when either end is missing or not finite."""
    if interval is None:
        return None
    lo, hi = interval
    ok = all(isinstance(v, (int, float)) and math.isfinite(v) for v in (lo, hi))
    return [float(lo), float(hi)] if ok else None


def _interval_text(ci: Any) -> str:
    """A 95 % interval for the tables: ``[lo, hi]``, ``> lo`` / ``< hi`` when one end is open."""
    if not ci or all(c is None for c in ci):
        return ""
    lo, hi = ci
    if hi is None:
        return f"> {lo:.4g}"
    if lo is None:
        return f"< {hi:.4g}"
    return f"[{lo:.4g}, {hi:.4g}]"


def parameter_records(outcomes: Mapping[str, Any]) -> list[dict]:
    """Every identified parameter: value, stderr, interval, unit and how it was obtained."""
    recs: list[dict] = []
    cu = _res(outcomes, "cutting")
    fr = _res(outcomes, "friction")
    if fr:
        tab = fr.table["parameters"]
        units = {"coulomb_N_m": "N/m", "static_N_m": "N/m", "stribeck_velocity_m_s": "m/s",
                 "viscous_Ns_m2": "N s/m^2", "bristle_stiffness_N_m2": "N/m^2", "bristle_damping_Ns_m2": "N s/m^2"}
        between = getattr(cu, "friction_between_trials", None) if cu else None
        if between:
            from ..identify.trial_friction import ONE_TRIAL_NOTE, friction_interval_sd
        for k, v in vars(fr.lugre).items():
            t = tab.get(k, {})
            se, ci, note = t.get("stderr"), ci95(t.get("ci95")), t.get("note", "") or ""
            if between and t.get("identifiable", True) and k in ("coulomb_N_m", "static_N_m", "viscous_Ns_m2"):
                # the friction test's noise error, widened by the trial-to-trial scatter and the
                # disagreement with the cutting trials' own friction (docs/identification.md)
                ct = tab.get("coulomb_N_m", {})
                sd = friction_interval_sd(v, se, between, k,
                                          coulomb=(fr.lugre.coulomb_N_m, ct.get("stderr")))
                if sd is not None and (se is None or sd > se):
                    se, ci = sd, [v - 1.96 * sd, v + 1.96 * sd]
                    kept = [x for x in note.split("; ") if x and x != ONE_TRIAL_NOTE]
                    note = "; ".join(kept + [f"standard error and interval include the trial-to-trial "
                                             f"friction scatter of the {int(between['n'])} cutting trials"])
            recs.append(dict(parameter=k, value=v, stderr=se, ci95=ci, unit=units.get(k, ""),
                             identifiable=t.get("identifiable", True), note=note,
                             obtained="LuGre fit of the friction experiment (whole record, bristle ODE)"))
    if cu:
        ffr = _res(outcomes, "final-fit")
        design = ((getattr(ffr, "extra", None) or {}).get("design") or {}) if ffr else {}
        weak = set(design.get("weak") or ())
        corr = (design.get("current") or {}).get("corr_V_l_m")
        for k, e in cu.estimates.items():
            note = e.get("note", "") or ""
            if {"limiting_crack_speed_m_s": "V_l", "crack_exponent_m": "m"}.get(k) in weak:
                note = "; ".join(x for x in (note, "weakly determined by the cutting velocities"
                                             + (f" (corr(V_l, m) = {corr:.2f})" if corr is not None else "")
                                             + ": see the experiment-design advice") if x)
            ci = e.get("ci95")
            ci = None if not ci or all(c is None for c in ci) else [ci[0], ci[1]]
            recs.append(dict(parameter=k, value=e["value"], stderr=e["stderr"], ci95=ci,
                             unit={"K_I0_Pa_sqrt_m": "Pa sqrt(m)", "limiting_crack_speed_m_s": "m/s"}.get(k, "-"),
                             identifiable=e["identifiable"], note=note,
                             obtained="fracture model (20)-(22) fitted to the axial cutting force per velocity"))
        recs.append(dict(parameter="youngs_modulus_Pa", value=cu.E_Pa, stderr=None, ci95=None, unit="Pa",
                         identifiable=True, obtained=f"from the {cu.E_source}"))
    ff = _res(outcomes, "final-fit")
    if ff:
        for k, v in ff.values.items():
            short, unit = _SHORT[k]
            rows = {r["field"]: r for r in ff.fit["parameters"]}
            r = rows.get(k, {})
            recs.append(dict(parameter=k, value=v, stderr=ff.stderr.get(k), ci95=ci95(ff.intervals.get(k)),
                             unit=unit, identifiable=bool(r.get("identifiable", True)), note=r.get("note", ""),
                             on_bound=bool(r.get("on_bound", False)), start=r.get("start"),
                             bounds=[r.get("lower_bound"), r.get("upper_bound")],
                             obtained=("nonlinear least squares through the simulator on "
                                       + ", ".join(ff.calibration_conditions)
                                       + "; start from a log-grid scan of the calibration residuals, bounds the "
                                       "scanned box; 95 % interval trial-clustered (repeat scatter) with the "
                                       "cutting-fit covariance propagated (docs/identification.md)")))
    return recs


def table1_entry(name: str, outcomes: Mapping[str, Any]) -> dict:
    """One Table I row (cutting, E, K_s, C_s, RMSE) from the stage outcomes."""
    cu, ff, val = _res(outcomes, "cutting"), _res(outcomes, "final-fit"), _res(outcomes, "validation")
    e: dict[str, Any] = {"tissue": name}
    if cu:
        for key, out in (("limiting_crack_speed_m_s", "V_l_m_s"), ("K_I0_Pa_sqrt_m", "K_I0_Pa_sqrt_m"),
                         ("crack_exponent_m", "m")):
            est = cu.estimates.get(key, {})
            e[out] = est.get("value") if est.get("identifiable") else "not identifiable"
        e["cutting_rmse_N"], e["E_Pa"] = cu.rmse_N, cu.E_Pa
    if ff:
        e["K_s_N_m2"] = ff.values.get("stiffness_Ks_N_m2")
        e["C_s_Ns_m2"] = ff.values.get("damping_Cs_Ns_m2")
        e["deflection_rmse_m"] = ff.fit["rmse_m"]
    if val:
        e["validation_rmse_m"] = 1e-3 * val.validation_rmse_mm if val.validation_rmse_mm is not None else None
    return e


def _write_table(out: Path, stem: str, df: pd.DataFrame, caption: str) -> None:
    df.to_csv(out / f"{stem}.csv", index=False)
    (out / f"{stem}.md").write_text(to_markdown(df))
    (out / f"{stem}.tex").write_text(to_latex(df, caption=caption, label=f"tab:{stem}"))


def _img(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


def _float_html(v: float) -> str:
    return format_value(float(v))


def write_fit_report(out_root: Path, dataset: Any, cfg: Any, outcomes: Mapping[str, Any],
                     run_seconds: float, *, stages_dir: Path | None = None,
                     warnings: tuple[str, ...] = ()) -> dict[str, Path]:
    """Write the report files into the folder ``out_root`` and return their paths.

    ``stages_dir`` (default ``out_root/stages``) holds the stage folders the figures
    are copied from into ``out_root/figures``, so a report stays complete when later
    runs replace stage folders.  ``warnings`` are listed in the report (inputs that
    dropped out, failed stages).
    """
    tmp = Path(out_root)
    stages = Path(stages_dir) if stages_dir is not None else tmp / "stages"
    tmp.mkdir(parents=True, exist_ok=True)
    recs = parameter_records(outcomes)
    t1 = table1([table1_entry(dataset.name, outcomes)])
    _write_table(tmp, "table1", t1, f"Identified model parameters of {dataset.name} (cf. paper Table I)")
    val = _res(outcomes, "validation")
    t3 = pd.DataFrame(val.table3) if val else pd.DataFrame()
    t4 = pd.DataFrame(val.table4) if val else pd.DataFrame()
    bf = pd.DataFrame(val.base_forces) if val else pd.DataFrame()
    _write_table(tmp, "table3", t3, "Measured and simulated tip deflection per condition (cf. Table III)")
    _write_table(tmp, "table4", t4, "Kinematic bicycle model per condition beside the dynamic model (cf. Table IV)")
    status = pd.DataFrame([dict(stage=o.name, status=o.status, seconds=round(o.seconds, 2),
                                message=o.message.splitlines()[0] if o.message else "")
                           for o in outcomes.values()])
    inputs = sorted({str(p) for p in dataset.root.rglob("*") if p.is_file() and p.name != "truth.toml"})
    prov = provenance(inputs)
    prov.update(pipeline=cfg.as_settings(), pipeline_file=cfg.source, run_seconds=run_seconds,
                stage_seconds={o.name: o.seconds for o in outcomes.values()})
    write_json(tmp / "provenance.json", prov)
    ff = _res(outcomes, "final-fit")
    cu = _res(outcomes, "cutting")
    write_json(tmp / "params.json", dict(dataset=dataset.name, pipeline=cfg.name, parameters=recs,
                                         table1=table1_entry(dataset.name, outcomes),
                                         cutting=None if cu is None else dict(rmse_N=cu.rmse_N,
                                                                              E_source=cu.E_source),
                                         final_fit=None if ff is None else dict(
                                             rmse_m=ff.fit["rmse_m"], n_calls=ff.fit["n_calls"],
                                             fit_time_s=ff.fit["fit_time_s"], multistart=ff.fit["multistart"],
                                             correlation=ff.fit["correlation"], guard=ff.fit["guard"],
                                             dropped=ff.dropped),
                                         validation=None if val is None else dict(
                                             validation_rmse_mm=val.validation_rmse_mm),
                                         warnings=list(warnings),
                                         stages={o.name: o.status for o in outcomes.values()}))
    figs: list[tuple[str, Path]] = []
    for title, rel in (("Deflection per condition (cf. Figs. 5-7)", "validation/deflection_conditions.png"),
                       ("Base forces and torque (cf. Fig. 8a)", "validation/base_forces.png"),
                       ("Friction-velocity map", "friction/report/friction_velocity_map.png"),
                       ("Cutting force against velocity (cf. Fig. 4)", "cutting/report/cutting_force_vs_velocity.png")):
        p = stages / rel
        if p.exists():
            figs.append((title, p))
    for p in sorted((stages / "relaxation" / "report").glob("*.png"))[:3]:
        figs.append((f"Relaxation: {p.stem}", p))
    (tmp / "figures").mkdir(exist_ok=True)
    copied: list[tuple[str, Path]] = []
    for t, p in figs:
        dst = tmp / "figures" / f"{p.relative_to(stages).parts[0]}-{p.name}"
        shutil.copyfile(p, dst)
        copied.append((t, dst))
    md = [f"# needle-id report: {dataset.name}", "",
          f"Pipeline `{cfg.name}` ({cfg.source}); needle-id {prov['package_version']}, "
          f"git {prov['git_commit'] or 'unknown'}; total run time {run_seconds:.1f} s.", "",
          cfg.description, ""]
    if warnings:
        md += ["## Warnings", ""] + [f"- {w}" for w in warnings] + [""]
    if ff:
        fit = ff.fit
        md += ["## Final fit", "",
               f"Calibration conditions: {', '.join(ff.calibration_conditions)}. RMSE {1e3 * fit['rmse_m']:.3f} mm "
               f"over {fit['n_points']} points; {fit['n_calls']} simulator calls in {fit['fit_time_s']:.1f} s"
               + (f" ({ff.extra['n_calls_stage']} in the whole stage: start scan, every fit, intervals)"
                  if (getattr(ff, "extra", None) or {}).get("n_calls_stage") else "") + "; "
               f"convergence guard: max change {1e3 * fit['guard']['max_change_m']:.4f} mm at half step "
               f"({'converged' if fit['guard']['converged'] else 'NOT converged'}).", "",
               to_markdown(pd.DataFrame(fit["parameters"])[[c for c in (
                   "parameter", "value", "stderr", "ci95_low", "ci95_high", "unit", "identifiable", "start",
                   "lower_bound", "upper_bound", "note") if c in fit["parameters"][0]]]),
               f"95 % intervals: {fit.get('interval_method', '')}. Start: {fit.get('start_rule', '')}.", "",
               *(["Experiment design (Fisher information of the cutting protocol):", ""]
                 + [f"- {a}" for a in (getattr(ff, "extra", None) or {}).get("design_advice", [])] + [""]
                 if (getattr(ff, "extra", None) or {}).get("design_advice") else []),
               *(["Experiment design for the final fit (its own sandwich: per-trial scatter of the repeats, "
                  "the measured forces' error; `identify/tissue_design.py`):", ""]
                 + [f"- {a}" for a in (getattr(ff, "extra", None) or {}).get("tissue_design_advice", [])] + [""]
                 if (getattr(ff, "extra", None) or {}).get("tissue_design_advice") else []),
               "Multi-start optima:", "", to_markdown(pd.DataFrame(fit["multistart"])), ""]
    if val and val.validation_rmse_mm is not None:
        md += [f"Validation RMSE (RMS over the insertions not used for calibration of each condition's "
               f"RMSE): {val.validation_rmse_mm:.3f} mm. Per-condition RMSEs are in Table III.", ""]
        hm = [r for r in getattr(val, "heldout_measured_force", []) if r.get("rmse_measured_force_mm") is not None]
        if hm:      # issue 9: the same held-out conditions with each one's own measured cutting force
            rms = lambda k: float(np.sqrt(np.mean([r[k] ** 2 for r in hm])))  # noqa: E731
            md += [f"Held-out RMSE with each condition's own measured cutting force (tests the tissue model "
                   f"without the cutting law's trial scatter): {rms('rmse_measured_force_mm'):.3f} mm over "
                   f"{len(hm)} condition(s); with the cutting law (the prediction, Table III) "
                   f"{rms('rmse_law_mm'):.3f} mm over the same. Per condition: "
                   "stages/validation/heldout_measured_force.csv.", ""]
    diag = stages.parent / "diagnosis" / "diagnosis.md"
    if diag.exists():
        when = datetime.fromtimestamp(diag.stat().st_mtime, timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        md += [f"Sim-to-real diagnosis: [diagnosis/diagnosis.md](diagnosis/diagnosis.md) (written {when}; "
               "rerun `needle-id diagnose` after a new fit).", ""]
    else:
        md += [f"No sim-to-real diagnosis yet: `needle-id diagnose {getattr(dataset, 'root', dataset.name)} "
               f"--fit {stages.parent}` "
               "localises the misfit and tests the catalogue of unmodelled effects.", ""]
    md += ["## Table I (identified parameters)", "", to_markdown(t1),
           "## Table III (tip deflection per condition)", "", to_markdown(t3) if len(t3) else "not available\n",
           "## Table IV (kinematic bicycle model per condition)", "", to_markdown(t4) if len(t4) else "not available\n",
           "## Base forces (RMSE per condition, N and N m)", "", to_markdown(bf) if len(bf) else "not available\n",
           "## All parameters", "", to_markdown(pd.DataFrame([dict(r, ci95=_interval_text(r.get("ci95")))
                                                               for r in recs]).reindex(
               columns=["parameter", "value", "stderr", "ci95", "unit", "identifiable", "note", "obtained"]).fillna(
               {"note": ""})) if recs else "",
           "## Stages", "", to_markdown(status), "## Figures", ""]
    md += [f"### {t}\n\n![{t}](figures/{p.name})\n" for t, p in copied]
    (tmp / "report.md").write_text("\n".join(md) + "\n")
    body = [f"<h1>needle-id report: {html.escape(dataset.name)}</h1>",
            f"<p>Pipeline <code>{html.escape(cfg.name)}</code>; needle-id {prov['package_version']}; "
            f"run time {run_seconds:.1f} s.</p><p>{html.escape(cfg.description)}</p>"]
    if warnings:
        body += ["<h2>Warnings</h2><ul>"] + [f"<li>{html.escape(w)}</li>" for w in warnings] + ["</ul>"]
    if ff:
        body += ["<h2>Final fit</h2>",
                 pd.DataFrame(ff.fit["parameters"]).to_html(index=False, float_format=_float_html, na_rep="–"),
                 "<h3>Multi-start</h3>",
                 pd.DataFrame(ff.fit["multistart"]).to_html(index=False, float_format=_float_html, na_rep="–")]
    for title, df in (("Table I", t1), ("Table III", t3), ("Table IV", t4), ("Base forces", bf),
                      ("Stages", status)):
        body += [f"<h2>{title}</h2>", df.to_html(index=False, na_rep="–", float_format=_float_html)
                 if len(df) else "<p>not available</p>"]
    for t, p in copied:
        body += [f"<h3>{html.escape(t)}</h3>", f'<img src="{_img(p)}" style="max-width:100%">']
    (tmp / "report.html").write_text(
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>needle-id report</title>"
        "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;"
        "font-size:12px}td,th{border:1px solid #ccc;padding:2px 6px}</style></head><body>"
        + "\n".join(body) + "</body></html>\n")
    return {f.name: f for f in sorted(tmp.iterdir())}
