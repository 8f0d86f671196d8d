"""Reading the time-series records of a dataset (CSV, optionally gzipped) with their checks.

Exact columns per file kind, units in every column name, a strictly increasing
time column, no gaps, no saturation, no force offset before contact: a bad file
raises :class:`~needle_id.errors.DatasetError` naming the file, row and column;
suspicious but usable data gives a :class:`~needle_id.errors.DataWarning`.
"""

from __future__ import annotations

import codecs
import gzip
import io
import math
import os
import warnings
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import pandas as pd

from ..errors import DatasetError, DataWarning

__all__ = ["CSV_COLUMNS", "read_table", "truncation_issues", "SPAN_TOLERANCE_S", "DEPTH_TOLERANCE_MM"]

#: Exact columns of each CSV file kind (the file keys of the manifest).
CSV_COLUMNS: Mapping[str, tuple[str, ...]] = {
    "ft": ("time_s", "Fx_N", "Fy_N", "Fz_N", "Mx_Nm", "My_Nm", "Mz_Nm"),
    "robot": ("time_s", "position_mm", "velocity_mm_s", "rotation_deg"),
    "force": ("time_s", "indenter_position_mm", "force_N"),
    "frame_times": ("frame", "time_s"),
}

_UNITLESS = {"frame"}  # a count, the only column without a unit
_UNITS = ("s", "ms", "N", "Nm", "N_m", "mm", "mm_s", "m", "m_s", "deg", "rad", "Pa", "Hz", "px", "kg", "V")
_GAP_FACTOR = 3.0  # a time step > 3x the median step is a gap
_SATURATION_RUN = 10  # > 10 consecutive samples at max |value|
_OFFSET_WINDOW_S, _OFFSET_LIMIT_N = 0.2, 0.05


def _warn(path: Path, message: str) -> None:
    warning = DataWarning(f"{path}: {message}")
    warning.path = path  # type: ignore[attr-defined]  # lets validate_dataset report the file
    warnings.warn(warning, stacklevel=4)


def _has_unit(column: str) -> bool:
    return any(column.endswith("_" + u) and len(column) > len(u) + 1 for u in _UNITS)


def _read_bytes(path: Path) -> tuple[bytes, str]:
    """The (decompressed) bytes of a CSV file without a UTF-8 byte-order mark, and its text."""
    if not path.exists():
        raise DatasetError("file not found", path=path)
    if path.is_dir():
        raise DatasetError("is a folder, expected a CSV file", path=path)
    try:
        data = path.read_bytes()
        if path.name.endswith(".gz"):
            data = gzip.decompress(data)
    except (OSError, EOFError, zlib.error) as exc:
        raise DatasetError(f"cannot read or decompress the file: {exc}", path=path) from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise DatasetError("not a UTF-8 text (CSV) file", path=path) from None
    return (data[len(codecs.BOM_UTF8):] if data.startswith(codecs.BOM_UTF8) else data), text


def _parse(raw: bytes) -> pd.DataFrame:
    """The numbers of a CSV file (pandas' C parser; raises ``ValueError``/``ParserError``).

    Without ``skipinitialspace`` (which costs a third of the parse) the parser
    still reads numbers with spaces around them the same way; only a file it
    refuses (e.g. a quoted value after a space) is parsed again with it.
    """
    try:
        return pd.read_csv(io.BytesIO(raw), dtype=np.float64)
    except (ValueError, pd.errors.ParserError):
        return pd.read_csv(io.BytesIO(raw), dtype=np.float64, skipinitialspace=True)


def _where(text: str, row: int) -> str:
    """'row R (line L)' of the R-th (1-based) data row, counting blank lines in L."""
    seen = 0
    for lineno, line in enumerate(text.splitlines()[1:], start=2):
        if line.strip():
            seen += 1
            if seen == row:
                return f"row {row} (line {lineno})"
    return f"row {row}"


def _check_header(path: Path, columns: list[str], expected: tuple[str, ...]) -> None:
    for i, col in enumerate(columns):
        if col in columns[:i]:
            raise DatasetError(f"column '{col}' appears twice in the header", path=path)
    for col in columns:
        if col in expected:
            continue
        if col not in _UNITLESS and not _has_unit(col):
            like = [e for e in expected if e.split("_")[0].lower() == col.split("_")[0].lower()]
            hint = f"did you mean '{like[0]}'?" if like else f"expected {', '.join(expected)}"
            raise DatasetError(f"column '{col!s}' has no unit suffix (column names carry their unit, "
                               f"e.g. '_N', '_mm', '_s'); {hint}", path=path)
        raise DatasetError(f"unknown column '{col}'; expected exactly {', '.join(expected)}", path=path)
    for col in expected:
        if col not in columns:
            raise DatasetError(f"missing column '{col}'; expected {', '.join(expected)}", path=path)


