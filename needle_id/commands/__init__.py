"""The sub-commands of ``needle-id``; each module registers its parsers."""

from . import dataset, simulate

#: modules whose ``add_parsers(subparsers)`` is called, in --help order
COMMAND_MODULES = (simulate, dataset)

__all__ = ["COMMAND_MODULES"]
