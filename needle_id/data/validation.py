"""Validate a whole raw dataset and collect every problem into a :class:`ValidationReport`."""

from __future__ import annotations

import os
import struct
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import DatasetError, DataWarning
from .avi import avi_frame_chunks
from .frames import FrameSource, decode_image, to_gray
from .loaders import Dataset, Experiment, clipped_fraction
from .records import CSV_COLUMNS, read_table, truncation_issues
from .manifest import EXPERIMENT_KINDS, read_manifest

__all__ = ["Issue", "ExperimentSummary", "ValidationReport", "validate_dataset"]

_CLIP_FRACTION = 0.01
_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_SIGNATURES = {".png": b"\x89PNG\r\n\x1a\n", ".jpg": b"\xff\xd8", ".jpeg": b"\xff\xd8", ".bmp": b"BM"}


@dataclass(frozen=True)
class Issue:
    """One error or warning: the file (relative to the dataset folder) and the message."""

    file: str
    message: str
    experiment: str | None = None


@dataclass(frozen=True)
class ExperimentSummary:
    """Summary row of one experiment.

    Parameters
    ----------
    id, kind : str
        Experiment id and kind.
    duration_s : float or None
        Longest time span of its CSV files.
    rates_Hz : mapping
        File key -> sampling rate from the median time step [Hz].
    n_frames : int or None
        Insertion frames (counted) or calibration images.
    settings : str
        ``key=value`` summary of the settings.
    n_errors, n_warnings : int
        Problems found in this experiment.
    """

    id: str
    kind: str
    duration_s: float | None
    rates_Hz: Mapping[str, float] = field(hash=False)
    n_frames: int | None
    settings: str
    n_errors: int = 0
    n_warnings: int = 0


