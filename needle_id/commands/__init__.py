"""The sub-commands of ``needle-id``; each module registers its parsers."""

from . import batch, catalogue, dataset, diagnose, fit, identify, liver, shape, simulate, track

#: modules whose ``add_parsers(subparsers)`` is called, in --help order
COMMAND_MODULES = (fit, diagnose, batch, catalogue, simulate, dataset, identify, liver, shape, track)

__all__ = ["COMMAND_MODULES"]
