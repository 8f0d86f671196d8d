"""Write a diagnosis folder atomically: diagnosis.md, a self-contained diagnosis.html, diagnosis.json, figures."""

from __future__ import annotations

import base64
import html
from pathlib import Path

import numpy as np
import pandas as pd

from ..io import atomic_output_dir
from ..io.atomic import write_json
from ..reports import to_markdown
from .result import Diagnosis, catalogue_table

__all__ = ["write_diagnosis"]


def _mm(df: pd.DataFrame) -> pd.DataFrame:
    """Columns ending in _m -> mm (renamed ..._mm), for display only."""
    out = df.copy()
    for c in df.columns:
        if c.endswith("_m") and pd.api.types.is_numeric_dtype(df[c]):
            out[c[:-2] + "_mm"] = 1e3 * df[c]
            out = out.drop(columns=c)
    return out


def _figures(d: Diagnosis, folder: Path) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .howfar import overlay_figure

    figs: list[tuple[str, str]] = []
    rm = d.residual_map
    fig, ax = plt.subplots(figsize=(8, 3.8), constrained_layout=True)
    v = float(np.nanmax(np.abs(rm.to_numpy()))) * 1e3 if rm.size else 1.0
    im = ax.imshow(1e3 * rm.to_numpy().T, aspect="auto", cmap="RdBu_r", vmin=-v, vmax=v,
                   extent=(1e3 * rm.index.min(), 1e3 * (rm.index.max() + (rm.index[1] - rm.index[0] if len(rm) > 1 else 0.01)),
                           len(rm.columns) - 0.5, -0.5))
    ax.set_yticks(range(len(rm.columns)), list(rm.columns), fontsize=7)
    ax.set_xlabel("depth window [mm]")
    fig.colorbar(im, ax=ax, label="mean residual (measured - model) [mm]")
    ax.set_title("residual map (depth x condition)", fontsize=9)
    fig.savefig(folder / "residual_map.png", dpi=100)
    plt.close(fig)
    figs.append(("residual_map.png", "Residual map: mean residual per depth window and condition"))
    s = d.structure
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2), constrained_layout=True)
    axes[0].stem(1e3 * s.acf["lag_m"], s.acf["acf"])
    axes[0].axhspan(-s.acf["band"].iloc[0], s.acf["band"].iloc[0], color="C1", alpha=0.2, label="99 % whiteness band")
    axes[0].set_title("residual autocorrelation", fontsize=9)
    axes[0].set_xlabel("lag [mm]")
    axes[0].legend(fontsize=7)
    for ax, name in zip(axes[1:], ("depth", "bevel_sign")):
        cc = s.ccf[s.ccf["input"] == name]
        if len(cc):
            ax.stem(1e3 * cc["lag_m"], cc["ccf"])
            ax.axhspan(-cc["band"].iloc[0], cc["band"].iloc[0], color="C1", alpha=0.2)
        ax.set_title(f"cross-correlation with {name.replace('_', ' ')}", fontsize=9)
        ax.set_xlabel("lag [mm]")
    fig.savefig(folder / "residual_structure.png", dpi=100)
    plt.close(fig)
    figs.append(("residual_structure.png", "Residual autocorrelation and cross-correlation with the inputs"))
    if d.attribution is not None:
        for m in d.measurements:
            if d.attribution.base.per_condition[m.condition.name]["role"] != "validation":
                continue
            fig = overlay_figure(d.attribution, m)
            name = f"overlay_{m.condition.name}.png"
            fig.savefig(folder / name, dpi=100)
            plt.close(fig)
            figs.append((name, f"Held-out condition {m.condition.label}: measured, base and extended"))
    return figs


