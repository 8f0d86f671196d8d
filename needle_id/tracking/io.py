"""Frame sources for the tracker: a video file or a folder of images.

Both yield ``(frame_index, gray uint8 image)`` and check that every frame has the
same size; any unreadable, truncated or inconsistent input raises
:class:`needle_id.errors.DatasetError` naming the file.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Protocol, runtime_checkable

import cv2
import numpy as np

from ..errors import DatasetError

__all__ = ["FrameSource", "VideoSource", "ImageFolderSource", "open_frame_source", "IMAGE_SUFFIXES",
           "to_gray"]

#: file name endings read as images (case-insensitive)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv")


@runtime_checkable
class FrameSource(Protocol):
    """What the tracker needs from a frame source (also met by ``needle_id.data``)."""

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]: ...


def to_gray(image: np.ndarray) -> np.ndarray:
    """Convert a BGR/BGRA/gray image of any integer or float type to gray ``uint8``."""
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code) if image.shape[2] in (3, 4) else image[..., 0]
    if image.dtype != np.uint8:
        if image.dtype == np.uint16:
            image = (image >> 8).astype(np.uint8)
        else:
            image = np.clip(image, 0, 255).astype(np.uint8)
    return image


def _natural_key(path: Path) -> list[object]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


@dataclass(frozen=True)
class ImageFolderSource:
    """Frames stored as image files in one folder, in natural order (``img2`` before ``img10``).

    Parameters
    ----------
    path : Path
        The folder.
    """

    path: Path
    files: tuple[Path, ...] = ()
    shape: tuple[int, int] = (0, 0)

    @classmethod
    def open(cls, path: str | os.PathLike) -> "ImageFolderSource":
        """Open a folder; raises :class:`DatasetError` if it holds no readable image."""
        root = Path(path)
        if not root.is_dir():
            raise DatasetError("not a folder of images", path=root)
        files = sorted((p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                       key=_natural_key)
        if not files:
            raise DatasetError(f"no image files ({', '.join(IMAGE_SUFFIXES)}) in the folder", path=root)
        first = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
        if first is None:
            raise DatasetError("unreadable or truncated image", path=files[0])
        return cls(root, tuple(files), tuple(first.shape[:2]))  # type: ignore[arg-type]

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for i, f in enumerate(self.files):
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise DatasetError("unreadable or truncated image", path=f)
            if img.shape[:2] != self.shape:
                raise DatasetError(f"frame size {img.shape[1]}x{img.shape[0]} differs from the first frame "
                                   f"({self.shape[1]}x{self.shape[0]}, {self.files[0].name})", path=f)
            yield i, to_gray(img)


@dataclass(frozen=True)
class VideoSource:
    """Frames of a video file decoded with OpenCV.

    A video that decodes fewer frames than its header announces (truncated file)
    raises :class:`DatasetError` when the iteration reaches the end.
    """

    path: Path
    n_frames: int = 0
    shape: tuple[int, int] = (0, 0)
    fps: float = 0.0

    @classmethod
    def open(cls, path: str | os.PathLike) -> "VideoSource":
        """Open a video; raises :class:`DatasetError` if it cannot be decoded."""
        p = Path(path)
        if not p.is_file():
            raise DatasetError("video file not found", path=p)
        cap = cv2.VideoCapture(str(p))
        try:
            if not cap.isOpened():
                raise DatasetError("unreadable video (OpenCV cannot open it)", path=p)
            n = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            ok, frame = cap.read()
            if not ok or frame is None:
                raise DatasetError("unreadable or truncated video: no frame can be decoded", path=p)
        finally:
            cap.release()
        return cls(p, max(n, 1), tuple(frame.shape[:2]), fps)  # type: ignore[arg-type]

    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        cap = cv2.VideoCapture(str(self.path))
        i = 0
        try:
            while True:
                ok, frame = cap.read()
                if not ok or frame is None:
                    break
                if frame.shape[:2] != self.shape:
                    raise DatasetError(f"frame {i} has size {frame.shape[1]}x{frame.shape[0]}, the first "
                                       f"{self.shape[1]}x{self.shape[0]}", path=self.path)
                yield i, to_gray(frame)
                i += 1
        finally:
            cap.release()
        # container frame counts of some codecs are approximate: allow 2 % (at least 1 frame)
        if i < self.n_frames - max(1, int(0.02 * self.n_frames)):
            raise DatasetError(f"truncated video: decoded {i} of the {self.n_frames} frames its header "
                               "announces", path=self.path)


def open_frame_source(path: str | os.PathLike) -> VideoSource | ImageFolderSource:
    """Open a video file or an image folder as a frame source.

    Raises
    ------
    DatasetError
        If the path is missing, of an unknown type, empty or unreadable.
    """
    p = Path(path)
    if p.is_dir():
        return ImageFolderSource.open(p)
    if not p.exists():
        raise DatasetError("input not found (expected a video file or a folder of images)", path=p)
    if p.suffix.lower() in IMAGE_SUFFIXES:
        raise DatasetError("a single image is not a sequence; give the folder that holds the frames", path=p)
    return VideoSource.open(p)
