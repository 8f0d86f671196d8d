"""Sensitivities of the tip-deflection series to tissue parameters on a frozen time grid.

:func:`simulate_sensitivities` runs the simulation once (adaptive by default)
and then replays *its own time grid* at ``K_s (1 +- delta)`` and
``C_s (1 +- delta)``: on a frozen grid the simulator is a smooth map of the
parameters, so central differences are accurate to O(delta^2).  Finite differences across
separate adaptive runs are not safe: the step-size control is a discrete
decision, and where it flips between the two runs (e.g. 64 against 66 steps at
K_s x 0.99 and x 1.01 for the 100 mm reference) the difference quotient picks up
a jump of the order of the discretisation error.  This is a finite-difference tangent on a frozen
grid, not an analytic forward-sensitivity integration: four extra simulations
(about 1 ms each for the reference insertion).

:func:`grid_derivatives` is the general form used by the final fit's Jacobian
(:mod:`needle_id.identify.problem_grid`): any numeric tissue fields, forward or
central differences, on a given grid.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ParameterError
from ..params import NeedleParams, TissueParams
from .profile import InsertionProfile
from .result import SimulationResult
from .simulator import simulate

__all__ = ["Sensitivities", "simulate_sensitivities", "grid_derivatives"]


@dataclass(frozen=True, eq=False)
class Sensitivities:
    """A simulation and the derivatives of its tip deflection.

    Attributes
    ----------
    result : SimulationResult
        The simulation at the given parameters.
    d_tip_d_Ks : ndarray
        d w(l, t) / d K_s at ``result.time_s`` [m per N/m^2].
    d_tip_d_Cs : ndarray
        d w(l, t) / d C_s at ``result.time_s`` [m per N s/m^2].
    """

    result: SimulationResult
    d_tip_d_Ks: NDArray
    d_tip_d_Cs: NDArray

    def at_depth(self, depth_m: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """Tip deflection and its two derivatives when the tip first reached ``depth_m``.

        The same interpolation as :meth:`SimulationResult.tip_deflection_at_depth`
        (linear between nodes of a forward insertion), so the derivatives are
        exactly those of that function: use them as the Jacobian columns of a fit
        whose residuals are ``tip_deflection_at_depth(depths) - measured``.
        """
        d = np.asarray(depth_m, float)
        x = np.maximum.accumulate(self.result.depth_m)
        keep = np.concatenate([[True], np.diff(x) > 0])
        return tuple(np.interp(d, x[keep], y[keep]) for y in
                     (self.result.tip_deflection_m, self.d_tip_d_Ks, self.d_tip_d_Cs))


def grid_derivatives(needle: NeedleParams, tissue: TissueParams, profile: InsertionProfile,
                     names: Sequence[str], time_grid: NDArray, *args: Any, rel_step: float = 1e-4,
                     central: bool = True, base: SimulationResult | None = None,
                     **kwargs: Any) -> list[NDArray]:
    """d(tip deflection)/d(tissue field) along ``time_grid`` by differences on that frozen grid.

    Parameters
    ----------
    needle, tissue, profile, *args, **kwargs
        As for :func:`~needle_id.model.simulate` (rotations, template, carrier,
        settings / options / solver); ``time_grid`` is fixed here.
    names : sequence of str
        Positive numeric fields of :class:`~needle_id.params.TissueParams`.
    time_grid : ndarray
        The frozen grid (e.g. ``result.time_s`` of an adaptive run).
    rel_step : float
        Relative parameter step delta, in (0, 0.1).
    central : bool
        Central differences (2 runs per field, error O(delta^2)); else forward
        differences from ``base`` (1 run per field, error O(delta)).
    base : SimulationResult, optional
        The run at ``tissue`` on ``time_grid`` (forward differences; made when missing).

    Returns
    -------
    list of ndarray
        One derivative series per name, at ``time_grid`` [m per unit of the field].
    """
    if not (0 < rel_step < 0.1):
        raise ParameterError(f"rel_step = {rel_step!r}: must lie in (0, 0.1)")
    if not central and base is None:
        base = simulate(needle, tissue, profile, *args, time_grid=time_grid, **kwargs)
    out = []
    for name in names:
        p = getattr(tissue, name)
        if not p > 0:
            raise ParameterError(f"tissue.{name} = {p!r}: sensitivities need a positive value")
        dp = rel_step * p
        up = simulate(needle, replace(tissue, **{name: p + dp}), profile, *args, time_grid=time_grid, **kwargs)
        if central:
            dn = simulate(needle, replace(tissue, **{name: p - dp}), profile, *args, time_grid=time_grid,
                          **kwargs)
            out.append((up.tip_deflection_m - dn.tip_deflection_m) / (2 * dp))
        else:
            out.append((up.tip_deflection_m - base.tip_deflection_m) / dp)
    return out


def simulate_sensitivities(needle: NeedleParams, tissue: TissueParams, profile: InsertionProfile,
                           *args: Any, rel_step: float = 1e-4, **kwargs: Any) -> Sensitivities:
    """Simulate and return d(tip deflection)/d(K_s, C_s) along the run.

    Parameters
    ----------
    needle, tissue, profile, *args, **kwargs
        As for :func:`~needle_id.model.simulate` (rotations, template, carrier,
        settings / options / solver).
    rel_step : float
        Relative parameter step delta of the central differences on the frozen grid.

    Returns
    -------
    Sensitivities
    """
    if not (0 < rel_step < 0.1):
        raise ParameterError(f"rel_step = {rel_step!r}: must lie in (0, 0.1)")
    if "time_grid" in kwargs:
        raise ParameterError("simulate_sensitivities chooses the time grid itself")
    base = simulate(needle, tissue, profile, *args, **kwargs)
    dks, dcs = grid_derivatives(needle, tissue, profile, ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2"),
                                base.time_s, *args, rel_step=rel_step, **kwargs)
    return Sensitivities(result=base, d_tip_d_Ks=dks, d_tip_d_Cs=dcs)
