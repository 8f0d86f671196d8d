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

import functools
import json
import re
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter

from needle_id.errors import DatasetError, DataWarning, ParameterError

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
]

DEFAULT_ROOT: Path = Path("../shared/real/liver-axial-force")
"""Default location of the dataset (relative to the working directory)."""

N_SAMPLED: int = 39
"""Number of sampled trials (``Data0`` ... ``Data38``)."""

_LIVER1_LAST = 19
_FORCE_FILE = "time_force.csv"
_DISP_FILE = "time_displacement.csv"
_NAME_RE = re.compile(r"^Data(\d+)$")

PhaseName = Literal["insertion", "hold", "retraction"]
ExperimentKind = Literal["cutting", "relaxation", "friction"]
TrialKind = Literal["sampled", "digitised"]

_PHASE_TO_KIND: dict[str, str] = {
    "insertion": "cutting",
    "hold": "relaxation",
    "retraction": "friction",
}
_KIND_TO_PHASE: dict[str, str] = {v: k for k, v in _PHASE_TO_KIND.items()}


# ---------------------------------------------------------------------------
# metadata
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LiverMetadata:
    """Metadata of one trial, from its JSON file.

    Attributes
    ----------
    needle_gauge : int or None
        Needle diameter as a gauge number (the JSON key ``"Needle Diameter"`` holds
        ``18``, i.e. 18G, not a length).
    tip_type : str or None
        Needle tip, e.g. ``"Trocar"`` or ``"Beveled"``.
    tip_angle_deg : float or None
        Tip angle as given (``0`` in every file, i.e. not reported).
    sampling_frequency_Hz : float or None
        Nominal sampling frequency (1000 Hz).  For the digitised traces this value
        is copied from the template and is meaningless.
    tissue : str
        Short tissue description, e.g. ``"Human Liver, Ex vivo"``.
    source_authors : str
        Authors of the source publication.
    source_doi : str
        DOI of the source publication.
    json_path : pathlib.Path
        The JSON file the metadata was read from.
    raw : dict
        The full parsed JSON record (read-only by convention).
    """

    needle_gauge: int | None
    tip_type: str | None
    tip_angle_deg: float | None
    sampling_frequency_Hz: float | None
    tissue: str
    source_authors: str
    source_doi: str
    json_path: Path
    raw: dict[str, Any] = field(repr=False, compare=False)


def _find_json(folder: Path) -> Path:
    """Return the trial's JSON file (its name need not match the folder)."""
    preferred = folder / f"{folder.name}.json"
    if preferred.is_file():
        return preferred
    candidates = sorted(folder.glob("*.json"))
    if not candidates:
        raise DatasetError("no metadata JSON file in the trial folder", path=folder)
    return candidates[0]


def _as_float(value: Any) -> float | None:
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _read_metadata(folder: Path) -> LiverMetadata:
    """Parse a trial's JSON metadata.

    Raises
    ------
    DatasetError
        If the file is missing, is not valid JSON or is not an object of objects.
    """
    path = _find_json(folder)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read metadata: {exc}", path=path) from exc
    except json.JSONDecodeError as exc:
        raise DatasetError(f"invalid JSON (line {exc.lineno}): {exc.msg}", path=path) from exc
    if not isinstance(doc, dict) or len(doc) != 1 or not isinstance(next(iter(doc.values())), dict):
        raise DatasetError("expected one top-level record {\"DataN\": {...}}", path=path)
    rec: dict[str, Any] = next(iter(doc.values()))
    needle = rec.get("Needle Characteristics", {}) or {}
    tissue = rec.get("Tissue Characteristics", {}) or {}
    meas = rec.get("Measurements", {}) or {}
    source = rec.get("Source", {}) or {}
    desc = tissue.get("Tissue Description", {}) or {}

    def _join(key: str) -> str:
        val = desc.get(key, [])
        return " ".join(str(v) for v in val) if isinstance(val, list) else str(val)

    parts = [p for p in (" ".join(x for x in (_join("Animal"), _join("Organ/Location")) if x),
                         _join("State"), _join("Name")) if p]
    gauge = needle.get("Needle Diameter")
    return LiverMetadata(
        needle_gauge=int(gauge) if isinstance(gauge, (int, float)) else None,
        tip_type=str(needle["Tip Type"]) if "Tip Type" in needle else None,
        tip_angle_deg=_as_float(needle.get("Tip Angle")),
        sampling_frequency_Hz=_as_float(meas.get("Sampling Frequency")),
        tissue=", ".join(parts) if parts else str(tissue.get("Tissue Type", "")),
        source_authors=str(source.get("Author", "")).strip(" ,"),
        source_doi=str(source.get("DOI", "")),
        json_path=path,
        raw=rec,
    )


