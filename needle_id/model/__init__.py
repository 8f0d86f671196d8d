"""The two-body needle model: modes, Galerkin tables, force laws, simulator.

The names are imported on first use (PEP 562 ``__getattr__``): a process that only
needs :mod:`.settings` (a batch client checking a pipeline file) does not load numba,
the simulator's kernels and ``scipy.optimize``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._lazy import lazy_attributes

if TYPE_CHECKING:  # (also what the stage cache's code fingerprint follows for this package)
    from .bicycle import BicycleFit, bicycle_deflection, fit_bicycle
    from .forces import cutting_components_N, cutting_force_N, entry_factor, lugre_response, lugre_steady_N_m
    from .modes import MAX_MODES, ModeSet, beta_roots, mode_set
    from .profile import InsertionProfile, RotationSchedule
    from .result import SimulationResult
    from .settings import DEFAULT_STEP_M, ModelOptions, SimulationSettings, SolverSettings
    from .sensitivity import Sensitivities, simulate_sensitivities
    from .simulator import simulate, simulate_constant_velocity

#: Public name -> the submodule that defines it.
_SOURCES: dict[str, str] = {
    **dict.fromkeys(("BicycleFit", "bicycle_deflection", "fit_bicycle"), ".bicycle"),
    **dict.fromkeys(("cutting_components_N", "cutting_force_N", "entry_factor", "lugre_response",
                     "lugre_steady_N_m"), ".forces"),
    **dict.fromkeys(("MAX_MODES", "ModeSet", "beta_roots", "mode_set"), ".modes"),
    **dict.fromkeys(("InsertionProfile", "RotationSchedule"), ".profile"),
    "SimulationResult": ".result",
    **dict.fromkeys(("DEFAULT_STEP_M", "ModelOptions", "SimulationSettings", "SolverSettings"), ".settings"),
    **dict.fromkeys(("Sensitivities", "simulate_sensitivities"), ".sensitivity"),
    **dict.fromkeys(("simulate", "simulate_constant_velocity"), ".simulator"),
}

__all__ = [
    "MAX_MODES",
    "ModeSet",
    "beta_roots",
    "mode_set",
    "InsertionProfile",
    "RotationSchedule",
    "SimulationResult",
    "SimulationSettings",
    "ModelOptions",
    "SolverSettings",
    "DEFAULT_STEP_M",
    "simulate",
    "simulate_constant_velocity",
    "Sensitivities",
    "simulate_sensitivities",
    "cutting_force_N",
    "cutting_components_N",
    "entry_factor",
    "lugre_response",
    "lugre_steady_N_m",
    "BicycleFit",
    "bicycle_deflection",
    "fit_bicycle",
]


__getattr__, __dir__ = lazy_attributes(__name__, _SOURCES, __all__)