def _sections(d: Diagnosis) -> list[tuple[str, str, pd.DataFrame | None]]:
    """(title, text, table) in report order."""
    out: list[tuple[str, str, pd.DataFrame | None]] = []
    out.append(("Gap per condition against the noise floor",
                "noise floor = RMS repeat spread; a gap inside it is not a gap (mm)", _mm(d.gaps)))
    for k in ("role", "velocity", "depth_window", "after_rotation", "phase", "template"):
        out.append((f"Residuals by {k.replace('_', ' ')}", "mm", _mm(d.slices[k])))
    s = d.structure
    out.append(("Residual structure",
                f"whiteness: {'passes' if s.white else 'fails'} ({100 * s.fraction_outside:.0f} % of lags outside "
                f"the 99 % band); cross-correlation peaks: "
                + "; ".join(f"{k}: {v['ccf']:.2f} at lag {1e3 * v['lag_m']:.0f} mm (band {v['band']:.2f})"
                            for k, v in s.ccf_peak.items())
                + f"; bias vs velocity r = {s.velocity_correlation['r']:.2f}, p = {s.velocity_correlation['p']:.2g}",
                None))
    if len(d.forces):
        f = d.forces.groupby("stream")[["rmse", "bias", "noise_floor", "measured_range"]].mean().reset_index()
        out.append(("Base forces and torque (mean over conditions)", "SI (N, N m)", f))
        out.append(("Base forces per condition", "SI (N, N m)", d.forces))
    if len(d.submodels):
        out.append(("Sub-model fits of the earlier stages", "", d.submodels))
    if d.attribution is not None:
        a = d.attribution
        out.append(("Which effect: candidates refitted on calibration, scored on held-out insertions",
                    f"n_eff = {a.n_eff:.1f} effective independent calibration residuals; held-out noise floor "
                    f"{1e3 * a.noise_floor_m:.3f} mm; held-out gap beyond it {1e3 * a.heldout_gap_m:.3f} mm; "
                    f"best single: {a.best_single or 'none significant'}"
                    f"{'; the data cannot tell it apart from ' + ', '.join(a.tied) if a.tied else ''}; best pair: {a.best_pair or 'none'}",
                    d.to_pandas()))
        ok = [c for c in (a.base, *a.singles, *a.pairs) if c.status == "ok"]
        per = pd.DataFrame({c.name: {n: 1e3 * v["rmse_m"] for n, v in c.per_condition.items()} for c in ok})
        per.insert(0, "role", [a.base.per_condition[n]["role"] for n in per.index])
        out.append(("Per condition: RMSE of every candidate (mm)",
                    "what improved where; calibration conditions were fitted, validation ones predicted",
                    per.reset_index(names="condition")))
        if a.designs:
            rows = [dict(pair=f"{z.chosen} ~ {z.other}", condition=x.condition.label, origin=x.origin,
                         max_difference_mm=1e3 * x.max_difference_m, rms_difference_mm=1e3 * x.rms_difference_m,
                         rms_difference_noise_units=x.difference_noise_units,
                         noncentrality_held=x.noncentrality, white_neff_noncentrality=x.white_noncentrality,
                         noncentrality_refit=x.refit_noncentrality, noise=x.noise, stream=x.stream,
                         repeats_needed=x.repeats, repeats_held=x.repeats_held, recorded_z=x.recorded_z,
                         expected_z=x.expected_z)
                    for z in a.designs for x in z.scored[:5]]
            out.append(("Separating experiment for the tie",
                        "\n".join(f"- {z.sentence()}" for z in a.designs)
                        + "\n\nthe five best conditions of the menu per tied pair: the two fits' predicted difference, "
                          "its noncentrality per insertion against the repeats' noise in its direction with both fits "
                          "held (and against the white n_eff model) and once the wrong fit's K_s, C_s refit on the "
                          "new insertions, the insertions for the apart test to reach alpha with 80 % power (refit "
                          "and held), and for a recorded condition its recorded gain in the same units beside what "
                          "either fit as the truth gives (docs/diagnosis.md, \"The separating experiment of a tie\")",
                        pd.DataFrame(rows)))
        notes = [f"{c.name}: {k}: {v}" for c in (*a.singles, *a.pairs) for k, v in c.identifiability.items()]
        if notes:
            out.append(("Identifiability", "\n".join(f"- {n}" for n in notes), None))
    if d.howfar is not None:
        h = d.howfar
        out.append(("How far: held-out gap before and after",
                    f"single = {h.attrs.get('single')}" + ("" if h.attrs.get("single_accepted") else
                                                           " (best ranked, not significant)")
                    + f"; pair = {h.attrs.get('pair')}; closed % = share of the gap beyond the noise floor",
                    _mm(h)))
    out.append(("Catalogue", "implemented effects are fitted; pending ones need kernel support", catalogue_table()))
    return out


def _html_table(df: pd.DataFrame) -> str:
    return df.to_html(index=False, float_format=lambda x: f"{x:.4g}", border=0, classes="t", na_rep="")


def write_diagnosis(d: Diagnosis, out: str | Path) -> dict[str, Path]:
    """Write ``out/diagnosis.{md,html,json}`` and ``out/figures/*.png`` atomically; returns the paths."""
    out = Path(out)
    with atomic_output_dir(out) as tmp:
        (tmp / "figures").mkdir()
        figs = _figures(d, tmp / "figures")
        secs = _sections(d)
        md = [f"# Sim-to-real gap diagnosis: {d.dataset}", "", d.summary, ""]
        if d.messages:
            md += ["## Messages", ""] + [f"- {m.splitlines()[0]}" for m in d.messages] + [""]
        for title, text, table in secs:
            md += [f"## {title}", "", text, ""] + ([to_markdown(table), ""] if table is not None else [])
        md += ["## Figures", ""] + [f"![{cap}](figures/{f})" for f, cap in figs] + [""]
        md += [f"Fit: `{d.fit_dir}`; {d.n_calls} simulator calls; {d.seconds:.1f} s.", ""]
        (tmp / "diagnosis.md").write_text("\n".join(md))
        body = [f"<h1>Sim-to-real gap diagnosis: {html.escape(d.dataset)}</h1>", f"<p class='s'>{html.escape(d.summary)}</p>"]
        if d.messages:
            body.append("<h2>Messages</h2><ul>" + "".join(f"<li>{html.escape(m.splitlines()[0])}</li>"
                                                          for m in d.messages) + "</ul>")
        for title, text, table in secs:
            body.append(f"<h2>{html.escape(title)}</h2><p>{html.escape(text).replace(chr(10), '<br>')}</p>")
            if table is not None:
                body.append(_html_table(table))
        body.append("<h2>Figures</h2>")
        for f, cap in figs:
            b64 = base64.b64encode((tmp / "figures" / f).read_bytes()).decode()
            body.append(f"<figure><img src='data:image/png;base64,{b64}' alt='{html.escape(cap)}'>"
                        f"<figcaption>{html.escape(cap)}</figcaption></figure>")
        body.append(f"<p>Fit: {html.escape(str(d.fit_dir))}; {d.n_calls} simulator calls; {d.seconds:.1f} s.</p>")
        css = ("body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
               "table.t{border-collapse:collapse;font-size:12px}table.t td,table.t th{padding:2px 6px;"
               "border-bottom:1px solid #ddd}p.s{background:#f4f4f4;padding:.8em}img{max-width:100%}")
        (tmp / "diagnosis.html").write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>diagnosis "
                                            f"{html.escape(d.dataset)}</title><style>{css}</style></head><body>"
                                            + "\n".join(body) + "</body></html>")
        write_json(tmp / "diagnosis.json", d.to_dict())
    return dict(md=out / "diagnosis.md", html=out / "diagnosis.html", json=out / "diagnosis.json",
                figures=out / "figures")
