"""Pipelines: stages as functions of their inputs, a content-addressed cache, a runner on Dask."""

from .cache import hash_files, stage_key
from .executor import DaskExecutor, SyncExecutor, make_executor
from .runner import Stage, StageContext, StageOutcome, run_stages

__all__ = ["Stage", "StageContext", "StageOutcome", "run_stages", "stage_key", "hash_files",
           "DaskExecutor", "SyncExecutor", "make_executor"]
