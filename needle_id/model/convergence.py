"""Convergence studies of the simulator: step refinement and mode count (Fig. 8b)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Sequence

import pandas as pd

from ..params import NeedleParams, TemplateParams, TissueParams
from .profile import InsertionProfile, RotationSchedule
from .settings import SimulationSettings
from .simulator import simulate

__all__ = ["ConvergenceStudy", "step_convergence", "mode_convergence", "convergence_study"]


@dataclass(frozen=True)
class ConvergenceStudy:
    """Step and mode convergence tables of one insertion."""

    steps: pd.DataFrame
    modes: pd.DataFrame
    label: str = ""

    def to_pandas(self) -> tuple[pd.DataFrame, pd.DataFrame]:
        """The two tables (step table, mode table)."""
        return self.steps, self.modes

    def plot(self) -> Any:
        """Two-panel figure: final deflection against step and against mode count."""
        import matplotlib.pyplot as plt

        fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
        a.semilogx(self.steps["step_mm"], self.steps["final_tip_deflection_mm"], "o-")
        a.set_xlabel("insertion step [mm]")
        a.set_ylabel("final tip deflection [mm]")
        a.set_title("step convergence")
        a.grid(True, which="both", alpha=0.3)
        b.plot(self.modes["n_modes"], self.modes["final_tip_deflection_mm"], "s-")
        b.set_xlabel("number of modes n")
        b.set_ylabel("final tip deflection [mm]")
        b.set_title("mode convergence (cf. paper Fig. 8b)")
        b.grid(True, alpha=0.3)
        fig.suptitle(self.label)
        return fig


def step_convergence(needle: NeedleParams, tissue: TissueParams, profile: InsertionProfile,
                     steps_m: Sequence[float] = (8e-4, 4e-4, 2e-4, 1e-4, 5e-5),
                     settings: SimulationSettings | None = None, **kwargs: Any) -> pd.DataFrame:
    """Final tip deflection for a sequence of steps, with the change from the previous row."""
    settings = settings or SimulationSettings()
    rows = []
    for h in steps_m:
        r = simulate(needle, tissue, profile, settings=replace(settings, step_m=h), **kwargs)
        rows.append(dict(step_mm=1e3 * h, n_steps=r.info["n_steps"],
                         final_tip_deflection_mm=1e3 * r.final_tip_deflection_m,
                         run_time_s=r.info["run_time_s"]))
    df = pd.DataFrame(rows)
    df["change_mm"] = df["final_tip_deflection_mm"].diff()
    df["error_vs_finest_mm"] = df["final_tip_deflection_mm"] - df["final_tip_deflection_mm"].iloc[-1]
    return df


def mode_convergence(needle: NeedleParams, tissue: TissueParams, profile: InsertionProfile,
                     modes: Sequence[int] = tuple(range(1, 9)),
                     settings: SimulationSettings | None = None, **kwargs: Any) -> pd.DataFrame:
    """Final tip deflection for n = 1..8 modes, with the change from n - 1."""
    settings = settings or SimulationSettings()
    rows = []
    for n in modes:
        r = simulate(needle, tissue, profile, settings=replace(settings, n_modes=n), **kwargs)
        rows.append(dict(n_modes=n, final_tip_deflection_mm=1e3 * r.final_tip_deflection_m,
                         run_time_s=r.info["run_time_s"]))
    df = pd.DataFrame(rows)
    df["change_mm"] = df["final_tip_deflection_mm"].diff()
    return df


def convergence_study(needle: NeedleParams, tissue: TissueParams, profile: InsertionProfile,
                      rotations: RotationSchedule | None = None,
                      template: TemplateParams | None = None,
                      settings: SimulationSettings | None = None) -> ConvergenceStudy:
    """Both tables for one insertion."""
    kw = dict(rotations=rotations, template=template)
    return ConvergenceStudy(steps=step_convergence(needle, tissue, profile, settings=settings, **kw),
                            modes=mode_convergence(needle, tissue, profile, settings=settings, **kw),
                            label=f"{needle.name} in {tissue.name}, {profile.label}")

