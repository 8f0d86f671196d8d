"""The sub-commands of ``needle-id``; each module registers its parsers."""

from . import dataset, identify, simulate

#: modules whose ``add_parsers(subparsers)`` is called, in --help order
COMMAND_MODULES = (simulate, dataset, identify)

__all__ = ["COMMAND_MODULES"]
