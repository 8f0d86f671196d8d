"""The analysis result :class:`LiverAnalysis`: per-trial table, punctures, summaries."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from ...errors import ParameterError
from .._fitresult import ParameterEstimate
from .plots import _plot_example, _plot_punctures, _plot_summary
from .report import _report_md
from .settings import QUANTITIES, LiverSettings

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure


__all__ = ["LiverAnalysis"]


def _iqr_table(frame: pd.DataFrame, by: str | None) -> pd.DataFrame:
    ok = frame[frame["status"] == "ok"]
    groups: list[tuple[Any, pd.DataFrame, pd.DataFrame]] = []
    if by == "liver":
        for lv in (1, 2):
            groups.append((lv, ok[ok["liver"] == lv], frame[frame["liver"] == lv]))
    else:
        groups.append(("all", ok, frame))
    rows = []
    for key, g, allg in groups:
        r: dict[str, Any] = {"liver": key, "n_trials": len(allg), "n_ok": len(g),
                             "n_failed": int(len(allg) - len(g))}
        for q in QUANTITIES:
            v = pd.to_numeric(g[q], errors="coerce").dropna() if q in g else pd.Series(dtype=float)
            q25, med, q75 = (v.quantile([0.25, 0.5, 0.75]).tolist() if len(v) else [math.nan] * 3)
            r.update({f"{q}_median": med, f"{q}_q25": q25, f"{q}_q75": q75, f"{q}_iqr": q75 - q25})
        rows.append(r)
    return pd.DataFrame(rows).set_index("liver")


def _not_identifiable() -> tuple[ParameterEstimate, ...]:
    why = "single insertion velocity (5 mm/s) in every trial"
    return (
        ParameterEstimate("limiting_crack_speed_m_s", None, None, "m/s", identifiable=False,
                          note=f"V_l not identifiable: {why}"),
        ParameterEstimate("crack_exponent_m", None, None, "-", identifiable=False,
                          note=f"m not identifiable: {why}"),
        ParameterEstimate("K_I0_Pa_sqrt_m", None, None, "Pa sqrt(m)", identifiable=False,
                          note="E unknown: only K_I0/sqrt(E') at 5 mm/s is reported "
                               "(column K_I0_over_sqrtE_sqrtN_m; V << V_l, w_c = 1.26 mm, alpha = 20 deg)"),
        ParameterEstimate("coulomb_N_m", None, None, "N/m", identifiable=False,
                          note="Coulomb and viscous friction cannot be separated at one speed: only "
                               "q = F_C + sigma_2 |v| at 5 mm/s (friction_N_per_m)"),
        ParameterEstimate("viscous_Ns_m2", None, None, "N s/m^2", identifiable=False,
                          note="see coulomb_N_m"),
    )


@dataclass(frozen=True, eq=False)
class LiverAnalysis:
    """Result of :func:`analyse_liver` (frozen).

    Attributes
    ----------
    root : pathlib.Path
        Dataset folder.
    out_dir : pathlib.Path or None
        Where the results were written.
    not_identifiable : tuple of ParameterEstimate
        Parameters this single-velocity protocol cannot identify (``value=None``).
    runtime_s : float
        Wall time of the analysis.
    settings : LiverSettings
        Settings used.
    """

    root: Path
    out_dir: Path | None
    _trials: pd.DataFrame = field(repr=False)
    _punctures: pd.DataFrame = field(repr=False)
    not_identifiable: tuple[ParameterEstimate, ...]
    runtime_s: float
    settings: LiverSettings = field(repr=False)
    _example: dict | None = field(default=None, repr=False)

    def to_pandas(self) -> pd.DataFrame:
        """Per-trial table (one row per trial, ``status`` ``ok`` or ``failed`` with ``reason``)."""
        return self._trials.copy()

    def punctures(self) -> pd.DataFrame:
        """All detected punctures (one row each)."""
        return self._punctures.copy()

    def failures(self) -> pd.DataFrame:
        """The failed trials and the reasons."""
        df = self._trials
        return df.loc[df["status"] != "ok", ["liver", "reason"]].copy()

    @property
    def n_ok(self) -> int:
        """Number of trials analysed successfully."""
        return int((self._trials["status"] == "ok").sum())

    def summary(self, by: str | None = "liver") -> pd.DataFrame:
        """Median, quartiles and IQR of each quantity of :data:`QUANTITIES`.

        Parameters
        ----------
        by : {"liver", None}
            ``"liver"``: one row per liver (1, 2); ``None``: one row ``"all"``.
        """
        if by not in ("liver", None):
            raise ParameterError(f"summary(by=...) must be 'liver' or None, got {by!r}")
        return _iqr_table(self._trials, by)

    def summary_long(self) -> pd.DataFrame:
        """Tidy summary: one row per quantity and group (liver 1, liver 2, all)."""
        both = pd.concat([self.summary("liver"), self.summary(None)])
        rows = []
        for q, (unit, text) in QUANTITIES.items():
            for g, r in both.iterrows():
                rows.append({"quantity": q, "unit": unit, "group": f"liver {g}" if g != "all" else "all",
                             "n": int(r["n_ok"]), "median": r[f"{q}_median"], "q25": r[f"{q}_q25"],
                             "q75": r[f"{q}_q75"], "iqr": r[f"{q}_iqr"], "description": text})
        return pd.DataFrame(rows)

    def plot(self, kind: str = "summary") -> Figure:
        """``"summary"``: box + strip plots per liver; ``"example"``: the example trial."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        if kind == "summary":
            return _plot_summary(self._trials)
        if kind == "example":
            if self._example is None:
                raise ParameterError("no example trial was kept (it failed or was not analysed)")
            return _plot_example(self._example)
        if kind == "punctures":
            return _plot_punctures(self._punctures)
        raise ParameterError(f"plot kind must be 'summary', 'example' or 'punctures', got {kind!r}")

    def markdown(self) -> str:
        """The Markdown report."""
        return _report_md(self)
