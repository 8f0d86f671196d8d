"""Provenance records: package versions, git commit, input hashes."""

from __future__ import annotations

import hashlib
import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable

__all__ = ["file_sha256", "provenance"]


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def _git_commit() -> str | None:
    root = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def provenance(inputs: Iterable[str | Path] = ()) -> dict:
    """Versions of needle-id and its key dependencies, git commit, time and input hashes."""
    from importlib.metadata import PackageNotFoundError, version

    from .. import __version__

    deps = {}
    for name in ("numpy", "scipy", "pandas", "lmfit", "numba", "opencv-python-headless", "matplotlib"):
        try:
            deps[name] = version(name)
        except PackageNotFoundError:
            deps[name] = None
    return dict(
        package="needle-id", package_version=__version__, git_commit=_git_commit(),
        python=sys.version.split()[0], platform=platform.platform(), dependencies=deps,
        created_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        inputs={str(p): file_sha256(p) for p in inputs},
    )
