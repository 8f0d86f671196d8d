"""Start values and bounds of the final fit from the deflection data themselves.

The old rule (:func:`needle_id.identify.relaxation.start_values_for_tissue`)
scales the relaxation modulus by the K_s/E ratio of a tissue preset; on a
phantom whose ratio differs (stiffer springs, less damping) the truth can lie
outside its bounds. :func:`scan_start` instead evaluates the calibration
residuals on a coarse log grid of the free K_s and C_s with a *cheap*
simulator setting (few modes, a large step: the 1.6 mm step moves the
deflection by < 0.01 mm), refines once around the best cell, and returns

* the start: the best grid point;
* the bounds: the whole scanned box, which spans the plausible range of soft
  tissues and phantoms (:data:`SCAN_RANGES`: K_s 1e3-1e7 N/m^2, C_s 1-1e6
  N s/m^2, covering gelatin, agar, PVA, plastisol, silicone and ex-vivo tissue
  with at least a factor 10 to spare, see ``docs/identification.md``);
* a warning when the best point lies on the edge of the box (the truth may be
  outside it).

Free parameters other than K_s and C_s (K_I0) are not scanned: they start at
the model's value with bounds a factor 3 either way.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import pandas as pd

from ..model import SimulationSettings
from .problem import DeflectionProblem, TissueModel

__all__ = ["SCAN_RANGES", "StartScan", "scan_start", "on_bound"]

#: Scanned (and bounding) range of each scanned parameter, natural units.
SCAN_RANGES: dict[str, tuple[float, float]] = {
    "stiffness_Ks_N_m2": (1.0e3, 1.0e7),
    "damping_Cs_Ns_m2": (1.0, 1.0e6),
}


@dataclass(frozen=True, eq=False)
class StartScan:
    """Result of :func:`scan_start`.

    Attributes
    ----------
    start, bounds : dict
        Start value and ``(lower, upper)`` bounds per free parameter.
    grid : pandas.DataFrame
        Every scanned point with its RMS residual [m] (coarse and refined pass).
    rmse_m : float
        Best RMS residual of the cheap model.
    edge : tuple of str
        Parameters whose best grid value lies on the edge of the scanned box.
    n_calls : int
        Cheap simulator runs (a point of the refined pass that coincides with a coarse
        one is not simulated again).
    """

    start: dict[str, float]
    bounds: dict[str, tuple[float, float]]
    grid: pd.DataFrame = field(repr=False)
    rmse_m: float
    edge: tuple[str, ...]
    n_calls: int
    settings: dict = field(default_factory=dict)

    @property
    def rule(self) -> str:
        """One-line description of how start and bounds were set."""
        return ("start = best point of a log-grid scan of the calibration residuals with a cheap "
                f"simulator ({self.settings.get('n_modes')} modes, {1e3 * self.settings.get('step_m', 0):g} mm "
                "step); bounds = the scanned box (needle_id.identify.starts)")


def _cheap(model: TissueModel, n_modes: int, step_m: float) -> TissueModel:
    s = dataclasses.replace(model.settings, n_modes=min(n_modes, model.settings.n_modes), step_m=step_m)
    return TissueModel(model.needle, model.tissue, free=model.free, template=model.template,
                       carrier=model.carrier, settings=s)


def _rmse(problem: DeflectionProblem, model: TissueModel, vals: Sequence[float]) -> float:
    try:
        r = np.concatenate([model.simulate(vals, m.condition, m.depth_m) - m.deflection_m
                            for m in problem.measurements])
    except Exception:  # noqa: BLE001 - an implausible grid corner (e.g. force limits) is just a bad point
        return math.inf
    v = float(np.sqrt(np.mean(r**2)))
    return v if math.isfinite(v) else math.inf


def scan_start(problem: DeflectionProblem, *, n_grid: int = 9, n_refine: int = 5, n_modes: int = 4,
               step_m: float = 1.6e-3, ranges: dict[str, tuple[float, float]] | None = None,
               other_factor: float = 3.0) -> StartScan:
    """Coarse-to-fine log-grid scan of the calibration residuals (module docstring).

    Parameters
    ----------
    problem : DeflectionProblem
        The calibration problem of the final fit (its model's settings are not changed).
    n_grid : int
        Grid points per scanned parameter in the coarse pass (log-spaced over the range).
    n_refine : int
        Points per parameter in the refined pass (spanning one coarse cell either side).
    n_modes, step_m : int, float
        Settings of the cheap simulator.
    ranges : dict, optional
        Scanned box per parameter (default :data:`SCAN_RANGES`); it is also the fit's bounds.
    other_factor : float
        Bounds factor of free parameters that are not scanned.
    """
    ranges = dict(SCAN_RANGES if ranges is None else ranges)
    model = problem.model
    cheap = _cheap(model, n_modes, step_m)
    calls0 = cheap.n_calls
    names = model.free
    base = {n: float(getattr(model.tissue, n)) for n in names}
    scanned = [n for n in names if n in ranges]
    logs = {n: np.linspace(math.log(ranges[n][0]), math.log(ranges[n][1]), n_grid) for n in scanned}
    rows: list[dict] = []
    seen: dict[tuple[float, ...], float] = {}   # the refined pass repeats up to 9 coarse points exactly

    def run(grid_logs: dict[str, np.ndarray], stage: str) -> None:
        mesh = np.meshgrid(*[grid_logs[n] for n in scanned], indexing="ij") if scanned else []
        for idx in np.ndindex(*(len(grid_logs[n]) for n in scanned)):
            pt = dict(base)
            for k, n in enumerate(scanned):
                pt[n] = math.exp(float(mesh[k][idx]))
            key = tuple(pt[n] for n in names)
            if key not in seen:
                seen[key] = _rmse(problem, cheap, list(key))
            rows.append(dict(stage=stage, **pt, rmse_m=seen[key]))

    run(logs, "coarse")
    best = min(rows, key=lambda r: r["rmse_m"])
    if scanned and n_refine > 1:
        fine = {}
        for n in scanned:
            h = logs[n][1] - logs[n][0]
            c = math.log(best[n])
            lo, hi = max(c - h, logs[n][0]), min(c + h, logs[n][-1])
            fine[n] = np.linspace(lo, hi, n_refine)
        run(fine, "refine")
        best = min(rows, key=lambda r: r["rmse_m"])
    start = {n: float(best[n]) for n in names}
    bounds = {n: (float(ranges[n][0]), float(ranges[n][1])) if n in ranges
              else (base[n] / other_factor, base[n] * other_factor) for n in names}
    edge = tuple(n for n in scanned if on_bound(start[n], bounds[n], rtol=0.05))
    return StartScan(start=start, bounds=bounds, grid=pd.DataFrame(rows), rmse_m=float(best["rmse_m"]),
                     edge=edge, n_calls=cheap.n_calls - calls0,
                     settings=dict(n_modes=cheap.settings.n_modes, step_m=cheap.settings.step_m,
                                   n_grid=n_grid, n_refine=n_refine))


def on_bound(value: float, bounds: tuple[float, float], rtol: float = 1e-3) -> bool:
    """Whether ``value`` lies within a relative ``rtol`` (in log) of either bound."""
    lv = math.log(value)
    return any(abs(lv - math.log(b)) <= rtol for b in bounds)
