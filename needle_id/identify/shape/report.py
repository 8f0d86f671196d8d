"""Write the shape check (JSON record, markdown summary, two figures) atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...io.atomic import atomic_output_dir, write_json
from .analysis import ShapeCheck

__all__ = ["write_shape_report", "markdown"]


def _mm(v: float | None) -> str:
    return "open" if v is None else f"{1e3 * v:.3f}"


def markdown(check: ShapeCheck) -> str:
    """The markdown summary of ``check``."""
    s = check.summary()
    b = s["base_fit"]
    lo, hi = check.ks_interval
    iv = f"[{'open' if lo is None else f'{lo:.3g}'}, {'open' if hi is None else f'{hi:.3g}'}] N/m^2"
    lines = [
        "# Shape check: AMIRo stepped insertions (stereo-camera centrelines, insertion 1)", "",
        "Chord-frame deviation of the model's settled needle shape from the camera curves, "
        "four stops fitted jointly (see needle_id.identify.shape).", "",
        *(["**Not backed as phantom properties:**", *[f"- {c}" for c in check.caveats()], ""] if check.caveats()
          else ["No objection found to reading K_s and F_c as phantom properties (within the assumptions below).", ""]),
        f"- model: needle {1e3 * check.model.length_m:g} mm, "
        + (f"entry guide {1e3 * check.model.guide_length_m:g} mm" if check.model.guide_length_m > 0
           else "no entry guide (clamped at the carrier only)")
        + f", C_s {check.model.damping_Cs_Ns_m2:.3g} Ns/m^2 and {1e3 * check.model.speed_m_s:g} mm/s assumed",
        f"- straight-needle null RMS: {1e3 * check.null_rms_m:.3f} mm",
        f"- camera accuracy (out-of-plane RMS): {1e3 * check.camera_sigma_m:.3f} mm",
        f"- base fit: K_s = {b['K_s_N_m2']:.3g} N/m^2, F_c = {b['F_c_N']:.3g} N; RMS {1e3 * b['rms_m']:.3f} mm, "
        f"max {1e3 * b['max_abs_m']:.3f} mm (N = {b['n_points']}, N_eff = {b['n_eff']:.0f})",
        f"- model tip deflection from the insertion axis at the fit: "
        + ", ".join(f"{1e3 * t:.1f}" for t in check.tip_deflection_m) + " mm (not observable in the chord frame)",
        f"- K_s 95 % profile interval: {iv}",
        "", "| stop [mm] | RMS [mm] | max [mm] | base third | middle third | tip third | max at u [mm] |",
        "|---|---|---|---|---|---|---|",
    ]
    for d, r in s["residual_structure"].items():
        lines.append(f"| {d} | {_mm(r['rms_m'])} | {_mm(r['max_abs_m'])} | {_mm(r['rms_base_third_m'])} | "
                     f"{_mm(r['rms_middle_third_m'])} | {_mm(r['rms_tip_third_m'])} | {_mm(r['u_of_max_from_tip_m'])} |")
    pk = s["profile_K_s"]
    lines += ["", "| K_s [N/m^2] | F_c re-fitted [N] | joint RMS [mm] | model tip from axis at last stop [mm] |",
              "|---|---|---|---|"]
    for k, f, r, t in zip(pk["K_s_N_m2"], pk["F_c_N"], pk["rms_m"], pk["tip_deflection_last_stop_m"]):
        lines.append(f"| {k:.3g} | {f:.3g} | {1e3 * r:.3f} | {1e3 * t:.1f} |")
    lines += ["", "| extension | value | RMS [mm] | beats camera accuracy |", "|---|---|---|---|"]
    for n, e in s["extensions"].items():
        lines.append(f"| {n} | {e['value']:.4g} | {1e3 * e['rms_m']:.3f} | {e['beats_camera_accuracy']} |")
    lines += ["", "Not identifiable from shapes alone:"]
    lines += [f"- {k}: {v}" for k, v in s["not_identifiable"].items()]
    lines += ["", "| stop [mm] | FBG kc median [1/m] | range over 9 holes | CV | insertion 1 |", "|---|---|---|---|---|"]
    for d, k in s["fbg_kc_1_m"].items():
        lines.append(f"| {d} | {k['median']:.2f} | {k['min']:.2f}-{k['max']:.2f} | {k['cv']:.2f} | {k['insertion1']:.2f} |")
    return "\n".join(lines) + "\n"


def _figures(check: ShapeCheck, folder: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 6))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for s, r in zip(check.shapes, check.base.residuals_m):
        (ln,) = ax1.plot(1e3 * s.u_m, 1e3 * s.w_m, label=f"camera {1e3 * s.depth_m:g} mm")
        ax1.plot(1e3 * s.u_m, 1e3 * (s.w_m - r), "--", color=ln.get_color())
        ax2.plot(1e3 * s.u_m, 1e3 * r, color=ln.get_color())
    ax2.axhspan(-1e3 * check.camera_sigma_m, 1e3 * check.camera_sigma_m, color="0.85", label="camera accuracy")
    ax1.set_ylabel("deviation from chord [mm]")
    ax1.legend(fontsize=8, title="solid: camera, dashed: model", title_fontsize=8)
    ax2.set_ylabel("residual [mm]")
    ax2.set_xlabel("distance from the tip u [mm]")
    ax2.legend(fontsize=8)
    ax1.invert_xaxis()
    fig.tight_layout()
    fig.savefig(folder / "shapes.png", dpi=110)

    fig = Figure(figsize=(5, 3.5))
    ax = fig.subplots()
    ax.semilogx(check.profile_ks, 1e3 * np.sqrt(np.asarray(check.profile_sse_m2) / check.base.n_points), "o-")
    ax.set_xlabel("K_s [N/m^2] (F_c re-fitted)")
    ax.set_ylabel("joint RMS [mm]")
    ax.axhline(1e3 * check.null_rms_m, color="0.5", ls=":", label="straight needle")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "profile_Ks.png", dpi=110)


def write_shape_report(check: ShapeCheck, out: str | Path) -> Path:
    """Write ``shape-check.json``, ``shape-check.md``, ``shapes.png`` and ``profile_Ks.png`` into ``out``."""
    with atomic_output_dir(out) as tmp:
        write_json(tmp / "shape-check.json", check.summary())
        (tmp / "shape-check.md").write_text(markdown(check))
        _figures(check, tmp)
    return Path(out)
