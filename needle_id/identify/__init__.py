"""Identification of friction (LuGre), cutting (fracture mechanics) and relaxation models.

Array-level API (SI units): :func:`fit_lugre`, :func:`cutting_force_from_trials` +
:func:`fit_cutting`, :func:`fit_relaxation` + :func:`start_values_for_tissue` +
:func:`write_tissue_start_file`; dataset-level runners in :mod:`.runners`.

The names are imported on first use (PEP 562 ``__getattr__``): importing a submodule
such as :mod:`.problem` (the pipeline's configuration does, in every batch client)
no longer pulls in lmfit and ``scipy.stats`` through :mod:`.cutting`, 1.5-2.5 s of
every process that never fits.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._lazy import lazy_attributes

if TYPE_CHECKING:  # (also what the stage cache's code fingerprint follows for this package)
    from ._fitresult import FitResult, ParameterEstimate, markdown_report
    from .cutting import (
        CuttingData,
        CuttingFit,
        CuttingTrial,
        axial_cutting_force_N,
        cutting_force_from_trials,
        fit_cutting,
    )
    from .final_fit import TissueFit, fit_tissue
    from .friction import FrictionFit, fit_lugre, simulate_lugre_N
    from .problem import DeflectionMeasurement, DeflectionProblem, InsertionCondition, TissueModel
    from .relaxation import (
        RelaxationFit,
        fit_relaxation,
        start_values_for_tissue,
        write_tissue_start_file,
    )
    from .runners import run_cutting, run_friction, run_relaxation

#: Public name -> the submodule that defines it.
_SOURCES: dict[str, str] = {
    **dict.fromkeys(("FitResult", "ParameterEstimate", "markdown_report"), "._fitresult"),
    **dict.fromkeys(("CuttingData", "CuttingFit", "CuttingTrial", "axial_cutting_force_N",
                     "cutting_force_from_trials", "fit_cutting"), ".cutting"),
    **dict.fromkeys(("TissueFit", "fit_tissue"), ".final_fit"),
    **dict.fromkeys(("FrictionFit", "fit_lugre", "simulate_lugre_N"), ".friction"),
    **dict.fromkeys(("DeflectionMeasurement", "DeflectionProblem", "InsertionCondition", "TissueModel"),
                    ".problem"),
    **dict.fromkeys(("RelaxationFit", "fit_relaxation", "start_values_for_tissue",
                     "write_tissue_start_file"), ".relaxation"),
    **dict.fromkeys(("run_cutting", "run_friction", "run_relaxation"), ".runners"),
}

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


__getattr__, __dir__ = lazy_attributes(__name__, _SOURCES, __all__)
