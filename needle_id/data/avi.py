"""Count the complete video frames of an AVI file from its RIFF structure, without decoding.

The dataset check (:mod:`needle_id.data.validation`) must find a truncated video
(fewer frames than its header announces) but should not decode every frame: the
tracking stage decodes them all anyway (and raises the same kind of error for a
frame it cannot decode).  In an AVI file every frame is one chunk (``00dc`` or
``00db`` for stream 0) of the ``movi`` list, with its size in its 8-byte header; a
file cut short ends inside or before some chunk.  Walking the chunk headers
(seeking, not reading the frame data) counts the frames whose bytes are all there.

Only the plain layout is handled (one ``RIFF AVI`` part, a ``movi`` list, optional
``rec`` lists, no empty "dropped frame" chunks); for anything else
:func:`avi_frame_chunks` returns ``None`` and the caller decodes instead.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

__all__ = ["AviFrames", "avi_frame_chunks"]

_HEADER = struct.Struct("<4sI")


@dataclass(frozen=True)
class AviFrames:
    """What the RIFF structure of an AVI file says about its video frames.

    Parameters
    ----------
    announced : int
        Frames the main header announces (``avih.dwTotalFrames``).
    complete : int
        Video chunks of the ``movi`` list whose bytes are all in the file.
    file_size, riff_size : int
        Bytes in the file, and bytes the RIFF header announces (+ 8).
    """

    announced: int
    complete: int
    file_size: int
    riff_size: int

    @property
    def truncated(self) -> bool:
        """True when frames or bytes the headers announce are missing."""
        return self.complete < self.announced or self.file_size < self.riff_size


def _chunks(fh: BinaryIO, start: int, end: int):
    """``(fourcc, data offset, data size)`` of the chunks between ``start`` and ``end``."""
    off = start
    while off + 8 <= end:
        fh.seek(off)
        head = fh.read(8)
        if len(head) < 8:
            return
        cid, size = _HEADER.unpack(head)
        yield cid, off + 8, size
        off += 8 + size + (size & 1)


def _video_stream(fh: BinaryIO, hdrl: tuple[int, int]) -> int | None:
    """Index of the first video stream (``strh`` of type ``vids``) of the ``hdrl`` list."""
    index = 0
    for cid, data, size in _chunks(fh, *hdrl):
        if cid != b"LIST":
            continue
        fh.seek(data)
        if fh.read(4) != b"strl":
            continue
        for sid, sdata, ssize in _chunks(fh, data + 4, data + size):
            if sid == b"strh" and ssize >= 4:
                fh.seek(sdata)
                if fh.read(4) == b"vids":
                    return index
                break
        index += 1
    return None


def avi_frame_chunks(path: str | os.PathLike[str]) -> AviFrames | None:
    """The announced and complete video frames of the AVI file ``path``.

    Returns ``None`` when the file is not an AVI of the plain layout (OpenDML
    ``AVIX`` parts, no main header or video stream, empty chunks), so that the
    caller falls back to decoding.  Raises ``OSError`` when the file cannot be read.
    """
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"AVI ":
            return None
        riff_end = 8 + _HEADER.unpack(head[:8])[1]
        end = min(riff_end, size)
        if riff_end < size:               # more after the first RIFF part: OpenDML (AVIX) or junk
            fh.seek(riff_end)
            if fh.read(4) == b"RIFF":
                return None
        lists: dict[bytes, tuple[int, int]] = {}
        for cid, data, csize in _chunks(fh, 12, end):
            if cid == b"LIST":
                fh.seek(data)
                kind = fh.read(4)
                lists.setdefault(kind, (data + 4, data + csize))
        if b"hdrl" not in lists or b"movi" not in lists:
            return None
        announced = None
        for cid, data, csize in _chunks(fh, *lists[b"hdrl"]):
            if cid == b"avih" and csize >= 20:
                fh.seek(data + 16)
                announced = struct.unpack("<I", fh.read(4))[0]
                break
        stream = _video_stream(fh, lists[b"hdrl"])
        if announced is None or stream is None:
            return None
        ids = {f"{stream:02d}dc".encode(), f"{stream:02d}db".encode()}
        complete = 0
        todo = [lists[b"movi"]]
        while todo:
            start, stop = todo.pop()
            for cid, data, csize in _chunks(fh, start, min(stop, end)):
                if cid == b"LIST":
                    fh.seek(data)
                    if fh.read(4) == b"rec ":
                        todo.append((data + 4, data + csize))
                    continue
                if cid in ids:
                    if csize == 0:             # a "dropped frame": leave it to the decoder
                        return None
                    if data + csize <= size:
                        complete += 1
    return AviFrames(int(announced), complete, size, riff_end)
