"""needle-id: identify needle-tissue interaction models from lab recordings.

``needle_id.fit(dataset)`` runs the whole chain from Python (see :mod:`needle_id.api`);
``needle_id.diagnose(dataset)`` the sim-to-real gap diagnosis (see :mod:`needle_id.diagnose`).
"""

__version__ = "0.1.0"

__all__ = ["__version__", "fit", "DatasetFit", "diagnose"]


def __getattr__(name: str):      # lazy: importing needle_id stays cheap
    if name in ("fit", "DatasetFit"):
        from . import api

        return getattr(api, name)
    if name == "diagnose":       # the subpackage is callable: needle_id.diagnose(dataset, ...)
        import importlib

        return importlib.import_module(".diagnose", __name__)
    raise AttributeError(f"module 'needle_id' has no attribute {name!r}")
