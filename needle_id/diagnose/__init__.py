"""Sim-to-real gap diagnosis: where the model misses the data, which effect explains it, how far the gap closes.

``diagnose(dataset, fit_dir)`` returns a :class:`Diagnosis` (``.summary``,
``.to_pandas()``, ``.plot()``); :func:`write_diagnosis` writes the report
folder.  Method and catalogue: ``docs/diagnosis.md``.
"""

from .api import diagnose, run_diagnosis
from .attribution import Attribution, CandidateResult
from .effects import CATALOGUE, Effect, EffectParameter, get_effects, implemented_effects, pending_effects
from .model_adapter import ModelSpec
from .report import write_diagnosis
from .result import Diagnosis

__all__ = ["diagnose", "run_diagnosis", "Diagnosis", "Attribution", "CandidateResult", "CATALOGUE", "Effect",
           "EffectParameter", "get_effects", "implemented_effects", "pending_effects", "ModelSpec",
           "write_diagnosis"]