# ---------------------------------------------------------------------------
# reading and validating the sampled CSV files
# ---------------------------------------------------------------------------
def _read_two_columns(path: Path) -> np.ndarray:
    """Read a header-less two-column numeric CSV file into an ``(n, 2)`` array.

    Raises
    ------
    DatasetError
        Naming the file (and the 1-based line) when the file is missing, empty,
        has the wrong number of columns, or holds a missing or non-numeric value.
    """
    if not path.is_file():
        raise DatasetError("file is missing", path=path)
    try:
        df = pd.read_csv(path, header=None, names=["time", "value"], dtype=np.float64,
                         skipinitialspace=True, engine="c")
    except pd.errors.EmptyDataError as exc:
        raise DatasetError("file is empty", path=path) from exc
    except pd.errors.ParserError as exc:
        raise DatasetError(f"malformed CSV: {exc}", path=path) from exc
    except (ValueError, TypeError):
        # a non-numeric cell: find the line
        raw = pd.read_csv(path, header=None, names=["time", "value"], dtype=str,
                          skipinitialspace=True, keep_default_na=False)
        num = raw.apply(pd.to_numeric, errors="coerce")
        bad = np.flatnonzero(num.isna().to_numpy().any(axis=1))
        if bad.size:
            i = int(bad[0])
            raise DatasetError(f"line {i + 1}: non-numeric value {raw.iloc[i].tolist()!r}",
                               path=path) from None
        raise DatasetError("cannot parse numeric CSV", path=path) from None
    except OSError as exc:
        raise DatasetError(f"cannot read: {exc}", path=path) from exc
    if len(df) == 0:
        raise DatasetError("file has no data rows", path=path)
    arr = df.to_numpy(dtype=np.float64)
    finite = np.isfinite(arr)
    if not finite.all():
        i = int(np.flatnonzero(~finite.all(axis=1))[0])
        col = "time" if not finite[i, 0] else "value"
        raise DatasetError(f"line {i + 1}: missing or non-finite {col} ({arr[i].tolist()})",
                           path=path)
    dt = np.diff(arr[:, 0])
    nonmono = np.flatnonzero(dt <= 0.0)
    if nonmono.size:
        i = int(nonmono[0]) + 1
        raise DatasetError(
            f"line {i + 1}: time is not strictly increasing "
            f"({arr[i, 0]!r} s after {arr[i - 1, 0]!r} s on line {i})", path=path)
    return arr


