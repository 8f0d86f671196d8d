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


def _make_callable() -> None:
    """Let ``needle_id.diagnose(...)`` call :func:`diagnose` while ``needle_id.diagnose.*`` stays a package.

    ``needle_id/__init__.py`` then only needs ``from . import diagnose`` to expose the top-level name.
    """
    import sys
    import types

    class _CallablePackage(types.ModuleType):
        def __call__(self, *args, **kwargs):  # noqa: D401 - same as diagnose()
            return diagnose(*args, **kwargs)

    sys.modules[__name__].__class__ = _CallablePackage


_make_callable()
