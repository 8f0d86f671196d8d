"""Read-only access to a raw dataset: CSV readers, frames, :class:`Dataset`, :class:`Experiment`.

Nothing here ever writes into the dataset folder.  Readers raise
:class:`~needle_id.errors.DatasetError` naming the file (and row or column) and
issue :class:`~needle_id.errors.DataWarning` s for suspicious but usable data.
"""

from __future__ import annotations

import gzip
import io
import math
import os
import warnings
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import pandas as pd

from ..errors import DatasetError, DataWarning
from ..params import NeedleParams, TemplateParams
from .manifest import EXPERIMENT_KINDS, ExperimentSpec, Manifest, read_manifest

__all__ = [
    "CSV_COLUMNS",
    "IMAGE_EXTENSIONS",
    "read_table",
    "clipped_fraction",
    "list_images",
    "FrameSource",
    "Experiment",
    "Dataset",
    "open_dataset",
]

#: Exact columns of each CSV file kind (the file keys of the manifest).
CSV_COLUMNS: Mapping[str, tuple[str, ...]] = {
    "ft": ("time_s", "Fx_N", "Fy_N", "Fz_N", "Mx_Nm", "My_Nm", "Mz_Nm"),
    "robot": ("time_s", "position_mm", "velocity_mm_s", "rotation_deg"),
    "force": ("time_s", "indenter_position_mm", "force_N"),
    "frame_times": ("frame", "time_s"),
}
#: Image file name endings accepted in frame and calibration folders.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

_UNITLESS = {"frame"}  # a count, the only column without a unit
_UNITS = ("s", "ms", "N", "Nm", "N_m", "mm", "mm_s", "m", "m_s", "deg", "rad", "Pa", "Hz", "px", "kg", "V")
_GAP_FACTOR = 3.0  # a time step > 3x the median step is a gap
_SATURATION_RUN = 10  # > 10 consecutive samples at max |value|
_OFFSET_WINDOW_S, _OFFSET_LIMIT_N = 0.2, 0.05
_CLIP_FRACTION = 0.01  # > 1 % of the pixels at 255


def _warn(path: Path, message: str) -> None:
    warning = DataWarning(f"{path}: {message}")
    warning.path = path  # type: ignore[attr-defined]  # lets validate_dataset report the file
    warnings.warn(warning, stacklevel=4)


def _has_unit(column: str) -> bool:
    return any(column.endswith("_" + u) and len(column) > len(u) + 1 for u in _UNITS)


def _read_text(path: Path) -> str:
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
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise DatasetError("not a UTF-8 text (CSV) file", path=path) from None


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
    text = _read_text(path)
    if not text.strip():
        raise DatasetError(f"empty file (expected the header {','.join(expected)} and data rows)", path=path)
    header = text.splitlines()[0]
    columns = [c.strip().strip('"') for c in header.split(",")]
    _check_header(path, columns, expected)
    try:
        df = pd.read_csv(io.StringIO(text), dtype=np.float64, skipinitialspace=True)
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


def _decode_image(path: Path) -> np.ndarray:
    import cv2

    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise DatasetError(f"cannot read image: {exc}", path=path) from None
    img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
    if img is None:
        raise DatasetError("unreadable image (cannot decode; corrupt, truncated or not an image)", path=path)
    return img


def _gray(frame: np.ndarray) -> np.ndarray:
    import cv2

    if frame.ndim == 3:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return frame if frame.dtype == np.uint8 else cv2.convertScaleAbs(frame)


def list_images(folder: Path) -> list[Path]:
    """The images of a folder sorted by name; raises :class:`DatasetError` if there are none."""
    found = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
                   key=lambda p: p.name)
    if not found:
        raise DatasetError(f"empty folder: no images ({', '.join(IMAGE_EXTENSIONS)})", path=folder)
    return found


def clipped_fraction(image: np.ndarray) -> float:
    """Fraction of the pixels of a uint8 image at 255."""
    return float(np.count_nonzero(image == 255)) / image.size


# the one frame reader (natural order, one rule for damaged files): see needle_id/data/frames.py
from .frames import FrameSource  # noqa: E402


