"""Frame input of the tracker: the project's one reader, :class:`needle_id.data.frames.FrameSource`.

A video file or a folder of images (natural order, ``img2`` before ``img10``); any
unreadable image, truncated video or frame of another size raises
:class:`needle_id.errors.DatasetError` naming the file -- the same rule for
``needle-id track`` and ``needle-id fit`` (see ``docs/tracking.md``, "Frame input").
"""

from __future__ import annotations

import os

from ..data.frames import IMAGE_SUFFIXES, FrameSource, to_gray

__all__ = ["FrameSource", "open_frame_source", "IMAGE_SUFFIXES", "to_gray"]


def open_frame_source(path: str | os.PathLike) -> FrameSource:
    """Open a video file or an image folder as a frame source.

    Raises
    ------
    DatasetError
        If the path is missing, a single image, an empty folder or unreadable.
    """
    return FrameSource(path)