def _stamp(path: Path) -> tuple[int, int]:
    try:
        st = path.stat()
    except OSError:
        return (-1, -1)
    return (st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _read_sampled_cached(folder: str, _stamps: tuple[tuple[int, int], ...]
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read and cross-check both CSV files of a sampled trial (cached on mtime/size)."""
    fpath = Path(folder) / _FORCE_FILE
    xpath = Path(folder) / _DISP_FILE
    xa = _read_two_columns(xpath)
    fa = _read_two_columns(fpath)
    if len(xa) != len(fa):
        raise DatasetError(
            f"has {len(fa)} rows but {xpath.name} has {len(xa)}: the time columns differ",
            path=fpath)
    dt = float(np.median(np.diff(fa[:, 0]))) if len(fa) > 1 else 1.0
    mismatch = np.flatnonzero(np.abs(fa[:, 0] - xa[:, 0]) > 1e-3 * dt)
    if mismatch.size:
        i = int(mismatch[0])
        raise DatasetError(
            f"line {i + 1}: time {fa[i, 0]!r} s differs from {xa[i, 0]!r} s on the same "
            f"line of {xpath.name}: the time columns of the two files must agree",
            path=fpath)
    t, x, f = fa[:, 0].copy(), xa[:, 1].copy(), fa[:, 1].copy()
    for a in (t, x, f):
        a.setflags(write=False)
    return t, x, f


# ---------------------------------------------------------------------------
# phases
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PhaseDetection:
    """Settings of the displacement-based phase detector.

    Attributes
    ----------
    smooth_window_s : float
        Length of the Savitzky--Golay window (quadratic) used to differentiate the
        position [s].  0.2 s takes the encoder quantisation noise (~0.02 mm rms)
        down to ~0.12 mm/s rms on the velocity.
    enter_fraction : float
        A motion segment must exceed this fraction of the cruise speed somewhere.
    exit_fraction : float
        A motion segment extends while the speed stays above this fraction of the
        cruise speed (hysteresis; ``exit_fraction < enter_fraction``).  It decides
        where the insertion ends (the plateau start) and the retraction ends.
    merge_gap_s : float
        Stalls shorter than this inside a motion are bridged [s].
    min_motion_s : float
        Motion segments shorter than this are ignored [s].
    min_hold_s : float
        The hold must last at least this long [s].
    cruise_speed_m_s : float or None
        Cruise speed [m/s]; ``None`` estimates it from the data (median speed over
        the samples faster than half the 99th-percentile speed).
    """

    smooth_window_s: float = 0.2
    enter_fraction: float = 0.5
    exit_fraction: float = 0.05
    merge_gap_s: float = 0.5
    min_motion_s: float = 1.0
    min_hold_s: float = 1.0
    cruise_speed_m_s: float | None = None

    def __post_init__(self) -> None:
        if not self.smooth_window_s > 0:
            raise ParameterError(f"smooth_window_s must be > 0, got {self.smooth_window_s}")
        if not 0 < self.exit_fraction < self.enter_fraction < 1.5:
            raise ParameterError("need 0 < exit_fraction < enter_fraction < 1.5, got "
                                 f"{self.exit_fraction}, {self.enter_fraction}")
        for name in ("merge_gap_s", "min_motion_s", "min_hold_s"):
            if getattr(self, name) < 0:
                raise ParameterError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.cruise_speed_m_s is not None and not self.cruise_speed_m_s > 0:
            raise ParameterError(f"cruise_speed_m_s must be > 0, got {self.cruise_speed_m_s}")


@dataclass(frozen=True)
class Phase:
    """One phase of a trial.

    Attributes
    ----------
    name : {"insertion", "hold", "retraction"}
        Phase name.
    start_index, end_index : int
        First and last sample of the phase (inclusive; adjacent phases share their
        boundary sample).
    start_s, end_s : float
        Start and end time [s].
    start_m, end_m : float
        Stage position at the start and end [m].
    velocity_m_s : float
        Mean velocity [m/s]: the median of the smoothed derivative over the phase
        (robust to the acceleration ramps and to encoder noise).
    """

    name: str
    start_index: int
    end_index: int
    start_s: float
    end_s: float
    start_m: float
    end_m: float
    velocity_m_s: float

    @property
    def duration_s(self) -> float:
        """Phase duration [s]."""
        return self.end_s - self.start_s

    @property
    def slice(self) -> slice:
        """Index slice of the phase samples (``end_index`` included)."""
        return slice(self.start_index, self.end_index + 1)


@dataclass(frozen=True)
class LiverPhases:
    """Insertion, hold and retraction of one trial.

    Attributes
    ----------
    trial : str
        Trial name (``"DataN"``) or a free label.
    insertion, hold, retraction : Phase
        The three phases, in this order in time.
    max_depth_m : float
        Depth of the max-depth plateau [m]: the median stage position over the hold.
    cruise_speed_m_s : float
        Cruise speed used for the thresholds [m/s] (estimated or given).
    retraction_truncated : bool
        True when the record ends while the needle is still retracting.
    extra_motions : int
        Number of motion segments other than the insertion and the retraction
        (e.g. a small forward move after the retraction).
    """

    trial: str
    insertion: Phase
    hold: Phase
    retraction: Phase
    max_depth_m: float
    cruise_speed_m_s: float
    retraction_truncated: bool = False
    extra_motions: int = 0

    def __iter__(self) -> Iterator[Phase]:
        return iter((self.insertion, self.hold, self.retraction))

    def phase(self, name: str) -> Phase:
        """Return the phase called ``name`` (``insertion``, ``hold``, ``retraction``)."""
        if name not in _PHASE_TO_KIND:
            raise ParameterError(f"unknown phase {name!r}; expected one of {list(_PHASE_TO_KIND)}")
        return getattr(self, name)

    def to_pandas(self) -> pd.DataFrame:
        """One row per phase.

        Returns
        -------
        pandas.DataFrame
            Indexed by phase name, columns ``start_s, end_s, duration_s, start_m,
            end_m, velocity_m_s, start_index, end_index, max_depth_m``
            (``max_depth_m`` is the same on every row); ``attrs`` holds ``trial``,
            ``cruise_speed_m_s``, ``retraction_truncated`` and ``extra_motions``.
        """
        rows = [{"phase": p.name, "start_s": p.start_s, "end_s": p.end_s,
                 "duration_s": p.duration_s, "start_m": p.start_m, "end_m": p.end_m,
                 "velocity_m_s": p.velocity_m_s, "start_index": p.start_index,
                 "end_index": p.end_index, "max_depth_m": self.max_depth_m} for p in self]
        df = pd.DataFrame(rows).set_index("phase")
        df.attrs.update(trial=self.trial, cruise_speed_m_s=self.cruise_speed_m_s,
                        retraction_truncated=self.retraction_truncated,
                        extra_motions=self.extra_motions)
        return df


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) index pairs of the True runs of ``mask``."""
    m = np.concatenate(([False], mask, [False])).astype(np.int8)
    d = np.diff(m)
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def _motion_segments(v: np.ndarray, on: float, off: float, gap_n: int, min_n: int
                     ) -> list[tuple[int, int]]:
    """Hysteresis segments of ``v > off`` containing ``v > on``, stalls bridged."""
    runs = [(a, b) for a, b in _runs(v > off) if np.max(v[a:b + 1]) > on]
    merged: list[tuple[int, int]] = []
    for a, b in runs:
        if merged and a - merged[-1][1] - 1 <= gap_n:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    return [(a, b) for a, b in merged if b - a + 1 >= min_n]


def detect_phases(time_s: np.ndarray, position_mm: np.ndarray, *,
                  settings: PhaseDetection | None = None, trial: str = "",
                  source: object = None) -> LiverPhases:
    """Detect the insertion, hold and retraction phases from the displacement.

    Parameters
    ----------
    time_s : numpy.ndarray
        Sample times [s], strictly increasing, uniformly sampled.
    position_mm : numpy.ndarray
        Stage position [mm] (the unit of the dataset).
    settings : PhaseDetection, optional
        Detector settings; defaults to ``PhaseDetection()``.
    trial : str, optional
        Label stored in the result.
    source : object, optional
        File named in error messages and warnings.

    Returns
    -------
    LiverPhases
        The three phases (SI units).

    Raises
    ------
    DatasetError
        If no insertion, no retraction after it, or no hold of at least
        ``settings.min_hold_s`` is found.

    Warns
    -----
    DataWarning
        If the stage moves during the hold, or the position drifts off the plateau.

    Notes
    -----
    The force plays no part: puncture peaks cannot disturb the detection.
    """
    cfg = settings or PhaseDetection()
    label = str(source or trial or "phase detection")
    t = np.asarray(time_s, dtype=np.float64)
    x = np.asarray(position_mm, dtype=np.float64)
    if t.ndim != 1 or t.shape != x.shape:
        raise DatasetError(f"time and position must be 1-D of equal length, got "
                           f"{t.shape} and {x.shape}", path=source)
    n = t.size
    if n < 10:
        raise DatasetError(f"too few samples ({n}) to detect phases", path=source)
    dt = float(np.median(np.diff(t)))
    win = max(5, round(cfg.smooth_window_s / dt) | 1)  # odd, > polyorder
    if win > n:
        win = n if n % 2 else n - 1
    v = savgol_filter(x, win, 2, deriv=1, delta=dt, mode="interp")  # mm/s

    if cfg.cruise_speed_m_s is not None:
        cruise = cfg.cruise_speed_m_s * 1e3
    else:
        speed = np.abs(v)
        q = float(np.quantile(speed, 0.99))
        if not q > 0:
            raise DatasetError("the stage never moves: cannot detect phases", path=source)
        cruise = float(np.median(speed[speed > 0.5 * q]))
    on, off = cfg.enter_fraction * cruise, cfg.exit_fraction * cruise
    gap_n = round(cfg.merge_gap_s / dt)
    min_n = max(1, round(cfg.min_motion_s / dt))
    fwd = _motion_segments(v, on, off, gap_n, min_n)
    bwd = _motion_segments(-v, on, off, gap_n, min_n)
    if not fwd:
        raise DatasetError(f"no insertion found (no forward motion faster than "
                           f"{on:.3g} mm/s for {cfg.min_motion_s} s)", path=source)
    ins = max(fwd, key=lambda s: x[s[1]] - x[s[0]])
    later = [s for s in bwd if s[0] >= ins[1]]
    if not later:
        raise DatasetError("no retraction found after the insertion", path=source)
    ret = max(later, key=lambda s: x[s[0]] - x[s[1]])
    i0, i1, i2, i3 = ins[0], ins[1], ret[0], ret[1]
    # the hysteresis segment includes the last/first sample above the exit threshold;
    # the plateau starts right after the insertion and ends right before the retraction
    i1 = min(i1 + 1, i2)
    i2 = max(i2 - 1, i1)
    if t[i2] - t[i1] < cfg.min_hold_s:
        raise DatasetError(f"hold between insertion and retraction lasts "
                           f"{t[i2] - t[i1]:.3g} s < {cfg.min_hold_s} s", path=source)
    others = [s for s in fwd + bwd if s not in (ins, ret)]
    inside = [s for s in others if s[0] > i1 and s[1] < i2]
    if inside:
        warnings.warn(f"{label}: {len(inside)} motion segment(s) during the hold "
                      f"(first at t = {t[inside[0][0]]:.3f} s)", DataWarning, stacklevel=2)
    hold_x = x[i1:i2 + 1]
    depth_mm = float(np.median(hold_x))
    drift = float(np.quantile(np.abs(hold_x - depth_mm), 0.99))  # robust to glitches
    if drift > 1.0:
        warnings.warn(f"{label}: position leaves the hold plateau by {drift:.3g} mm "
                      "(99th percentile)", DataWarning, stacklevel=2)
    truncated = bool(i3 == n - 1 and -v[-1] > off)

    def _phase(name: str, a: int, b: int) -> Phase:
        return Phase(name=name, start_index=int(a), end_index=int(b),
                     start_s=float(t[a]), end_s=float(t[b]),
                     start_m=float(x[a]) * 1e-3, end_m=float(x[b]) * 1e-3,
                     velocity_m_s=float(np.median(v[a:b + 1])) * 1e-3)

    return LiverPhases(
        trial=trial,
        insertion=_phase("insertion", i0, i1),
        hold=_phase("hold", i1, i2),
        retraction=_phase("retraction", i2, i3),
        max_depth_m=depth_mm * 1e-3,
        cruise_speed_m_s=cruise * 1e-3,
        retraction_truncated=truncated,
        extra_motions=len(others),
    )


# ---------------------------------------------------------------------------
# experiments
# ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LiverExperiment:
    """One phase of a trial, as an experiment for the force pipelines.

    Attributes
    ----------
    trial : str
        Trial name (``"DataN"``).
    kind : {"cutting", "relaxation", "friction"}
        ``"cutting"`` is the insertion (cutting + friction), ``"relaxation"`` the
        hold, ``"friction"`` the retraction (friction only, negative force).
    phase : {"insertion", "hold", "retraction"}
        The phase it comes from.
    time_s : numpy.ndarray
        Sample times [s] (trial clock, not rebased; read-only).
    position_m : numpy.ndarray
        Stage position [m] (read-only).
    force_N : numpy.ndarray
        Axial force [N] as measured (read-only).
    velocity_m_s : float
        Phase mean velocity [m/s] (about +5e-3 insertion, 0 hold, -5e-3 retraction).
    depth_m : float
        Max depth of the trial (the hold plateau) [m].
    liver : int
        1 or 2.
    """

    trial: str
    kind: str
    phase: str
    time_s: np.ndarray = field(repr=False)
    position_m: np.ndarray = field(repr=False)
    force_N: np.ndarray = field(repr=False)
    velocity_m_s: float
    depth_m: float
    liver: int

    @property
    def duration_s(self) -> float:
        """Duration [s]."""
        return float(self.time_s[-1] - self.time_s[0])

    def to_pandas(self) -> pd.DataFrame:
        """Return the samples as a DataFrame ``time_s, position_m, force_N``."""
        return pd.DataFrame({"time_s": self.time_s, "position_m": self.position_m,
                             "force_N": self.force_N})


def _ro(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------------------
# trials and dataset
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LiverTrial:
    """One folder ``DataN`` of the dataset.

    Attributes
    ----------
    name : str
        Folder name, ``"DataN"``.
    index : int
        N.
    kind : {"sampled", "digitised"}
        ``"sampled"`` for the 39 de Jong & Dankelman recordings (Data0-38),
        ``"digitised"`` for the traces digitised from other papers (Data39-42).
    liver : int or None
        1 (Data0-19) or 2 (Data20-38); ``None`` for digitised traces.
    folder : pathlib.Path
        The trial folder (only ever read).
    metadata : LiverMetadata or None
        Parsed JSON metadata; ``None`` only for a digitised trace whose JSON cannot
        be read (``problem`` says why).
    problem : str or None
        Why a digitised trace's metadata could not be read.
    """

    name: str
    index: int
    kind: str
    liver: int | None
    folder: Path
    metadata: LiverMetadata | None
    problem: str | None = None

    @property
    def force_path(self) -> Path:
        """``time_force.csv`` of this trial."""
        return self.folder / _FORCE_FILE

    @property
    def displacement_path(self) -> Path:
        """``time_displacement.csv`` of this trial."""
        return self.folder / _DISP_FILE

    def _require_sampled(self, what: str) -> None:
        if self.kind != "sampled":
            raise DatasetError(
                f"{what} needs a sampled recording; {self.name} is a trace digitised from a "
                "figure of another paper (irregular, non-monotonic abscissae, force and "
                "displacement on separate time bases): use load_traces()", path=self.folder)

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._require_sampled("load()")
        stamps = (_stamp(self.force_path), _stamp(self.displacement_path))
        return _read_sampled_cached(str(self.folder), stamps)

    def load(self) -> pd.DataFrame:
        """Read and validate the trial.

        Returns
        -------
        pandas.DataFrame
            Columns ``time_s`` [s], ``position_mm`` [mm] (units as found: the
            upstream README says metres, but the values reach ~85.3 for an 85 mm
            insertion) and ``force_N`` [N], one row per sample.

        Raises
        ------
        DatasetError
            Naming the file (and line) if a file is missing or empty, holds a
            missing or non-numeric value, its time is not strictly increasing, or the
            time columns of the two files disagree; also for digitised traces.

        Warns
        -----
        DataWarning
            If the sampling interval disagrees with the JSON sampling frequency.
        """
        t, x, f = self._arrays()
        fs = self.metadata.sampling_frequency_Hz if self.metadata else None
        if fs and t.size > 1:
            dt = float(np.median(np.diff(t)))
            if abs(dt * fs - 1.0) > 0.01:
                warnings.warn(f"{self.force_path}: sampling interval {dt:.6g} s disagrees with "
                              f"{fs:g} Hz in the metadata", DataWarning, stacklevel=2)
        return pd.DataFrame({"time_s": t.copy(), "position_mm": x.copy(), "force_N": f.copy()})

    def phases(self, settings: PhaseDetection | None = None) -> LiverPhases:
        """Detect the insertion, hold and retraction phases.

        Parameters
        ----------
        settings : PhaseDetection, optional
            Detector settings.

        Returns
        -------
        LiverPhases

        Raises
        ------
        DatasetError
            For unreadable files, digitised traces, or when a phase is not found.
        """
        t, x, _ = self._arrays()
        return detect_phases(t, x, settings=settings, trial=self.name,
                             source=self.displacement_path)

    def experiment(self, phase: str, settings: PhaseDetection | None = None) -> LiverExperiment:
        """One phase as an experiment for the force pipelines.

        Parameters
        ----------
        phase : str
            ``"insertion"``, ``"hold"`` or ``"retraction"``; or the experiment kind
            ``"cutting"``, ``"relaxation"`` or ``"friction"``.
        settings : PhaseDetection, optional
            Detector settings.

        Returns
        -------
        LiverExperiment
            ``kind`` ``"cutting"`` (insertion), ``"relaxation"`` (hold) or
            ``"friction"`` (retraction), with read-only SI arrays.
        """
        name = _KIND_TO_PHASE.get(phase, phase)
        if name not in _PHASE_TO_KIND:
            raise ParameterError(f"unknown phase {phase!r}; expected one of "
                                 f"{list(_PHASE_TO_KIND) + list(_KIND_TO_PHASE)}")
        t, x, f = self._arrays()
        ph = detect_phases(t, x, settings=settings, trial=self.name,
                           source=self.displacement_path)
        p = ph.phase(name)
        sl = p.slice
        return LiverExperiment(
            trial=self.name, kind=_PHASE_TO_KIND[name], phase=name,
            time_s=_ro(t[sl]), position_m=_ro(x[sl] * 1e-3), force_N=_ro(f[sl]),
            velocity_m_s=p.velocity_m_s, depth_m=ph.max_depth_m, liver=int(self.liver or 0))

    def experiments(self, settings: PhaseDetection | None = None) -> dict[str, LiverExperiment]:
        """All three experiments, keyed by kind (``cutting``, ``relaxation``, ``friction``)."""
        return {k: self.experiment(k, settings) for k in _KIND_TO_PHASE}

    def load_traces(self) -> dict[str, pd.DataFrame]:
        """Read the raw CSV files of the trial, without validation or unit conversion.

        Meant for the digitised traces (Data39-42), whose abscissae are irregular,
        repeated or non-monotonic and whose force and displacement were digitised
        separately.  Column names come from the JSON (``time``, ``displacement``,
        ``force``); values are as digitised, units not asserted (the upstream README
        says metres for Data41/42).

        Returns
        -------
        dict of str to pandas.DataFrame
            Keyed by file name.

        Raises
        ------
        DatasetError
            Naming the file if one cannot be read or parsed.
        """
        meas = (self.metadata.raw.get("Measurements", {}) if self.metadata else {}) or {}
        files = list(meas.get("Files Names", [])) or sorted(p.name for p in self.folder.glob("*.csv"))
        indep = list(meas.get("Indepedent Variables", []))
        dep = list(meas.get("Depedent Variables", []))

        def _col(label: str, default: str) -> str:
            return label.split()[0].lower() if label else default

        out: dict[str, pd.DataFrame] = {}
        for k, fname in enumerate(files):
            path = self.folder / fname
            if not path.is_file():
                raise DatasetError("file is missing", path=path)
            names = [_col(indep[k] if k < len(indep) else "", "x"),
                     _col(dep[k] if k < len(dep) else "", "y")]
            if names[0] == names[1]:
                names = ["x", "y"]
            try:
                df = pd.read_csv(path, header=None, names=names, dtype=np.float64,
                                 skipinitialspace=True)
            except (ValueError, pd.errors.ParserError, OSError) as exc:
                raise DatasetError(f"cannot read digitised trace: {exc}", path=path) from exc
            out[fname] = df
        return out


@dataclass(frozen=True)
class LiverDataset:
    """The dataset folder and its trials.

    Iterating over it, or ``len()``, covers the sampled trials only.

    Attributes
    ----------
    root : pathlib.Path
        The dataset folder (only ever read).
    all_trials : tuple of LiverTrial
        Every ``DataN`` folder, sorted by N.
    """

    root: Path
    all_trials: tuple[LiverTrial, ...] = field(repr=False)

    def trials(self, kind: Literal["sampled", "digitised", "all"] = "sampled"
               ) -> tuple[LiverTrial, ...]:
        """Trials of one kind, sorted by index.

        Parameters
        ----------
        kind : {"sampled", "digitised", "all"}
            ``"sampled"`` (default) gives the 39 recordings Data0-38.
        """
        if kind == "all":
            return self.all_trials
        if kind not in ("sampled", "digitised"):
            raise ParameterError(f"kind must be 'sampled', 'digitised' or 'all', got {kind!r}")
        return tuple(tr for tr in self.all_trials if tr.kind == kind)

    def trial(self, name: str | int) -> LiverTrial:
        """Return one trial by name (``"Data5"``) or index (``5``).

        Raises
        ------
        DatasetError
            If there is no such trial.
        """
        key = f"Data{name}" if isinstance(name, int) else str(name)
        for tr in self.all_trials:
            if tr.name == key:
                return tr
        raise DatasetError(f"no trial {key!r} (have {self.all_trials[0].name}..."
                           f"{self.all_trials[-1].name})" if self.all_trials else
                           f"no trial {key!r}", path=self.root)

    def __iter__(self) -> Iterator[LiverTrial]:
        return iter(self.trials())

    def __len__(self) -> int:
        return len(self.trials())


def open_liver_dataset(root: Path | str = DEFAULT_ROOT) -> LiverDataset:
    """Open the liver dataset folder and list its trials.

    Parameters
    ----------
    root : path-like
        The ``liver-axial-force`` folder.

    Returns
    -------
    LiverDataset

    Raises
    ------
    DatasetError
        If the folder does not exist or holds no ``DataN`` folder, or the JSON of a
        sampled trial is unreadable (a digitised trace's unreadable JSON is recorded
        in ``LiverTrial.problem`` instead).
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError("dataset folder not found", path=root)
    found: list[tuple[int, Path]] = []
    for p in root.iterdir():
        m = _NAME_RE.match(p.name)
        if m and p.is_dir():
            found.append((int(m.group(1)), p))
    if not found:
        raise DatasetError("no DataN trial folders", path=root)
    trials: list[LiverTrial] = []
    for idx, folder in sorted(found):
        if idx < N_SAMPLED:
            trials.append(LiverTrial(name=folder.name, index=idx, kind="sampled",
                                     liver=1 if idx <= _LIVER1_LAST else 2, folder=folder,
                                     metadata=_read_metadata(folder)))
        else:
            try:
                meta, problem = _read_metadata(folder), None
            except DatasetError as exc:
                meta, problem = None, str(exc)
            trials.append(LiverTrial(name=folder.name, index=idx, kind="digitised", liver=None,
                                     folder=folder, metadata=meta, problem=problem))
    return LiverDataset(root=root, all_trials=tuple(trials))
