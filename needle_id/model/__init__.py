"""The two-body needle model: modes, Galerkin tables, force laws, simulator."""

from .bicycle import BicycleFit, bicycle_deflection, fit_bicycle
from .forces import cutting_components_N, cutting_force_N, entry_factor, lugre_response, lugre_steady_N_m
from .modes import MAX_MODES, ModeSet, beta_roots, mode_set
from .profile import InsertionProfile, RotationSchedule
from .result import SimulationResult
from .settings import DEFAULT_STEP_M, ModelOptions, SimulationSettings, SolverSettings
from .sensitivity import Sensitivities, simulate_sensitivities
from .simulator import simulate, simulate_constant_velocity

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