def _diagnose(path: Path, text: str, columns: list[str]) -> NoReturn:
    """Find and raise the first unparsable, missing or non-finite value (slow path)."""
    row = 0
    for lineno, line in enumerate(text.splitlines()[1:], start=2):
        if not line.strip():
            continue
        row += 1
        fields = line.split(",")
        if len(fields) != len(columns):
            raise DatasetError(f"row {row} (line {lineno}): {len(fields)} values, expected "
                               f"{len(columns)} ({', '.join(columns)})", path=path)
        for col, raw in zip(columns, fields):
            token = raw.strip()
            where = f"row {row} (line {lineno}), column {col}"
            try:
                value = float(token)
            except ValueError:
                what = "empty value" if not token else f"cannot parse {token!r} as a number"
                raise DatasetError(f"{where}: {what}", path=path) from None
            if math.isnan(value):
                raise DatasetError(f"{where}: NaN (missing value)", path=path)
            if math.isinf(value):
                raise DatasetError(f"{where}: {token} (values must be finite)", path=path)
    raise DatasetError("cannot parse the file as CSV", path=path)


def _check_times(path: Path, text: str, t: np.ndarray, col: str = "time_s", *, gaps: bool = True) -> None:
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        if dt[i - 1] == 0:
            raise DatasetError(f"{_where(text, i + 1)}: duplicated {col} = {t[i]:.9g} (same as the "
                               "previous row)", path=path)
        raise DatasetError(f"{_where(text, i + 1)}: {col} = {t[i]:.9g} is smaller than the previous "
                           f"{t[i - 1]:.9g} ({col} must increase)", path=path)
    step = float(np.median(dt))
    big = np.flatnonzero(dt > _GAP_FACTOR * step) if gaps else ()
    if len(big):
        i = int(big[0])
        raise DatasetError(f"sampling gap of {dt[i]:.6g} s after {col} = {t[i]:.9g} ({_where(text, i + 1)}; "
                           f"next sample at {t[i + 1]:.9g}, median step {step:.6g} s)", path=path)


def _check_saturation(path: Path, df: pd.DataFrame, channels: tuple[str, ...]) -> None:
    for col in channels:
        a = np.abs(df[col].to_numpy())
        top = float(a.max())
        if top == 0.0:
            continue
        edges = np.diff(np.concatenate(([0], (a >= top * (1 - 1e-9)).astype(np.int8), [0])))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        k = int(np.argmax(ends - starts))
        if ends[k] - starts[k] > _SATURATION_RUN:
            _warn(path, f"channel {col} sits at its maximum |value| {top:.6g} for {ends[k] - starts[k]} "
                        f"consecutive samples from time_s = {df['time_s'].iloc[starts[k]]:.6g} "
                        "(sensor saturation?)")


def _check_offset(path: Path, df: pd.DataFrame) -> None:
    t = df["time_s"].to_numpy()
    mean = float(df["Fx_N"].to_numpy()[t <= t[0] + _OFFSET_WINDOW_S].mean())
    if abs(mean) > _OFFSET_LIMIT_N:
        _warn(path, f"mean Fx_N over the first {_OFFSET_WINDOW_S:g} s is {mean:.4g} N (|offset| > "
                    f"{_OFFSET_LIMIT_N:g} N before contact; is the sensor tared?)")


