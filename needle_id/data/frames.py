"""The one frame reader of needle-id: a video file or a folder of images.

Both ``needle-id track DIR`` and ``needle-id fit`` (through
:meth:`needle_id.data.Experiment.open_frames`) read frames with :class:`FrameSource`,
so the same input is always tracked from the same frames in the same order.

Rules (documented in ``docs/tracking.md``, "Frame input"):

* **Order**: image files are sorted *naturally* (``img2`` before ``img10``), by the
  digit runs of the name as numbers, then case-insensitively by the rest.
* **Damaged input is an error, never a silent drop**: an image that cannot be decoded,
  a video that decodes fewer frames than its header announces (truncated), or a frame of
  another size than the first each raise :class:`~needle_id.errors.DatasetError` naming
  the file (and frame).  There is no tolerance: a frame missing from the middle or end
  would shift every later frame against its time stamp.
* A frame with more than 1 % of its pixels at 255 gives one
  :class:`~needle_id.errors.DataWarning` per source (over-exposed but usable).
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError, DataWarning

__all__ = ["FrameSource", "IMAGE_SUFFIXES", "natural_key", "list_frame_images", "to_gray", "decode_image"]

#: file name endings read as frames (case-insensitive)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_CLIP_FRACTION = 0.01  # > 1 % of the pixels at 255


def natural_key(path: Path) -> list[object]:
    """Sort key of a file name with its digit runs compared as numbers."""
    return [(0, int(t)) if t.isdigit() else (1, t.lower()) for t in re.split(r"(\d+)", path.name) if t]


def list_frame_images(folder: Path) -> list[Path]:
    """The image files of ``folder`` in natural order; :class:`DatasetError` if there are none."""
    found = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                   key=natural_key)
    if not found:
        raise DatasetError(f"empty folder: no images ({', '.join(IMAGE_SUFFIXES)})", path=folder)
    return found


def to_gray(image: np.ndarray) -> np.ndarray:
    """BGR/BGRA/gray image of any integer or float type to gray ``uint8``."""
    import cv2

    if image.ndim == 3:
        if image.shape[2] in (3, 4):
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
        else:
            image = image[..., 0]
    if image.dtype != np.uint8:
        image = (image >> 8).astype(np.uint8) if image.dtype == np.uint16 else \
            np.clip(image, 0, 255).astype(np.uint8)
    return image


def decode_image(path: Path) -> np.ndarray:
    """Decode one image file to gray ``uint8``; :class:`DatasetError` naming it if that fails."""
    import cv2

    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise DatasetError(f"cannot read image: {exc}", path=path) from None
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise DatasetError("unreadable image (cannot decode; corrupt, truncated or not an image)", path=path)
    return to_gray(img)


class FrameSource:
    """The frames of one insertion: a video file or a folder of images (natural order).

    ``len(source)`` is the number of frames (for a video, from its header, or by
    decoding when the header has no count), ``source.shape`` is ``(height, width)``,
    ``source.fps`` the video's frame rate (0 for images) and iterating yields
    ``(frame_index, gray uint8 image)``.  Frames are decoded lazily; see the module
    docstring for the rules on damaged input.

    Parameters
    ----------
    path : path-like
        A video (anything OpenCV reads, e.g. ``.avi``/``.mp4``) or a folder of
        ``png/jpg/jpeg/bmp/tif`` images.

    Raises
    ------
    DatasetError
        Missing path, empty folder, a single image instead of a folder, unreadable
        first image or unreadable video.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError("frames not found (expected a video file or a folder of images)", path=self.path)
        self.files: tuple[Path, ...] = ()
        self.fps = 0.0
        if self.path.is_dir():
            self.files = tuple(list_frame_images(self.path))
            self._count = len(self.files)
            self._shape: tuple[int, int] = decode_image(self.files[0]).shape[:2]  # type: ignore[assignment]
            return
        if self.path.suffix.lower() in IMAGE_SUFFIXES:
            raise DatasetError("a single image is not a sequence; give the folder that holds the frames",
                               path=self.path)
        cap = self.capture()
        try:
            self._count = int(round(cap.get(7)))  # cv2.CAP_PROP_FRAME_COUNT
            self.fps = float(cap.get(5) or 0.0)  # cv2.CAP_PROP_FPS
            ok, frame = cap.read()
            if not ok or frame is None:
                raise DatasetError("unreadable or truncated video: no frame can be decoded", path=self.path)
            self._shape = frame.shape[:2]
        finally:
            cap.release()
        if self._count <= 0:
            self._count = sum(1 for _ in self)

    @property
    def is_video(self) -> bool:
        """True for a video file, False for a folder of images."""
        return not self.files

    @property
    def shape(self) -> tuple[int, int]:
        """Frame size ``(height, width)`` in pixels."""
        return self._shape

    def __len__(self) -> int:
        return self._count

    def capture(self) -> Any:
        """A new ``cv2.VideoCapture`` of the video (the caller releases it)."""
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise DatasetError("cannot open video (unreadable, truncated or unsupported format)", path=self.path)
        return cap

    def _checked(self, index: int, image: np.ndarray, where: Path) -> np.ndarray:
        if image.shape[:2] != self._shape:
            h, w = image.shape[:2]
            raise DatasetError(f"frame {index} is {w}x{h} pixels, the first frame {self._shape[1]}x"
                               f"{self._shape[0]} (frames of different sizes)", path=where)
        return image

    def read(self, index: int) -> np.ndarray:
        """Decode one frame (gray uint8); video frames are found by seeking."""
        if not 0 <= index < self._count:
            raise IndexError(f"frame {index} out of range 0..{self._count - 1}")
        if self.files:
            return self._checked(index, decode_image(self.files[index]), self.files[index])
        cap = self.capture()
        try:
            cap.set(1, index)  # cv2.CAP_PROP_POS_FRAMES
            ok, frame = cap.read()
        finally:
            cap.release()
        if not ok or frame is None:
            raise DatasetError(f"cannot read frame {index} of {self._count} (truncated video?)", path=self.path)
        return self._checked(index, to_gray(frame), self.path)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        warned = False
        frames: Iterator[tuple[int, np.ndarray, Path]] = (
            ((i, decode_image(f), f) for i, f in enumerate(self.files)) if self.files else self._video_frames())
        for index, image, where in frames:
            image = self._checked(index, image, where)
            if not warned:
                frac = float(np.count_nonzero(image == 255)) / image.size
                if frac > _CLIP_FRACTION:
                    warned = True
                    w = DataWarning(f"{where}: frame {index}: {100 * frac:.1f}% of the pixels at 255 "
                                    "(clipped frame; over-exposed?)")
                    w.path = where  # type: ignore[attr-defined]
                    warnings.warn(w, stacklevel=2)
            yield index, image

    def _video_frames(self) -> Iterator[tuple[int, np.ndarray, Path]]:
        cap = self.capture()
        n = 0
        try:
            while True:
                ok, frame = cap.read()
                if not ok or frame is None:
                    break
                yield n, to_gray(frame), self.path
                n += 1
        finally:
            cap.release()
        if n < self._count:
            raise DatasetError(f"truncated video: only {n} of the {self._count} frames its header announces "
                               "are readable", path=self.path)

    def __repr__(self) -> str:
        kind = "video" if self.is_video else "images"
        return f"FrameSource({str(self.path)!r}, {kind}, {self._count} frames, {self._shape[1]}x{self._shape[0]})"
