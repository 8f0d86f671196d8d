"""Raw datasets: manifest, read-only loaders and validation (``docs/datasets.md``).

>>> from needle_id.data import open_dataset, validate_dataset
>>> ds = open_dataset("datasets/demo-gelatin")          # doctest: +SKIP
>>> print(validate_dataset(ds.root).format())           # doctest: +SKIP
"""

from .loaders import CSV_COLUMNS, Dataset, Experiment, FrameSource, open_dataset, read_table
from .manifest import EXPERIMENT_KINDS, SCHEMA_VERSION, CameraSpec, ExperimentSpec, Manifest, read_manifest
from .validation import ExperimentSummary, Issue, ValidationReport, validate_dataset

__all__ = [
    "open_dataset",
    "Dataset",
    "Experiment",
    "FrameSource",
    "read_table",
    "CSV_COLUMNS",
    "Manifest",
    "ExperimentSpec",
    "CameraSpec",
    "EXPERIMENT_KINDS",
    "SCHEMA_VERSION",
    "read_manifest",
    "validate_dataset",
    "ValidationReport",
    "ExperimentSummary",
    "Issue",
]