def read_table(path: str | os.PathLike[str], kind: str) -> pd.DataFrame:
    """Read and validate one CSV (or ``.csv.gz``) file of the given kind.

    Parameters
    ----------
    path : path-like
        The file.
    kind : {"ft", "robot", "force", "frame_times"}
        File kind; its exact columns are :data:`CSV_COLUMNS` ``[kind]``.

    Returns
    -------
    pandas.DataFrame
        The columns in the documented order, float64 (``frame`` as int64).

    Raises
    ------
    DatasetError
        Naming the file and the column, row or time of the problem.

    Warns
    -----
    DataWarning
        Sensor saturation (F/T and relaxation force), force offset before contact (F/T).
    """
    path = Path(path)
    expected = CSV_COLUMNS[kind]
    raw, text = _read_bytes(path)
    if not text.strip():
        raise DatasetError(f"empty file (expected the header {','.join(expected)} and data rows)", path=path)
    header = (text.split("\n", 1)[0].splitlines() or [""])[0]    # (the whole text's splitlines is slow)
    columns = [c.strip().strip('"') for c in header.split(",")]
    _check_header(path, columns, expected)
    try:
        df = _parse(raw)
    except (ValueError, pd.errors.ParserError):
        _diagnose(path, text, columns)
    if not isinstance(df.index, pd.RangeIndex) or df.shape[1] != len(columns):
        _diagnose(path, text, columns)
    if len(df) == 0:
        raise DatasetError("header only, no data rows", path=path)
    df.columns = columns
    if not np.isfinite(df.to_numpy()).all():
        _diagnose(path, text, columns)
    if len(df) < 2:
        raise DatasetError("only one data row (need at least two samples)", path=path)
    df = df[list(expected)]
    if kind == "frame_times":
        frame = df["frame"].to_numpy()
        wrong = np.flatnonzero((frame != np.round(frame)) | (frame < 0))
        if wrong.size:
            i = int(wrong[0])
            raise DatasetError(f"{_where(text, i + 1)}: frame = {frame[i]:g} is not a camera frame "
                               "number (an integer >= 0)", path=path)
        df["frame"] = frame.astype(np.int64)
        _check_times(path, text, frame.astype(float), "frame", gaps=False)
    # frame_times may skip camera frames (dropped or not kept): no gap check there
    _check_times(path, text, df["time_s"].to_numpy(), gaps=kind != "frame_times")
    if kind in ("ft", "force"):
        _check_saturation(path, df, expected[1:] if kind == "ft" else ("force_N",))
    if kind == "ft":
        _check_offset(path, df)
    return df.reset_index(drop=True)


#: Records of one experiment must end within this many seconds of the robot log (or 5 % of its span).
SPAN_TOLERANCE_S = 0.5
#: The robot log must reach the protocol's depth within this many mm.
DEPTH_TOLERANCE_MM = 1.0


def truncation_issues(exp: Any, spans: Mapping[str, tuple[float, float]],
                reach: Mapping[str, float]) -> list[DatasetError]:
    """Records cut short: each record's time span against the robot log's, and the robot
    log (or the indenter record) against the protocol's depth, velocity and durations.

    Parameters
    ----------
    exp : Experiment
        Gives ``kind``, ``settings`` and ``file(key)``.
    spans : mapping
        File key -> (first, last) time [s] of that record.
    reach : mapping
        File key -> largest position [mm] of the robot log or the indenter.
    """
    found: list[DatasetError] = []
    s = exp.settings
    if "robot" in spans:
        r0, r1 = spans["robot"]
        tol = max(SPAN_TOLERANCE_S, 0.05 * (r1 - r0))
        for key, (t0, t1) in spans.items():
            if key in ("robot", "frame_times"):     # frames: their count is checked against frame_times
                continue
            if t1 < r1 - tol or t0 > r0 + tol:
                found.append(DatasetError(
                    f"covers {t0:.3f}..{t1:.3f} s but the robot log covers {r0:.3f}..{r1:.3f} s "
                    "(truncated record?)", path=exp.file(key)))
            elif t1 > r1 + tol:
                found.append(DatasetError(
                    f"the robot log ends at {r1:.3f} s but this record runs to {t1:.3f} s "
                    "(truncated robot log?)", path=exp.file("robot")))
    key = "robot" if "robot" in spans else ("force" if "force" in spans else None)
    if key is None:
        return found
    t0, t1 = spans[key]
    depth = s.get("depth_mm")
    if exp.kind == "friction" and s.get("mean_depth_mm") is not None and s.get("amplitude_mm") is not None:
        depth = float(s["mean_depth_mm"]) + float(s["amplitude_mm"])
    if depth is not None and key in reach and reach[key] < float(depth) - DEPTH_TOLERANCE_MM:
        found.append(DatasetError(f"reaches {reach[key]:.3f} mm but the protocol's depth is {float(depth):g} mm "
                                  "(truncated record?)", path=exp.file(key)))
    need = None
    if exp.kind == "friction" and s.get("duration_s"):
        need = float(s["duration_s"])
    elif s.get("depth_mm") and s.get("velocity_mm_s"):
        need = float(s["depth_mm"]) / float(s["velocity_mm_s"]) + float(s.get("hold_s") or 0.0)
    if need is not None and (t1 - t0) < 0.95 * need - SPAN_TOLERANCE_S:
        found.append(DatasetError(f"covers {t1 - t0:.3f} s but the protocol needs at least {need:.3f} s "
                                  "(truncated record?)", path=exp.file(key)))
    return found
