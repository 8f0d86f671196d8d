"""Command line interface: ``needle-id <command> ...``.

Every command exits 0 on success and prints a one-line ``needle-id: error:``
message with a non-zero exit code on bad input.  The sub-commands live in
:mod:`needle_id.commands`.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from . import __version__
from .errors import NeedleIdError

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``needle-id``."""
    from .commands import COMMAND_MODULES

    parser = argparse.ArgumentParser(
        prog="needle-id",
        description=("Identify the parameters of the two-body needle-tissue model from lab "
                     "recordings, and simulate insertions with it."),
    )
    parser.add_argument("--version", action="version", version=f"needle-id {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in COMMAND_MODULES:
        module.add_parsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except NeedleIdError as exc:
        print(f"needle-id: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"needle-id: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
