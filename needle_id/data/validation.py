"""Validate a whole raw dataset and collect every problem into a :class:`ValidationReport`."""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import DatasetError, DataWarning
from .frame_checks import scan_frames, scan_images
from .frames import FrameSource
from .loaders import Dataset, Experiment
from .records import CSV_COLUMNS, read_table, truncation_issues
from .manifest import EXPERIMENT_KINDS, read_manifest

__all__ = ["Issue", "ExperimentSummary", "ValidationReport", "validate_dataset"]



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
