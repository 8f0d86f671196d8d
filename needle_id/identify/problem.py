"""Forward model and problem for fitting tissue parameters through the simulator.

In the PINTS spirit: an :class:`InsertionCondition` says how a needle was
inserted, a :class:`DeflectionMeasurement` holds what the camera saw (mean and
spread of repeats against depth), :class:`TissueModel` maps parameter values to
simulated tip deflection (parameters in, series out), and
:class:`DeflectionProblem` binds a model to measurements and gives residuals.
The optimiser lives elsewhere (:mod:`needle_id.identify.final_fit`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ParameterError
from ..model import InsertionProfile, RotationSchedule, SimulationResult, SimulationSettings, simulate
from ..params import CarrierParams, NeedleParams, TemplateParams, TissueParams

__all__ = ["InsertionCondition", "DeflectionMeasurement", "TissueModel", "DeflectionProblem",
           "FITTABLE_PARAMETERS"]

#: Tissue fields that may be free in a fit, with their short names and units.
FITTABLE_PARAMETERS: dict[str, tuple[str, str]] = {
    "stiffness_Ks_N_m2": ("K_s", "N/m^2"),
    "damping_Cs_Ns_m2": ("C_s", "N s/m^2"),
    "K_I0_Pa_sqrt_m": ("K_I0", "Pa sqrt(m)"),
}


@dataclass(frozen=True)
class InsertionCondition:
    """How one group of repeated insertions was made.

    Parameters
    ----------
    name : str
        Label, e.g. ``"v05"`` or ``"v05-rot40"``.
    velocity_m_s, depth_m : float
        Constant insertion velocity and final depth.
    rotation_depths_m : tuple of float
        Depths of the 180-degree rotations.
    template : bool
        Whether the grid template was used.
    """

    name: str
    velocity_m_s: float
    depth_m: float
    rotation_depths_m: tuple[float, ...] = ()
    template: bool = False

    def profile(self) -> InsertionProfile:
        """The constant-velocity insertion profile."""
        return InsertionProfile.constant_velocity(self.velocity_m_s, self.depth_m)

    def rotations(self) -> RotationSchedule:
        """The rotation schedule."""
        return RotationSchedule(depths_m=tuple(self.rotation_depths_m))

    @property
    def label(self) -> str:
        """Human-readable description (mm and mm/s at the edge)."""
        rot = (" rot " + " & ".join(f"{1e3 * d:g}" for d in self.rotation_depths_m) + " mm"
               if self.rotation_depths_m else "")
        return f"V={1e3 * self.velocity_m_s:g} mm/s{rot}{' template' if self.template else ''}"


@dataclass(frozen=True, eq=False)
class DeflectionMeasurement:
    """Measured tip deflection against depth for one condition (mean over repeats).

    Attributes
    ----------
    condition : InsertionCondition
    depth_m, deflection_m : ndarray
        Common depth grid and mean deflection over repeats.
    std_m : ndarray
        Standard deviation over repeats at each depth (zeros for one repeat).
    n_repeats : int
    repeats_m : ndarray
        Every repeat on the common grid, shape (n_repeats, n_depths).
    """

    condition: InsertionCondition
    depth_m: NDArray
    deflection_m: NDArray
    std_m: NDArray
    n_repeats: int
    repeats_m: NDArray = field(repr=False)

    @classmethod
    def from_repeats(cls, condition: InsertionCondition,
                     repeats: Sequence[tuple[ArrayLike, ArrayLike]],
                     grid_step_m: float = 1e-3, min_depth_m: float = 2e-3) -> "DeflectionMeasurement":
        """Resample repeated (depth, deflection) curves on a common grid and average them."""
        if not repeats:
            raise ParameterError(f"condition {condition.name!r}: no repeats given")
        curves = []
        for d, w in repeats:
            d, w = np.asarray(d, float), np.asarray(w, float)
            ok = np.isfinite(d) & np.isfinite(w)
            d, w = d[ok], w[ok]
            if d.size < 3:
                raise ParameterError(f"condition {condition.name!r}: a repeat has fewer than 3 valid points")
            order = np.argsort(d)
            curves.append((d[order], w[order]))
        hi = min(c[0].max() for c in curves)
        lo = max(min_depth_m, max(c[0].min() for c in curves))
        if hi <= lo:
            raise ParameterError(f"condition {condition.name!r}: the repeats share no depth range")
        grid = np.arange(np.ceil(lo / grid_step_m) * grid_step_m, hi + 1e-12, grid_step_m)
        rep = np.array([np.interp(grid, d, w) for d, w in curves])
        std = rep.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros_like(grid)
        return cls(condition=condition, depth_m=grid, deflection_m=rep.mean(axis=0), std_m=std,
                   n_repeats=len(curves), repeats_m=rep)


class TissueModel:
    """Simulated tip deflection against depth as a function of free tissue parameters.

    Parameters
    ----------
    needle, tissue : NeedleParams, TissueParams
        Known parameters; the free ones are replaced by the values passed to
        :meth:`simulate`.
    free : sequence of str
        Names of :class:`~needle_id.params.TissueParams` fields to fit
        (keys of :data:`FITTABLE_PARAMETERS`).
    template : TemplateParams, optional
        Used for conditions with ``template=True``.
    settings : SimulationSettings, optional
        Numerical settings of every simulation.

    Notes
    -----
    ``n_calls`` counts simulator runs; besides it the model only keeps one
    insertion profile per condition, so the simulator's per-profile caches
    (knots, events, friction segments) hit on every repeated run.
    """

    def __init__(self, needle: NeedleParams, tissue: TissueParams,
                 free: Sequence[str] = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2"),
                 template: TemplateParams | None = None, carrier: CarrierParams | None = None,
                 settings: SimulationSettings | None = None) -> None:
        unknown = [f for f in free if f not in FITTABLE_PARAMETERS]
        if unknown or not free:
            raise ParameterError(f"free parameters {list(free)!r}: choose from {list(FITTABLE_PARAMETERS)}")
        self.needle, self.tissue, self.free = needle, tissue, tuple(free)
        self.template, self.carrier = template, carrier
        self.settings = settings or SimulationSettings()
        self.n_calls = 0
        self._motion: dict[InsertionCondition, tuple[InsertionProfile, RotationSchedule]] = {}

    @property
    def n_parameters(self) -> int:
        """Number of free parameters."""
        return len(self.free)

    def tissue_with(self, values: Sequence[float]) -> TissueParams:
        """The tissue with the free parameters set to ``values``."""
        return dataclasses.replace(self.tissue, **dict(zip(self.free, map(float, values))))

    def run(self, values: Sequence[float], condition: InsertionCondition,
            settings: SimulationSettings | None = None, time_grid: NDArray | None = None) -> SimulationResult:
        """Full simulation of one condition (on ``time_grid`` if given, see :func:`~needle_id.model.simulate`)."""
        if condition.template and self.template is None:
            raise ParameterError(f"condition {condition.name!r} uses the template but the model has none")
        self.n_calls += 1
        if condition not in self._motion:
            self._motion[condition] = (condition.profile(), condition.rotations())
        profile, rotations = self._motion[condition]
        return simulate(self.needle, self.tissue_with(values), profile, rotations=rotations,
                        template=self.template if condition.template else None,
                        carrier=self.carrier, settings=settings or self.settings, time_grid=time_grid)

    def simulate(self, values: Sequence[float], condition: InsertionCondition,
                 depth_m: ArrayLike, time_grid: NDArray | None = None) -> NDArray:
        """Simulated tip deflection [m] at the requested depths (on ``time_grid`` if given)."""
        return self.run(values, condition, time_grid=time_grid).tip_deflection_at_depth(depth_m)

    def with_settings(self, settings: SimulationSettings) -> "TissueModel":
        """The same model with other numerical settings (a fresh call counter)."""
        return TissueModel(self.needle, self.tissue, free=self.free, template=self.template,
                           carrier=self.carrier, settings=settings)


@dataclass(frozen=True, eq=False)
class DeflectionProblem:
    """A :class:`TissueModel` bound to measurements of several conditions.

    Residuals are simulated minus measured mean deflection [m] on each
    measurement's depth grid, concatenated over conditions (unweighted, as the
    paper's RMSE).
    """

    model: TissueModel
    measurements: tuple[DeflectionMeasurement, ...]

    def __post_init__(self) -> None:
        if not self.measurements:
            raise ParameterError("a deflection problem needs at least one measurement")

    @property
    def n_points(self) -> int:
        """Number of residuals."""
        return int(sum(m.depth_m.size for m in self.measurements))

    def residuals(self, values: Sequence[float]) -> NDArray:
        """Concatenated residuals [m]."""
        return np.concatenate([self.model.simulate(values, m.condition, m.depth_m) - m.deflection_m
                               for m in self.measurements])
