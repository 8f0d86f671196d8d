"""Read-only adapters for third-party data layouts.

An adapter reads a published dataset *as it is* (it never writes into the source
folder and never converts it to needle-id's own layout, see ``docs/datasets.md``)
and exposes its recordings as objects the identification pipelines can use.

Available adapters
------------------
:mod:`needle_id.data.adapters.liver`
    de Jong & Dankelman (2017), needle insertions into two ex-vivo human livers
    (``../shared/real/liver-axial-force``).
"""

from __future__ import annotations

from .liver import (
    LiverDataset,
    LiverExperiment,
    LiverMetadata,
    LiverPhases,
    LiverTrial,
    Phase,
    PhaseDetection,
    detect_phases,
    open_liver_dataset,
)

__all__ = [
    "LiverDataset",
    "LiverExperiment",
    "LiverMetadata",
    "LiverPhases",
    "LiverTrial",
    "Phase",
    "PhaseDetection",
    "detect_phases",
    "open_liver_dataset",
]
