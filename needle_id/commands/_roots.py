"""The folder of a real-data command: given, from an environment variable, or a default."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import DatasetError

__all__ = ["resolve_root"]


def resolve_root(root: str | os.PathLike | None, env: str, default: Path) -> Path:
    """``root``, else ``$env``, else ``default``; a missing folder is a :class:`DatasetError` saying which.

    Independent of where needle-id is installed.
    """
    if root is not None:
        path, how = Path(root), "given"
    elif os.environ.get(env):
        path, how = Path(os.environ[env]), f"from ${env}"
    else:
        path, how = default, f"default; pass ROOT or set ${env}"
    if not path.is_dir():
        raise DatasetError(f"no such folder ({how})", path=path)
    return path
