"""Imported by the local Dask cluster's forkserver before it forks the workers.

Importing this module imports the stage code (:data:`needle_id.pipeline.worker.STAGE_MODULES`),
so every worker forked from the server starts with it in memory instead of importing it
again (see :func:`needle_id.pipeline.worker.forkserver_preload`).  It starts no thread:
a process that forks must have only one.
"""

from __future__ import annotations

from .worker import import_stage_code

__all__: list[str] = []

import_stage_code()
