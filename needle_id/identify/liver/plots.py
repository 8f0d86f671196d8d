"""Figures of the liver analysis: summary box plots, punctures, the example trial."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from .settings import QUANTITIES

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

__all__: list[str] = []          # helpers of the package's other modules only


_PLOTTED = ("friction_N_per_m", "cutting_baseline_N", "n_punctures", "puncture_drop_median_N",
            "sls_tau_s", "relaxed_fraction", "kv_over_sls_rmse", "K_I0_over_sqrtE_sqrtN_m")


def _plot_summary(trials: pd.DataFrame) -> Figure:
    import matplotlib.pyplot as plt

    ok = trials[trials["status"] == "ok"]
    fig, axs = plt.subplots(2, 4, figsize=(14, 6.5))
    rng = np.random.default_rng(0)
    for ax, q in zip(axs.flat, _PLOTTED):
        data = [pd.to_numeric(ok.loc[ok["liver"] == lv, q], errors="coerce").dropna().to_numpy()
                for lv in (1, 2)]
        ax.boxplot(data, widths=0.5, showfliers=False)
        ax.set_xticks([1, 2], ["liver 1", "liver 2"])
        for k, d in enumerate(data, start=1):
            ax.plot(k + rng.uniform(-0.12, 0.12, d.size), d, "o", ms=3, alpha=0.7)
        ax.set_title(f"{q} [{QUANTITIES[q][0]}]", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"ex-vivo human liver, 18G trocar, 5 mm/s: {len(ok)} trials")
    fig.tight_layout()
    return fig


def _plot_punctures(p: pd.DataFrame) -> Figure:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for lv in (1, 2):
        s = p[p["liver"] == lv]
        ax.scatter(s["depth_mm"], s["drop_N"], s=10, label=f"liver {lv} ({len(s)} punctures)")
    ax.set_xlabel("depth at the puncture peak [mm]")
    ax.set_ylabel("force drop [N]")
    ax.set_title("punctures (sudden force drops) of all trials")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def _plot_example(ex: dict) -> Figure:
    import matplotlib.pyplot as plt

    t, L, f, ph = ex["t"], ex["L"], ex["f"], ex["phases"]
    fig, axs = plt.subplots(3, 1, figsize=(10, 11))
    ax = axs[0]
    step = 5
    ax.plot(t[::step], f[::step], lw=0.5, color="0.3", label="force (sensor zero removed)")
    for p, c in zip(ph, ("tab:blue", "tab:orange", "tab:green")):
        ax.axvspan(p.start_s, p.end_s, color=c, alpha=0.12, label=f"{p.name}")
    pu = ex["punct"]
    ax.plot(pu["time_s"], pu["peak_force_N"], "rv", ms=6, label=f"punctures ({len(pu)})")
    rs = ph.retraction.slice
    ax.plot(t[rs], -(ex["f0"] + ex["q"] * L[rs]), "m-", lw=1.2,
            label=f"friction line -(f0 + qL), q = {ex['q']:.3g} N/m")
    ins = ph.insertion.slice
    ax.plot(t[ins], ex["q"] * L[ins], "m--", lw=1, label="friction qL during insertion")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"{ph.trial}: phases, punctures, friction")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    ax = axs[1]
    _ti, Li, fcut, _steady_i, _between = ex["ins"]
    ax.plot(Li[::step] * 1e3, f[ins][::step], lw=0.5, color="0.5", label="insertion force")
    ax.plot(Li[::step] * 1e3, fcut[::step], lw=0.5, color="tab:blue", label="insertion minus friction qL")
    ax.axhline(ex["base"], color="k", ls=":", label=f"baseline cutting force {ex['base']:.3g} N")
    ax.plot(pu["depth_mm"], pu["peak_force_N"] - ex["q"] * pu["depth_mm"] * 1e-3, "rv", ms=6,
            label="punctures")
    ax.set_xlabel("inserted length [mm]")
    ax.set_ylabel("force [N]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axs[2]
    tb, fb, mk, ms, m2, steps = ex["hold"]
    ax.plot(tb, fb, ".", ms=2, color="0.5", label="hold force (50 ms means)")
    ax.plot(tb, mk, "-", label=f"Kelvin-Voigt (RMSE {np.sqrt(np.mean((mk - fb) ** 2)):.3g} N)")
    ax.plot(tb, ms, "--", label=f"SLS (RMSE {np.sqrt(np.mean((ms - fb) ** 2)):.3g} N)")
    ax.plot(tb, m2, ":", label=f"2-term Prony (RMSE {np.sqrt(np.mean((m2 - fb) ** 2)):.3g} N)")
    for s in steps:
        ax.axvline(tb[0] + s, color="r", lw=0.8, alpha=0.6)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"hold: relaxation fits ({len(steps)} force step(s) fitted, red lines)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
