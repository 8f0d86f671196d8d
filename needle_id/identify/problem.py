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
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ParameterError
from ..model import InsertionProfile, RotationSchedule, SimulationResult, SimulationSettings, simulate
from ..params import CarrierParams, NeedleParams, TemplateParams, TissueParams
from .fittable import FITTABLE_PARAMETERS

__all__ = ["InsertionCondition", "DeflectionMeasurement", "TissueModel", "DeflectionProblem",
           "FITTABLE_PARAMETERS", "stage_acceleration_m_s2", "trapezoid_profile"]



def trapezoid_profile(velocity_m_s: float, depth_m: float, acceleration_m_s2: float, *,
                      knot_dt_s: float = 1e-3) -> InsertionProfile:
    """From rest at the surface to rest at ``depth_m``: trapezoidal velocity (triangular if short).

    The parabolic ramps are sampled every ``knot_dt_s`` (at least 4 knots each);
    the profile is piecewise linear between the knots, as a robot log is.
    """
    v, d, a = float(velocity_m_s), float(depth_m), float(acceleration_m_s2)
    if not (v > 0 and d > 0 and a > 0 and math.isfinite(v * d * a)):
        raise ParameterError(f"trapezoid profile: need velocity, depth, acceleration > 0, got {v!r}, {d!r}, {a!r}")
    ta = v / a
    if a * ta * ta > d:                      # triangular: never reaches v
        ta = math.sqrt(d / a)
        v = a * ta
    tc = (d - a * ta * ta) / v
    tr = np.linspace(0.0, ta, max(4, int(math.ceil(ta / knot_dt_s))) + 1)
    x_up = 0.5 * a * tr**2
    t = np.concatenate([tr, ta + tc + tr[1:]])
    x = np.concatenate([x_up, x_up[-1] + v * tc + v * tr[1:] - 0.5 * a * tr[1:] ** 2])
    keep = np.concatenate([[True], np.diff(t) > 1e-12])
    t, x = t[keep], np.minimum(x[keep], d)
    x[-1] = d
    return InsertionProfile(t, x, label=f"{1e3 * velocity_m_s:g} mm/s to {1e3 * d:g} mm, {a:g} m/s^2 ramps")


