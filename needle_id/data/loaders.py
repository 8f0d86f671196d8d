"""Read-only access to a raw dataset: :class:`Dataset`, :class:`Experiment`, images.

The CSV readers live in :mod:`needle_id.data.records`, the frame reader in
:mod:`needle_id.data.frames`; both are re-exported here.

Nothing here ever writes into the dataset folder.  Readers raise
:class:`~needle_id.errors.DatasetError` naming the file (and row or column) and
issue :class:`~needle_id.errors.DataWarning` s for suspicious but usable data.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import DatasetError
from ..params import NeedleParams, TemplateParams
from .manifest import EXPERIMENT_KINDS, ExperimentSpec, Manifest, read_manifest
from .records import CSV_COLUMNS, read_table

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

#: Image file name endings accepted in frame and calibration folders.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_CLIP_FRACTION = 0.01  # > 1 % of the pixels at 255


def list_images(folder: Path) -> list[Path]:
    """The images of a folder in natural order (``img2`` before ``img10``), as :class:`FrameSource`.

    Raises :class:`DatasetError` if there are none.
    """
    from .frames import natural_key  # the one ordering rule of needle_id.data.frames

    found = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
                   key=natural_key)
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
