"""Checks of the frames of an insertion or a calibration: sizes, readability, truncation, clipping.

Used by :func:`needle_id.data.validate_dataset`.  Image folders: every header is read
(size, format signature), the first and last few images decoded.  Videos: the frames of
an AVI are counted from its chunk headers (:mod:`needle_id.data.avi`), other videos by
grabbing every frame; the first and last few are decoded.  Problems raise
:class:`~needle_id.errors.DatasetError` naming the file (and frame); more than 1 % of a
checked frame's pixels at 255 gives one :class:`~needle_id.errors.DataWarning` per source.
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np

from ..errors import DatasetError, DataWarning
from .avi import avi_frame_chunks
from .frames import FrameSource, decode_image, to_gray
from .loaders import _CLIP_FRACTION, clipped_fraction

__all__ = ["scan_images", "scan_frames"]

_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_SIGNATURES = {".png": b"\x89PNG\r\n\x1a\n", ".jpg": b"\xff\xd8", ".jpeg": b"\xff\xd8", ".bmp": b"BM"}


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
                _check_image(source.path, source._checked(n, to_gray(frame), source.path), n, clipped)
            n += 1
    finally:
        cap.release()
    if n < len(source):
        raise DatasetError(f"truncated video: only {n} of {len(source)} frames readable", path=source.path)
    _warn_clipped(source.path, clipped, checked)
    return source.shape, n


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
            _check_image(source.path, source._checked(i, to_gray(frame), source.path), i, clipped)
            pos = i + 1
    finally:
        cap.release()
    _warn_clipped(source.path, clipped, len(wanted))
    return source.shape, n