@dataclass(frozen=True)
class Experiment:
    """One experiment of a dataset (read-only view of its manifest entry and files).

    Parameters
    ----------
    spec : ExperimentSpec
        Its manifest entry.
    manifest_path : Path
        The manifest, named in error messages.
    """

    spec: ExperimentSpec
    manifest_path: Path

    @property
    def id(self) -> str:
        """Experiment id."""
        return self.spec.id

    @property
    def kind(self) -> str:
        """Experiment kind (``friction``, ``cutting``, ...)."""
        return self.spec.kind

    @property
    def settings(self) -> dict[str, Any]:
        """Settings in the manifest's units (a copy)."""
        return dict(self.spec.settings)

    @property
    def files(self) -> dict[str, Path | tuple[Path, ...]]:
        """File key -> absolute path (a tuple when ``images`` is a list)."""
        return dict(self.spec.files)

    def file(self, key: str) -> Path:
        """The path of file ``key``; raises :class:`DatasetError` if absent or missing on disk."""
        if key not in EXPERIMENT_KINDS[self.kind].files:
            raise DatasetError(f"experiment {self.id!r} ({self.kind}) has no '{key}' file",
                               path=self.manifest_path)
        path = self.spec.files[key]
        if isinstance(path, tuple):
            raise DatasetError(f"{self.spec.key}.files.{key} is a list of files", path=self.manifest_path)
        if not path.exists():
            raise DatasetError(f"file not found (referenced by {self.spec.key}.files.{key} of "
                               f"{self.manifest_path.name}, experiment {self.id!r})", path=path)
        return path

    def load_ft(self) -> pd.DataFrame:
        """Force/torque: ``time_s, Fx_N, Fy_N, Fz_N, Mx_Nm, My_Nm, Mz_Nm`` (validated)."""
        return read_table(self.file("ft"), "ft")

    def load_robot(self) -> pd.DataFrame:
        """Robot log: ``time_s, position_mm, velocity_mm_s, rotation_deg`` (validated)."""
        return read_table(self.file("robot"), "robot")

    def load_force(self) -> pd.DataFrame:
        """Relaxation: ``time_s, indenter_position_mm, force_N`` (validated)."""
        return read_table(self.file("force"), "force")

    def frame_times(self) -> pd.DataFrame:
        """Frame times ``frame, time_s`` in the camera's clock (validated)."""
        return read_table(self.file("frame_times"), "frame_times")

    def open_frames(self) -> FrameSource:
        """The insertion frames; their count must match the frame_times table."""
        source = FrameSource(self.file("frames"))
        n_times = len(self.frame_times())
        if len(source) != n_times:
            raise DatasetError(f"{len(source)} frames, but {self.file('frame_times').name} has {n_times} "
                               "rows (frame count does not match the frame_times table)", path=source.path)
        return source

    def images(self) -> list[Path]:
        """Calibration images: the folder's images sorted by name, or the listed files."""
        entry = self.spec.files.get("images")
        if entry is None:
            raise DatasetError(f"experiment {self.id!r} ({self.kind}) has no 'images'", path=self.manifest_path)
        if isinstance(entry, tuple):
            for p in entry:
                if not p.is_file():
                    raise DatasetError(f"image not found (listed in {self.spec.key}.files.images)", path=p)
            return list(entry)
        folder = self.file("images")
        if not folder.is_dir():
            return [folder]
        return list_images(folder)

    def plane_image(self) -> Path:
        """The calibration image whose board lies in the needle plane (``settings.plane_image``)."""
        images = self.images()
        name = self.spec.settings["plane_image"]
        for p in images:
            if p.name == name or str(p).endswith(os.sep + name.replace("/", os.sep)):
                return p
        raise DatasetError(f"{self.spec.key}.settings.plane_image: {name!r} is not one of the calibration "
                           f"images ({', '.join(p.name for p in images)})", path=self.manifest_path)


@dataclass(frozen=True)
class Dataset:
    """A raw dataset opened read-only (see ``docs/datasets.md``).

    Parameters
    ----------
    manifest : Manifest
        The parsed and checked manifest.
    """

    manifest: Manifest

    @property
    def name(self) -> str:
        """Dataset name from the manifest."""
        return self.manifest.name

    @property
    def root(self) -> Path:
        """The dataset folder."""
        return self.manifest.root

    @property
    def phantom(self) -> dict[str, Any]:
        """``tissue``, ``description``, ``youngs_modulus_Pa``, ``poisson_ratio`` (None if absent)."""
        return dict(self.manifest.phantom)

    def needle(self) -> NeedleParams:
        """The needle (SI units)."""
        if self.manifest.needle is None:
            raise DatasetError("the [needle] table is invalid", path=self.manifest.path)
        return self.manifest.needle

    def template(self) -> TemplateParams | None:
        """The grid template, or ``None`` without a ``[template]`` table."""
        return self.manifest.template

    def experiments(self, kind: str | None = None) -> list[Experiment]:
        """The experiments in manifest order, optionally only those of one kind."""
        if kind is not None and kind not in EXPERIMENT_KINDS:
            raise DatasetError(f"unknown experiment kind {kind!r}; expected one of {', '.join(EXPERIMENT_KINDS)}",
                               path=self.manifest.path)
        return [Experiment(e, self.manifest.path) for e in self.manifest.experiments
                if kind is None or e.kind == kind]

    def experiment(self, exp_id: str) -> Experiment:
        """The experiment with the given id."""
        for e in self.manifest.experiments:
            if e.id == exp_id:
                return Experiment(e, self.manifest.path)
        ids = ", ".join(e.id for e in self.manifest.experiments)
        raise DatasetError(f"no experiment with id {exp_id!r} (have: {ids})", path=self.manifest.path)

    def calibration(self) -> Experiment | None:
        """The calibration experiment named by ``camera.calibration``, or ``None``."""
        cid = self.manifest.camera.calibration
        return self.experiment(cid) if cid is not None else None


def open_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Open a raw dataset read-only: parse and check the manifest and that every file exists.

    Parameters
    ----------
    path : path-like
        The dataset folder (or its ``manifest.toml``).

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        Naming the manifest and key path, or the missing file.
    """
    manifest = read_manifest(path)
    for spec in manifest.experiments:
        exp = Experiment(spec, manifest.path)
        for key, value in spec.files.items():
            if isinstance(value, tuple):
                exp.images()
            else:
                exp.file(key)
    return Dataset(manifest)
