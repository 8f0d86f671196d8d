"""Where the real recordings are: ``$NEEDLE_ID_REAL``, else the first ``shared/real`` beside the
repository or above it (a worktree may sit deeper than the main checkout). Tests skip when absent."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["find_real", "REAL"]


def find_real() -> Path:
    """The folder of the real recordings (it may not exist)."""
    if os.environ.get("NEEDLE_ID_REAL"):
        return Path(os.environ["NEEDLE_ID_REAL"])
    repo = Path(__file__).resolve().parents[1]
    for up in repo.parents:
        if (up / "shared" / "real").is_dir():
            return up / "shared" / "real"
    return repo.parent / "shared" / "real"


REAL = find_real()
