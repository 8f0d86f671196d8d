"""Model options (physics) and solver settings (numerics) of the simulator.

As in PyBaMM, *what* is simulated (:class:`ModelOptions`: entry build-up,
tip-force resolution, damping frame, and every effect added later) is kept
apart from *how* it is discretised (:class:`SolverSettings`: modes, stepping,
tolerance, grading, quadrature, tables, iterations).  :func:`simulate` takes
``options=`` and ``solver=``.  :class:`SimulationSettings` is the older flat
form holding both; it is kept, converts with :meth:`SimulationSettings.split`,
and is what ``simulate(..., settings=...)`` still accepts (with fixed
stepping unless it says otherwise, so older callers get unchanged numbers).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Literal

from ..errors import ParameterError
from .modes import MAX_MODES

__all__ = ["ModelOptions", "SolverSettings", "SimulationSettings", "DEFAULT_STEP_M",
           "DEFAULT_TOLERANCE_M", "MAX_STEP_FACTOR"]

#: Nominal insertion step [m]: the fixed step, and the accuracy level of the adaptive mode.
DEFAULT_STEP_M = 2.0e-4
#: Local error tolerance of the adaptive stepping at the nominal step ``DEFAULT_STEP_M`` [m].
DEFAULT_TOLERANCE_M = 1.0e-7
#: Largest adaptive insertion step, as a multiple of the nominal step ``step_m``.
MAX_STEP_FACTOR = 40.0


@dataclass(frozen=True)
class ModelOptions:
    """Physics choices of the model (not numerics).

    Parameters
    ----------
    entry : {"ramped", "literal"}
        How the cutting force builds up as the bevel enters the tissue:
        ``"ramped"`` (default) scales it by the inserted fraction of the bevel
        length ``l_b = w_c / tan(alpha)``; ``"literal"`` applies the full force
        from first contact (MODEL-NOTES, entry transient).  See ``docs/model.md``.
    tip_force : {"resolved", "follower"}
        ``"resolved"`` (default): transverse ``F_c_eta - F_c_xi w'(l)`` at the
        tip, axial ``F_c_xi + F_c_eta w'(l)`` in P (MODEL-NOTES point 3).
        ``"follower"``: transverse ``F_c_eta`` alone (the variationally
        consistent form for a load turning with the tip).
    damping_frame : {"body", "material"}
        ``"body"``: C_s dw/dt at fixed needle coordinate, as in (23).
        ``"material"``: C_s (dw/dt - V dw/dx), a model extension.
    allow_implausible_force : bool
        Warn instead of raising when the cutting force is outside 1 mN..20 N.
    template_clearance_m : float
        Model extension: radial free play c of the needle in the template hole
        [m].  The template force per length is ``-K_t/l_t (w - c sign w)`` for
        ``|w| > c`` and zero inside (dead band).  Null: 0.
    rotation_delay_m, rotation_span_m : float
        Model extension (torsion lag): after each rotation command at tip depth
        ``d_r`` the bevel angle ramps from 0 to pi over the tip depths
        ``[d_r + delay, d_r + delay + span]``; the transverse cutting force
        follows ``cos(angle)``.  Null: both 0 (instant flip).
    stiffness_gradient_1_m : float
        Model extension: path-spring stiffness ``K_s exp(g d)``, d the depth
        below the surface [1/m].  Null: 0.
    layer_depth_m, layer_ratio : float
        Model extension: path-spring stiffness times ``layer_ratio`` below
        ``layer_depth_m`` (a stiffer or softer layer).  Null: ratio 1.
    pre_curvature_1_m : float
        Model extension: rest curvature kappa of the needle (rest shape
        ``kappa x^2 / 2`` in the bending energy); the needle starts at rest in
        its Galerkin rest shape.  Null: 0.
    base_angle_rad : float
        Model extension: angle of the needle axis at the clamp against the
        insertion axis (positive toward +w); the cut path is carried sideways
        by ``angle (l - x)`` relative to the needle.  Null: 0.
    stiffening_1_m2 : float
        Model extension: strain-stiffening path springs, force per length
        ``K_s u (1 + b u^2)`` with u the tissue deformation [1/m^2].  Null: 0.
    sls_tau_s, sls_ratio : float
        Model extension: standard-linear-solid path springs, an elastic arm
        ``(1 - r) K_s`` in parallel with a Maxwell arm ``r K_s`` of relaxation
        time ``tau`` [s] (a held spring relaxes from ``K_s`` to ``(1 - r) K_s``);
        see :mod:`needle_id.model.kernel_sls`.  Null: ratio 0 (then tau is
        ignored); ``tau > 0`` is required when ``r > 0``.  Not combined with the
        depth-varying, strain-stiffening or base-angle extensions, nor with
        profiles that retract the tip.
    """

    entry: Literal["ramped", "literal"] = "ramped"
    tip_force: Literal["follower", "resolved"] = "resolved"
    damping_frame: Literal["body", "material"] = "body"
    allow_implausible_force: bool = False
    template_clearance_m: float = 0.0
    rotation_delay_m: float = 0.0
    rotation_span_m: float = 0.0
    stiffness_gradient_1_m: float = 0.0
    layer_depth_m: float = 0.0
    layer_ratio: float = 1.0
    pre_curvature_1_m: float = 0.0
    base_angle_rad: float = 0.0
    stiffening_1_m2: float = 0.0
    sls_tau_s: float = 0.0
    sls_ratio: float = 0.0

    def __post_init__(self) -> None:
        _check_extensions(self)
        if self.entry not in ("ramped", "literal"):
            raise ParameterError(f"options.entry = {self.entry!r}: must be 'ramped' or 'literal'")
        if self.tip_force not in ("follower", "resolved"):
            raise ParameterError(f"options.tip_force = {self.tip_force!r}: must be 'follower' or 'resolved'")
        if self.damping_frame not in ("body", "material"):
            raise ParameterError(
                f"options.damping_frame = {self.damping_frame!r}: must be 'body' or 'material'")


def _check_extensions(o: "ModelOptions") -> None:
    """Validate the model-extension options (finite, within physical ranges)."""
    import math
    checks = (
        ("template_clearance_m", 0.0, 0.01), ("rotation_delay_m", 0.0, 0.2),
        ("rotation_span_m", 0.0, 0.2), ("stiffness_gradient_1_m", -100.0, 100.0),
        ("layer_depth_m", 0.0, 1.0), ("layer_ratio", 1e-3, 1e3),
        ("pre_curvature_1_m", -20.0, 20.0), ("base_angle_rad", -0.3, 0.3),
        ("stiffening_1_m2", 0.0, 1e9), ("sls_tau_s", 0.0, 1e5), ("sls_ratio", 0.0, 0.99),
    )
    for name, lo, hi in checks:
        v = getattr(o, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
            raise ParameterError(f"options.{name} = {v!r}: must be a number in [{lo:g}, {hi:g}]")
    if o.sls_ratio > 0.0:
        if not o.sls_tau_s >= 1e-6:
            raise ParameterError(f"options.sls_tau_s = {o.sls_tau_s!r} s with sls_ratio = {o.sls_ratio!r}: "
                                 "the relaxation time must be >= 1e-6 s (tau -> 0 is a plain spring "
                                 "(1 - ratio) K_s)")
        clash = [k for k, null in (("stiffness_gradient_1_m", 0.0), ("layer_ratio", 1.0),
                                   ("stiffening_1_m2", 0.0), ("base_angle_rad", 0.0)) if getattr(o, k) != null]
        if clash:
            raise ParameterError(f"options: the SLS path springs (sls_ratio = {o.sls_ratio!r}) are not "
                                 f"implemented together with {', '.join(clash)}")


@dataclass(frozen=True)
class SolverSettings:
    """How the model is discretised and integrated.

    Parameters
    ----------
    n_modes : int
        Number of Galerkin modes n, 1..8 (paper: 4).
    stepping : {"adaptive", "fixed"}
        ``"adaptive"`` (default): step doubling with local error control (see
        :mod:`needle_id.model.kernel`), steps ending on every event.
        ``"fixed"``: the graded grid of nominal step ``step_m``.
    step_m : float
        Nominal insertion step [m].  Fixed mode: the step (time step
        ``step_m / max|dX/dt|``).  Adaptive mode without ``tolerance_m``: the
        accuracy level -- the tolerance is ``DEFAULT_TOLERANCE_M (step_m /
        DEFAULT_STEP_M)^3``, the ratio by which the fixed-step error of the
        order-3 scheme changes, so halving ``step_m`` tightens either mode and the
        step-halving convergence checks keep their meaning.
    tolerance_m : float, optional
        Local error tolerance per step on the modal coordinates [m] (adaptive mode).
    max_step_m : float, optional
        Largest insertion step of the adaptive mode [m]; default
        ``MAX_STEP_FACTOR * step_m`` (8 mm at the default step).  Output nodes
        are every half step, so this also bounds the spacing of the output
        (what linear interpolation in depth sees).
    grading_first_fraction, grading_growth : float
        Fixed mode: first step after the start and every event as a fraction of
        the nominal step, and the growth factor of the graded steps.
    quadrature_points : int
        Gauss-Legendre points per stage for the freshly cut path segment.
    table_step_m : float
        Grid spacing of the tabulated depth-dependent Galerkin matrices [m].
    max_slope_iterations : int
        Fixed-point iterations in the tip slope per step.
    slope_tolerance : float
        Convergence tolerance of those iterations [rad].
    """

    n_modes: int = 4
    stepping: Literal["adaptive", "fixed"] = "adaptive"
    step_m: float = DEFAULT_STEP_M
    tolerance_m: float | None = None
    max_step_m: float | None = None
    grading_first_fraction: float = 1.0e-4
    grading_growth: float = 1.2
    quadrature_points: int = 3
    table_step_m: float = 2.5e-4
    max_slope_iterations: int = 6
    slope_tolerance: float = 1e-12

    def __post_init__(self) -> None:
        if not (isinstance(self.n_modes, int) and not isinstance(self.n_modes, bool)
                and 1 <= self.n_modes <= MAX_MODES):
            raise ParameterError(f"settings.n_modes = {self.n_modes!r}: must be an integer in 1..{MAX_MODES}")
        if self.stepping not in ("adaptive", "fixed"):
            raise ParameterError(f"settings.stepping = {self.stepping!r}: must be 'adaptive' or 'fixed'")
        if not (self.step_m > 0 and self.step_m <= 0.01):
            raise ParameterError(f"settings.step_m = {self.step_m!r} m: must lie in (0, 0.01] m")
        if self.tolerance_m is not None and not (self.tolerance_m > 0):
            raise ParameterError(f"settings.tolerance_m = {self.tolerance_m!r} m: must be > 0")
        if self.max_step_m is not None and not (0 < self.max_step_m <= 0.05):
            raise ParameterError(f"settings.max_step_m = {self.max_step_m!r} m: must lie in (0, 0.05] m")
        if not (0 < self.grading_first_fraction <= 1):
            raise ParameterError("settings.grading_first_fraction must lie in (0, 1]")
        if not self.grading_growth > 1:
            raise ParameterError("settings.grading_growth must be > 1")
        if not (isinstance(self.quadrature_points, int) and 2 <= self.quadrature_points <= 8):
            raise ParameterError("settings.quadrature_points must be an integer in 2..8")
        if not (isinstance(self.max_slope_iterations, int) and not isinstance(self.max_slope_iterations, bool)
                and 1 <= self.max_slope_iterations <= 100):
            raise ParameterError(f"settings.max_slope_iterations = {self.max_slope_iterations!r}: "
                                 "must be an integer in 1..100")
        if not (self.slope_tolerance > 0):
            raise ParameterError(f"settings.slope_tolerance = {self.slope_tolerance!r}: must be > 0")
        if not (0 < self.table_step_m <= 1e-3):
            raise ParameterError("settings.table_step_m must lie in (0, 1e-3] m")

    @property
    def effective_tolerance_m(self) -> float:
        """Local error tolerance the adaptive mode uses [m]."""
        if self.tolerance_m is not None:
            return float(self.tolerance_m)
        return DEFAULT_TOLERANCE_M * (self.step_m / DEFAULT_STEP_M) ** 3

    @property
    def effective_max_step_m(self) -> float:
        """Largest adaptive step [m]."""
        return float(self.max_step_m) if self.max_step_m is not None else MAX_STEP_FACTOR * self.step_m

    def refined(self, factor: float) -> "SolverSettings":
        """Finer numerics: step divided by ``factor`` (an explicit tolerance by ``factor^3``)."""
        tol = None if self.tolerance_m is None else self.tolerance_m / factor**3
        return replace(self, step_m=self.step_m / factor, tolerance_m=tol)


_OPTION_FIELDS = tuple(f.name for f in fields(ModelOptions))
_SOLVER_FIELDS = tuple(f.name for f in fields(SolverSettings))


@dataclass(frozen=True)
class SimulationSettings:
    """Model options and solver settings in one flat record (compatibility form).

    Every field of :class:`ModelOptions` and :class:`SolverSettings` is a field
    here with the same default, except ``stepping``: it defaults to ``"fixed"``
    so that code written before the adaptive mode (which builds
    ``SimulationSettings(n_modes=..., step_m=...)``) gets exactly the numbers it
    got before (the virtual rig's datasets regenerate byte-identically).  Pass
    ``stepping="adaptive"``, or ``options=`` / ``solver=`` to :func:`simulate`
    (whose default is adaptive), for the fast default.  :meth:`split` returns
    the two parts; ``replace(settings, step_m=...)`` and :meth:`refined` work as
    before (in adaptive mode they tighten the tolerance, see :class:`SolverSettings`).
    """

    n_modes: int = 4
    step_m: float = DEFAULT_STEP_M
    entry: Literal["ramped", "literal"] = "ramped"
    tip_force: Literal["follower", "resolved"] = "resolved"
    damping_frame: Literal["body", "material"] = "body"
    grading_first_fraction: float = 1.0e-4
    grading_growth: float = 1.2
    quadrature_points: int = 3
    table_step_m: float = 2.5e-4
    allow_implausible_force: bool = False
    template_clearance_m: float = 0.0
    rotation_delay_m: float = 0.0
    rotation_span_m: float = 0.0
    stiffness_gradient_1_m: float = 0.0
    layer_depth_m: float = 0.0
    layer_ratio: float = 1.0
    pre_curvature_1_m: float = 0.0
    base_angle_rad: float = 0.0
    stiffening_1_m2: float = 0.0
    sls_tau_s: float = 0.0
    sls_ratio: float = 0.0
    max_slope_iterations: int = 6
    slope_tolerance: float = 1e-12
    stepping: Literal["adaptive", "fixed"] = "fixed"
    tolerance_m: float | None = None
    max_step_m: float | None = None

    def __post_init__(self) -> None:
        self.split()   # validates both parts

    def split(self) -> tuple[ModelOptions, SolverSettings]:
        """The :class:`ModelOptions` and :class:`SolverSettings` these settings hold."""
        return (ModelOptions(**{k: getattr(self, k) for k in _OPTION_FIELDS}),
                SolverSettings(**{k: getattr(self, k) for k in _SOLVER_FIELDS}))

    @classmethod
    def combine(cls, options: ModelOptions | None = None,
                solver: SolverSettings | None = None) -> "SimulationSettings":
        """The flat record of ``options`` and ``solver`` (defaults where ``None``)."""
        o, s = options or ModelOptions(), solver or SolverSettings()
        kw = {k: getattr(o, k) for k in _OPTION_FIELDS}
        kw.update({k: getattr(s, k) for k in _SOLVER_FIELDS})
        return cls(**kw)

    def refined(self, factor: float) -> "SimulationSettings":
        """The same settings with the step divided by ``factor`` (see :meth:`SolverSettings.refined`)."""
        tol = None if self.tolerance_m is None else self.tolerance_m / factor**3
        return replace(self, step_m=self.step_m / factor, tolerance_m=tol)
