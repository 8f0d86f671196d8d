"""needle-id: identify needle-tissue interaction models from lab recordings.

``needle_id.fit(dataset)`` runs the whole chain from Python (see :mod:`needle_id.api`).
"""

__version__ = "0.1.0"

__all__ = ["__version__", "fit", "DatasetFit"]


def __getattr__(name: str):      # lazy: importing needle_id stays cheap
    if name in ("fit", "DatasetFit"):
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'needle_id' has no attribute {name!r}")
