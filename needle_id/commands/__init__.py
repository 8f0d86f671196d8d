"""The sub-commands of ``needle-id``; each module registers its parsers."""

from . import dataset, diagnose, fit, identify, liver, simulate, track

#: modules whose ``add_parsers(subparsers)`` is called, in --help order
COMMAND_MODULES = (fit, simulate, dataset, identify, liver, track, diagnose)

__all__ = ["COMMAND_MODULES"]
