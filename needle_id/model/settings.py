"""Numerical and modelling settings of the simulator."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..errors import ParameterError
from .modes import MAX_MODES

__all__ = ["SimulationSettings", "DEFAULT_STEP_M"]

#: Default insertion step [m]; converged to < 0.05 mm for the presets (see docs/convergence.md).
DEFAULT_STEP_M = 2.0e-4


@dataclass(frozen=True)
class SimulationSettings:
    """How the model is discretised and which modelling choices are made.

    Parameters
    ----------
    n_modes : int
        Number of Galerkin modes n, 1..8 (paper: 4).
    step_m : float
        Nominal insertion step [m]; the time step is ``step_m / max|dX/dt|``.
    entry : {"ramped", "literal"}
        How the cutting force builds up as the bevel enters the tissue:
        ``"ramped"`` (default) scales it by the inserted fraction of the bevel
        length ``l_b = w_c / tan(alpha)``; ``"literal"`` applies the full force
        from first contact, which lets the free needle swing out at entry
        (MODEL-NOTES, entry transient).  See ``docs/model.md``.
    tip_force : {"resolved", "follower"}
        ``"resolved"`` (default): the tip force is rotated by the tip slope as in
        MODEL-NOTES point 3 -- transverse ``F_c_eta - F_c_xi w'(l)`` at the tip,
        axial compression ``F_c_xi + F_c_eta w'(l)`` in P of (14b) -- with the
        Galerkin matrices (18)-(19) as printed.  ``"follower"``: the transverse
        tip load is ``F_c_eta`` alone; this is the variationally consistent
        Galerkin form for a load that turns with the tip (the ``-F_c_xi w'(l)``
        term is then already contained in ``int P W_j'' W_i``).  The two differ
        by 0.4 % (ramped entry) to 1.4 % (literal entry) in the final
        deflection; see ``docs/model.md``.
    damping_frame : {"body", "material"}
        ``"body"``: C_s times dw/dt at fixed needle coordinate, as in (23).
        ``"material"``: C_s (dw/dt - V dw/dx), the tissue's own frame
        (MODEL-NOTES point 7) -- a model extension, not the paper's model.
    grading_first_fraction : float
        First step after the start and after every rotation or velocity change,
        as a fraction of the nominal step; steps then grow geometrically.
    grading_growth : float
        Growth factor of the graded steps (> 1).
    quadrature_points : int
        Gauss-Legendre points per stage for the freshly cut path segment.
    table_step_m : float
        Grid spacing of the tabulated depth-dependent Galerkin matrices [m].
    allow_implausible_force : bool
        Warn instead of raising when the cutting force is outside 1 mN..20 N.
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
    max_slope_iterations: int = 6
    slope_tolerance: float = 1e-12

    def __post_init__(self) -> None:
        if not (isinstance(self.n_modes, int) and not isinstance(self.n_modes, bool)
                and 1 <= self.n_modes <= MAX_MODES):
            raise ParameterError(f"settings.n_modes = {self.n_modes!r}: must be an integer in 1..{MAX_MODES}")
        if not (self.step_m > 0 and self.step_m <= 0.01):
            raise ParameterError(f"settings.step_m = {self.step_m!r} m: must lie in (0, 0.01] m")
        if self.entry not in ("ramped", "literal"):
            raise ParameterError(f"settings.entry = {self.entry!r}: must be 'ramped' or 'literal'")
        if self.tip_force not in ("follower", "resolved"):
            raise ParameterError(f"settings.tip_force = {self.tip_force!r}: must be 'follower' or 'resolved'")
        if self.damping_frame not in ("body", "material"):
            raise ParameterError(
                f"settings.damping_frame = {self.damping_frame!r}: must be 'body' or 'material'")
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

    def refined(self, factor: float) -> "SimulationSettings":
        """The same settings with the step divided by ``factor``."""
        from dataclasses import replace

        return replace(self, step_m=self.step_m / factor)
