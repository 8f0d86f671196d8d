"""Identification of friction (LuGre), cutting (fracture mechanics) and relaxation models.

Array-level API (SI units): :func:`fit_lugre`, :func:`cutting_force_from_trials` +
:func:`fit_cutting`, :func:`fit_relaxation` + :func:`start_values_for_tissue` +
:func:`write_tissue_start_file`; dataset-level runners in :mod:`.runners`.
"""

from ._fitresult import FitResult, ParameterEstimate, markdown_report
from .cutting import (
    CuttingData,
    CuttingFit,
    CuttingTrial,
    axial_cutting_force_N,
    cutting_force_from_trials,
    fit_cutting,
)
from .friction import FrictionFit, fit_lugre, simulate_lugre_N
from .relaxation import (
    RelaxationFit,
    fit_relaxation,
    start_values_for_tissue,
    write_tissue_start_file,
)
from .final_fit import TissueFit, fit_tissue
from .problem import DeflectionMeasurement, DeflectionProblem, InsertionCondition, TissueModel
from .runners import run_cutting, run_friction, run_relaxation

__all__ = [
    "TissueFit",
    "fit_tissue",
    "DeflectionMeasurement",
    "DeflectionProblem",
    "InsertionCondition",
    "TissueModel",
    "CuttingData",
    "CuttingFit",
    "CuttingTrial",
    "FitResult",
    "FrictionFit",
    "ParameterEstimate",
    "RelaxationFit",
    "axial_cutting_force_N",
    "cutting_force_from_trials",
    "fit_cutting",
    "fit_lugre",
    "fit_relaxation",
    "markdown_report",
    "run_cutting",
    "run_friction",
    "run_relaxation",
    "simulate_lugre_N",
    "start_values_for_tissue",
    "write_tissue_start_file",
]
