"""needle-id: identify needle-tissue interaction models from lab recordings."""

__version__ = "0.1.0"

__all__ = ["__version__"]
