"""Adapter for the ex-vivo human liver needle-insertion dataset.

Source: T. L. de Jong and J. Dankelman, "Dataset on force measurements of needle
insertions into two ex-vivo human livers", *Data in Brief* (2017),
DOI 10.1016/j.dib.2017.01.018, as re-packaged in ``amartsop/axial_force_dataset``
(folder ``share/``).  The folder is read **as it is**; nothing is ever written into
it (files are only opened for reading).

Layout (as found)
-----------------
``DataN/`` for N = 0 ... 42.

* ``Data0`` ... ``Data38`` -- 39 sampled insertions with an 18G trocar needle;
  ``Data0``-``Data19`` are liver 1, ``Data20``-``Data38`` liver 2.  Each folder holds
  ``time_force.csv`` and ``time_displacement.csv`` (no header, two columns: time,
  value; 1 kHz) and ``DataN.json`` (needle, tissue, sampling frequency).
* ``Data39`` ... ``Data42`` -- traces digitised from figures of other papers
  (``kind="digitised"``): irregular, repeated or non-monotonic abscissae, force and
  displacement digitised on separate time bases (or a depth--force curve), and JSON
  files whose names do not match their folder.  They are listed and can be read
  raw with :meth:`LiverTrial.load_traces`, but they have no phases.

Units
-----
Time is in seconds and force in newtons.  The upstream README says the
displacement is in metres, but the numbers reach about 85.3 at the deepest point of
an 85 mm insertion at 5 mm/s, so the column is in **millimetres**.
:meth:`LiverTrial.load` keeps the units as found (column ``position_mm``); every
derived quantity (:class:`LiverPhases`, :class:`LiverExperiment`) is in SI units.
The position is the stage displacement from its value at t = 0, not the depth below
the tissue surface.

Protocol visible in the data
----------------------------
Insertion at about 5 mm/s to about 85 mm, a hold of about a minute while the force
relaxes, then retraction at about 5 mm/s (negative force: friction only).  The stage
decelerates smoothly: in the last ~1.5 s before the plateau the speed decays from
5 mm/s to 0 with a slow creep of a few 0.1 mm, and the same at the end of the
retraction.

Phase detection (see :func:`detect_phases`)
-------------------------------------------
Only the displacement is used (the force, with its puncture peaks, plays no part).
The position is differentiated with a Savitzky--Golay filter; the cruise speed is
estimated from the data; motion segments are found by hysteresis thresholding of the
velocity (enter above ``enter_fraction`` x cruise, leave below ``exit_fraction`` x
cruise), short stalls are bridged and segments shorter than a minimum duration are
dropped.  The insertion is the forward segment with the largest travel; it ends
where the stage stops driving, at the start of the max-depth plateau.  The hold is
the plateau.  The retraction starts when the position leaves the plateau downward
and is the backward segment with the largest travel after the insertion.
"""

from __future__ import annotations

from ._files import read_metadata, DEFAULT_ROOT, ExperimentKind, LiverMetadata, N_SAMPLED, PhaseName, TrialKind
from .phases import LiverPhases, Phase, PhaseDetection, detect_phases
from .experiments import LiverExperiment, LiverTrial
from .dataset import LiverDataset, open_liver_dataset

__all__ = [
    "DEFAULT_ROOT",
    "N_SAMPLED",
    "ExperimentKind",
    "LiverDataset",
    "LiverExperiment",
    "LiverMetadata",
    "LiverPhases",
    "LiverTrial",
    "Phase",
    "PhaseDetection",
    "PhaseName",
    "TrialKind",
    "detect_phases",
    "open_liver_dataset",
    "read_metadata",
]
