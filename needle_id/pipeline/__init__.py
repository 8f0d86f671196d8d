"""Pipelines: stages as functions of their inputs, a content-addressed cache, a runner."""

from .cache import hash_files, stage_key
from .runner import Stage, StageContext, StageOutcome, run_stages

__all__ = ["Stage", "StageContext", "StageOutcome", "run_stages", "stage_key", "hash_files"]