def stage_acceleration_m_s2(time_s: ArrayLike, position_m: ArrayLike) -> float:
    """Acceleration of a trapezoidal move from rest, fitted to a robot log [m/s^2].

    The start of the log (rest, ramp, cruise up to half the travel) is fitted by
    least squares with ``x = x_0`` before ``t_0``, ``x_0 + a (t - t_0)^2 / 2`` on the
    ramp and ``x_0 + V (t - t_0) - V^2 / (2 a)`` at the cruise velocity ``V`` (the
    slope of the cruise part). Returns ``inf`` when the ramp is not resolved
    (it lasts less than one sample): the ideal constant-velocity start is then
    as good a model.

    Raises
    ------
    ParameterError
        Mismatched or too short series, or no motion.
    """
    from scipy.optimize import least_squares

    t, x = np.asarray(time_s, float), np.asarray(position_m, float)
    if t.ndim != 1 or t.size != x.size or t.size < 20 or not np.all(np.isfinite(t) & np.isfinite(x)):
        raise ParameterError("stage_acceleration_m_s2: need finite time and position series of equal length (>= 20)")
    x0 = float(np.median(x[: max(3, t.size // 100)]))
    travel = float(x.max()) - x0
    if not travel > 0:
        raise ParameterError("stage_acceleration_m_s2: the stage does not move")
    i_top = int(np.argmax(x >= x0 + 0.5 * travel))
    cr = (x > x0 + 0.2 * travel) & (np.arange(t.size) <= i_top)
    if cr.sum() < 5:
        return math.inf
    v, c = np.polyfit(t[cr], x[cr], 1)
    if not v > 0:
        raise ParameterError("stage_acceleration_m_s2: the stage does not advance")
    t_line = (x0 - c) / v                    # the cruise line reaches x0 here
    dt = float(np.median(np.diff(t)))
    rest = np.flatnonzero(x[: i_top] <= x0 + 0.02 * travel)
    t_rest = float(t[rest[-1]]) if rest.size else float(t[0])
    lag0 = max(t_line - min(t_rest, t_line), dt)
    w = t <= t[i_top]

    def model(p: np.ndarray) -> np.ndarray:
        t0, a = p[0], math.exp(p[1])
        tau = np.clip(t[w] - t0, 0.0, None)
        ta = v / a
        return x0 + np.where(tau < ta, 0.5 * a * tau**2, v * tau - 0.5 * v * ta)

    p0 = np.array([t_line - lag0, math.log(v / (2 * lag0))])
    r = least_squares(lambda p: model(p) - x[w], p0, x_scale=np.array([dt, 1.0]))
    a = math.exp(float(r.x[1]))
    return math.inf if v / a < dt else a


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
    acceleration_m_s2 : float
        Acceleration of the insertion stage (trapezoidal velocity: from rest at
        the surface up to ``velocity_m_s``, and down to rest at ``depth_m``);
        ``inf`` (default) is the ideal constant-velocity start. The entry
        transient is frozen into the cut path, so a real stage's finite
        acceleration changes the whole deflection curve (0.08-0.55 mm RMS at
        10-50 mm/s on a weakly damped phantom with 1 m/s^2): estimate it from
        the robot log (:func:`stage_acceleration_m_s2`).
    cutting_force_N : float or None
        Cutting-force magnitude at ``velocity_m_s`` measured during these insertions
        (mean over the repeats, :mod:`needle_id.identify.insertion_force`); the
        simulation scales K_I0 so that the tissue's cutting law gives it at this
        velocity (the law's velocity shape still acts in the stage's ramp). ``None``
        (default): the tissue's cutting law as it is (``nan`` is taken as ``None``; a
        NaN field made a condition unequal to its own copy once pickled).
    """

    name: str
    velocity_m_s: float
    depth_m: float
    rotation_depths_m: tuple[float, ...] = ()
    template: bool = False
    acceleration_m_s2: float = math.inf
    cutting_force_N: float | None = None

    def __post_init__(self) -> None:
        a = self.acceleration_m_s2
        if isinstance(a, bool) or not (a > 0):
            raise ParameterError(f"condition {self.name!r}: acceleration_m_s2 = {a!r} must be > 0 (inf: "
                                 "constant velocity from the surface)")
        f = self.cutting_force_N
        if f is not None and not isinstance(f, bool) and isinstance(f, (int, float)) and math.isnan(f):
            object.__setattr__(self, "cutting_force_N", None)      # the one "no measured force"
        elif f is not None and (isinstance(f, bool) or not isinstance(f, (int, float))
                                or not (math.isfinite(f) and f > 0)):
            raise ParameterError(f"condition {self.name!r}: cutting_force_N = {f!r} must be > 0 (None: the "
                                 "tissue's cutting law)")

    def tissue_for(self, tissue: TissueParams, needle: NeedleParams) -> TissueParams:
        """``tissue`` with K_I0 scaled to this condition's measured cutting force (if any)."""
        if self.cutting_force_N is None:
            return tissue
        from ..model.forces import cutting_force_N

        law = float(cutting_force_N(self.velocity_m_s, tissue, needle))
        return dataclasses.replace(tissue, K_I0_Pa_sqrt_m=tissue.K_I0_Pa_sqrt_m
                                   * math.sqrt(self.cutting_force_N / law))

    def profile(self) -> InsertionProfile:
        """The insertion profile: constant velocity, or trapezoidal with the stage's acceleration."""
        if not math.isfinite(self.acceleration_m_s2):
            return InsertionProfile.constant_velocity(self.velocity_m_s, self.depth_m)
        return trapezoid_profile(self.velocity_m_s, self.depth_m, self.acceleration_m_s2)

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
    trial_force_N : ndarray or None
        Each repeat's own measured cutting force (``condition.cutting_force_N`` is
        their mean); the final fit's sandwich removes the part of the repeat scatter
        these explain (:func:`~needle_id.identify.final_fit.fit_tissue`).
    """

    condition: InsertionCondition
    depth_m: NDArray
    deflection_m: NDArray
    std_m: NDArray
    n_repeats: int
    repeats_m: NDArray = field(repr=False)
    trial_force_N: NDArray | None = field(default=None, repr=False)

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
        tissue = condition.tissue_for(self.tissue_with(values), self.needle)
        return simulate(self.needle, tissue, profile, rotations=rotations,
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
