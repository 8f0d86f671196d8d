"""Files of the liver-axial-force dataset: constants, metadata JSON, the sampled CSV readers."""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from ....errors import DatasetError

__all__ = ["read_metadata", "DEFAULT_ROOT", "ExperimentKind", "LiverMetadata", "N_SAMPLED", "PhaseName", "TrialKind"]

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


def read_metadata(folder: Path | str) -> LiverMetadata:
    """The metadata of one trial folder (``DataN``); a missing or unreadable JSON is a DatasetError."""
    return _read_metadata(Path(folder))