@dataclass(frozen=True)
class ValidationReport:
    """Everything :func:`validate_dataset` found.

    Parameters
    ----------
    root : Path
        The dataset folder.
    name : str or None
        Dataset name (None when the manifest is unreadable).
    errors, warnings : tuple of Issue
        Problems that make data unusable, and suspicious but usable data.
    experiments : tuple of ExperimentSummary
        One row per experiment the manifest describes validly.
    """

    root: Path
    name: str | None
    errors: tuple[Issue, ...]
    warnings: tuple[Issue, ...]
    experiments: tuple[ExperimentSummary, ...]

    @property
    def ok(self) -> bool:
        """True when there are no errors (warnings allowed)."""
        return not self.errors

    def to_pandas(self) -> pd.DataFrame:
        """The per-experiment summary as a table (one ``rate_<file>_Hz`` column per file kind)."""
        keys = [k for k in ("ft", "robot", "force", "frame_times")
                if any(k in s.rates_Hz for s in self.experiments)]
        rows = [dict(id=s.id, kind=s.kind, duration_s=s.duration_s,
                     **{f"rate_{k}_Hz": s.rates_Hz.get(k) for k in keys},
                     n_frames=s.n_frames, n_errors=s.n_errors, n_warnings=s.n_warnings, settings=s.settings)
                for s in self.experiments]
        columns = ["id", "kind", "duration_s", *[f"rate_{k}_Hz" for k in keys], "n_frames", "n_errors",
                   "n_warnings", "settings"]
        return pd.DataFrame(rows, columns=columns)

    def format(self) -> str:
        """A readable multi-line summary: experiments, errors, warnings and the verdict."""
        lines = [f"dataset {self.name or '?'} ({self.root})"]
        if self.experiments:
            head = ("id", "kind", "duration", "rates [Hz]", "frames", "status", "settings")
            rows = []
            for s in self.experiments:
                rates = ", ".join(f"{k} {v:.4g}" for k, v in s.rates_Hz.items()) or "-"
                status = "ok" if not (s.n_errors or s.n_warnings) else (
                    f"{s.n_errors} error(s)" if s.n_errors else f"{s.n_warnings} warning(s)")
                rows.append((s.id, s.kind, "-" if s.duration_s is None else f"{s.duration_s:.3f} s", rates,
                             "-" if s.n_frames is None else str(s.n_frames), status, s.settings))
            widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head) - 1)]
            for r in [head, *rows]:
                lines.append("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[-1])
        for title, issues in (("errors", self.errors), ("warnings", self.warnings)):
            if issues:
                lines.append(f"{title} ({len(issues)}):")
                lines.extend(f"  {i.file}: {i.message}" for i in issues)
        verdict = "OK" if self.ok else "INVALID"
        lines.append(f"{verdict}: {len(self.experiments)} experiment(s), {len(self.errors)} error(s), "
                     f"{len(self.warnings)} warning(s)")
        return "\n".join(lines)


class _Collector:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.errors: list[Issue] = []
        self.warnings: list[Issue] = []

    def rel(self, path: Any) -> str:
        if path is None:
            return str(self.root)
        try:
            return Path(path).relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    def error(self, exc: DatasetError | OSError, exp: str | None) -> None:
        path = getattr(exc, "path", None) if isinstance(exc, DatasetError) else getattr(exc, "filename", None)
        message = str(exc)
        prefix = f"{path}: "
        if path is not None and message.startswith(prefix):
            message = message[len(prefix):]
        self.errors.append(Issue(self.rel(path), message, exp))

    def warning(self, record: warnings.WarningMessage, exp: str | None) -> None:
        path = getattr(record.message, "path", None)
        message = str(record.message)
        if path is not None and message.startswith(f"{path}: "):
            message = message[len(f"{path}: "):]
        self.warnings.append(Issue(self.rel(path), message, exp))


def _header_size(path: Path) -> tuple[int, int] | None:
    """(height, width) from a PNG/JPEG/BMP header without decoding; None for other formats."""
    suffix = path.suffix.lower()
    if suffix not in _SIGNATURES:
        return None
    with open(path, "rb") as fh:
        head = fh.read(1 << 18)
    if not head.startswith(_SIGNATURES[suffix]):
        raise DatasetError(f"unreadable image (not a {suffix[1:].upper()} file)", path=path)
    try:
        if suffix == ".png":
            w, h = struct.unpack(">II", head[16:24])
            return int(h), int(w)
        if suffix == ".bmp":
            w, h = struct.unpack("<ii", head[18:26])
            return abs(int(h)), int(w)
        i = 2
        while i + 9 <= len(head):
            marker = head[i + 1]
            if head[i] != 0xFF:
                break
            if marker == 0xFF:
                i += 1
            elif marker in _SOF:
                h, w = struct.unpack(">HH", head[i + 5:i + 9])
                return int(h), int(w)
            elif marker == 0x01 or 0xD0 <= marker <= 0xD8:
                i += 2
            else:
                i += 2 + struct.unpack(">H", head[i + 2:i + 4])[0]
    except struct.error:
        pass
    raise DatasetError("unreadable image (corrupt header)", path=path)


def _check_image(path: Path, image: np.ndarray, index: int, clipped: list[tuple[Path, int, float]]) -> None:
    fraction = clipped_fraction(image)
    if fraction > _CLIP_FRACTION:
        clipped.append((path, index, fraction))


def _warn_clipped(where: Path, clipped: list[tuple[Path, int, float]], checked: int) -> None:
    if clipped:
        path, index, fraction = clipped[0]
        w = DataWarning(f"{where}: {len(clipped)} of {checked} checked frame(s) clipped (> 1% of the pixels "
                        f"at 255), e.g. frame {index} ({path.name}): {100 * fraction:.1f}%")
        w.path = where  # type: ignore[attr-defined]
        warnings.warn(w, stacklevel=2)


def scan_images(paths: list[Path], shape_of: Path, edge: int | None) -> tuple[tuple[int, int], int]:
    """Check the headers of all images, decode the first/last ``edge`` (all if None).

    Returns the common ``(height, width)`` and the number of images; raises
    :class:`DatasetError` for unreadable images or different sizes.
    """
    shape: tuple[int, int] | None = None
    clipped: list[tuple[Path, int, float]] = []
    checked = 0
    for i, path in enumerate(paths):
        decode = edge is None or i < edge or i >= len(paths) - edge
        image = decode_image(path) if decode else None
        size = image.shape[:2] if image is not None else _header_size(path)
        if size is None:
            image = decode_image(path)
            size = image.shape[:2]
        if shape is None:
            shape = size
        elif size != shape:
            raise DatasetError(f"image is {size[1]}x{size[0]} pixels, the first {paths[0].name} is "
                               f"{shape[1]}x{shape[0]} (frames of different sizes)", path=path)
        if image is not None and decode:
            checked += 1
            _check_image(path, image, i, clipped)
    _warn_clipped(shape_of, clipped, checked)
    assert shape is not None
    return shape, len(paths)


def scan_frames(source: FrameSource, edge: int = 3) -> tuple[tuple[int, int], int]:
    """Count the frames of ``source`` and decode the first and last ``edge`` of them.

    An AVI file's frames are counted from its chunk headers (:mod:`needle_id.data.avi`:
    no frame is decoded beyond the first and last ``edge``; the tracking stage decodes
    them all and names any frame it cannot); other videos are counted by grabbing every
    frame.  Returns ``(shape, n_frames)``; raises :class:`DatasetError` for unreadable,
    truncated or differently sized frames.
    """
    if not source.is_video:
        return scan_images(list(source.files), source.path, edge)
    info = avi_frame_chunks(source.path) if source.path.suffix.lower() == ".avi" else None
    if info is not None and info.announced == len(source) and info.complete <= len(source):
        return _scan_indexed_video(source, info.complete, edge)
    cap = source.capture()
    clipped: list[tuple[Path, int, float]] = []
    n = checked = 0
    try:
        while cap.grab():
            if n < edge or n >= len(source) - edge:
                ok, frame = cap.retrieve()
                if not ok or frame is None:
                    raise DatasetError(f"cannot decode frame {n} (corrupt video?)", path=source.path)
                checked += 1
                _check_image(source.path, _checked_frame(source, frame, n), n, clipped)
            n += 1
    finally:
        cap.release()
    if n < len(source):
        raise DatasetError(f"truncated video: only {n} of {len(source)} frames readable", path=source.path)
    _warn_clipped(source.path, clipped, checked)
    return source.shape, n


def _checked_frame(source: FrameSource, frame: np.ndarray, n: int) -> np.ndarray:
    image = to_gray(frame)
    if image.shape[:2] != source.shape:
        raise DatasetError(f"frame {n} is {image.shape[1]}x{image.shape[0]} pixels, the first "
                           f"{source.shape[1]}x{source.shape[0]} (frames of different sizes)", path=source.path)
    return image


def _scan_indexed_video(source: FrameSource, complete: int, edge: int) -> tuple[tuple[int, int], int]:
    """:func:`scan_frames` of a video whose complete frames were counted from its container."""
    if complete < len(source):
        raise DatasetError(f"truncated video: only {complete} of {len(source)} frames readable",
                           path=source.path)
    n = len(source)
    wanted = sorted(set(range(min(edge, n))) | set(range(max(n - edge, 0), n)))
    clipped: list[tuple[Path, int, float]] = []
    cap = source.capture()
    try:
        pos = 0
        for i in wanted:
            if i != pos:
                cap.set(1, i)                       # cv2.CAP_PROP_POS_FRAMES
            ok, frame = cap.read()
            if not ok or frame is None:
                raise DatasetError(f"cannot decode frame {i} (corrupt video?)", path=source.path)
            _check_image(source.path, _checked_frame(source, frame, i), i, clipped)
            pos = i + 1
    finally:
        cap.release()
    _warn_clipped(source.path, clipped, len(wanted))
    return source.shape, n


def _settings_text(settings: Mapping[str, Any]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:g}"
        if isinstance(v, tuple):
            return "[" + ",".join(fmt(x) for x in v) + "]"
        return str(v)
    return ", ".join(f"{k}={fmt(v)}" for k, v in settings.items())


def _check_experiment(ds: Dataset, exp: Experiment, out: _Collector, edge: int,
                      shapes: dict[str, tuple[tuple[int, int], Path]]) -> ExperimentSummary:
    n_err, n_warn = len(out.errors), len(out.warnings)
    rates: dict[str, float] = {}
    duration: float | None = None
    n_frames: int | None = None
    n_times: int | None = None
    spans: dict[str, tuple[float, float]] = {}
    reach: dict[str, float] = {}
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        for key in EXPERIMENT_KINDS[exp.kind].files:
            try:
                if key in CSV_COLUMNS:
                    table = read_table(exp.file(key), key)
                    t = table["time_s"].to_numpy()
                    spans[key] = (float(t[0]), float(t[-1]))
                    for col in ("position_mm", "indenter_position_mm"):
                        if col in table:
                            reach[key] = float(np.nanmax(table[col].to_numpy(float)))
                    rates[key] = 1.0 / float(np.median(np.diff(t)))
                    if key == "frame_times":
                        n_times = len(t)
                    else:
                        duration = max(duration or 0.0, float(t[-1] - t[0]))
                elif key == "frames":
                    shape, n_frames = scan_frames(FrameSource(exp.file(key)), edge)
                    shapes[exp.id] = (shape, exp.file(key))
                elif key == "images":
                    images = exp.images()
                    shape, n_frames = scan_images(images, images[0].parent, None)
                    shapes[exp.id] = (shape, images[0].parent)
                    exp.plane_image()
            except (DatasetError, OSError) as exc:
                out.error(exc, exp.id)
        for exc in truncation_issues(exp, spans, reach):
            out.error(exc, exp.id)
        if n_frames is not None and n_times is not None and exp.kind == "insertion" and n_frames != n_times:
            out.error(DatasetError(f"{n_frames} frames, but {exp.file('frame_times').name} has {n_times} rows "
                                   "(frame count does not match the frame_times table)",
                                   path=exp.file("frames")), exp.id)
        if exp.kind == "insertion" and exp.settings.get("template") and ds.template() is None:
            w = DataWarning(f"{ds.manifest.path}: {exp.spec.key}.settings.template = true but the manifest "
                            "has no [template] table")
            w.path = ds.manifest.path  # type: ignore[attr-defined]
            warnings.warn(w, stacklevel=1)
    for record in records:
        if issubclass(record.category, DataWarning):
            out.warning(record, exp.id)
        else:
            warnings.warn_explicit(record.message, record.category, record.filename, record.lineno)
    return ExperimentSummary(exp.id, exp.kind, duration, rates, n_frames, _settings_text(exp.settings),
                             len(out.errors) - n_err, len(out.warnings) - n_warn)


def validate_dataset(path: str | os.PathLike[str], *, edge_frames: int = 3) -> ValidationReport:
    """Load every experiment and file of a dataset and collect all problems.

    Parameters
    ----------
    path : path-like
        The dataset folder (or its ``manifest.toml``).
    edge_frames : int
        Video frames are all counted but only the first and last ``edge_frames``
        are decoded and checked; image folders: all headers are checked (sizes),
        the first and last ``edge_frames`` images decoded.  Calibration images
        are all decoded.

    Returns
    -------
    ValidationReport
        Never raises for problems of the dataset; reads nothing but the dataset
        and writes nothing.
    """
    root = Path(path).absolute()
    root = root.parent if root.is_file() else root
    out = _Collector(root)
    manifest_errors: list[DatasetError] = []
    try:
        manifest = read_manifest(root, errors=manifest_errors)
    except DatasetError as exc:
        out.error(exc, None)
        return ValidationReport(root, None, tuple(out.errors), (), ())
    for exc in manifest_errors:
        out.error(exc, None)
    ds = Dataset(manifest)
    shapes: dict[str, tuple[tuple[int, int], Path]] = {}
    summaries = [_check_experiment(ds, exp, out, edge_frames, shapes) for exp in ds.experiments()]
    calib = manifest.camera.calibration
    if calib in shapes:
        size = shapes[calib][0]
        for exp in ds.experiments("insertion"):
            if exp.id in shapes and shapes[exp.id][0] != size:
                (h, w), where = shapes[exp.id]
                out.warnings.append(Issue(out.rel(where), f"frames are {w}x{h} pixels, the calibration "
                                          f"images ({calib}) {size[1]}x{size[0]}", exp.id))
    return ValidationReport(root, manifest.name, tuple(out.errors), tuple(out.warnings), tuple(summaries))
