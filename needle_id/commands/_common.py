"""Argument types shared by the sub-commands."""

from __future__ import annotations

import argparse
import math
from typing import Callable

__all__ = ["positive_float", "depth_list", "modes_arg"]


def positive_float(name: str) -> Callable[[str], float]:
    """argparse type: a number > 0 (the message names the option)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number > 0, got {text!r}")
        return value
    return parse


def depth_list(text: str) -> tuple[float, ...]:
    """argparse type: comma-separated depths in mm."""
    try:
        vals = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"rotations must be comma-separated depths in mm, got {text!r}") from None
    return vals


def modes_arg(text: str) -> int:
    """argparse type: number of Galerkin modes 1..8."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"modes must be an integer 1..8, got {text!r}") from None
    if not 1 <= n <= 8:
        raise argparse.ArgumentTypeError(f"modes must be in 1..8, got {n}")
    return n
