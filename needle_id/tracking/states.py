"""Settings of the tip tracker and the per-frame result with its state.

:class:`TrackerSettings` (tuning, pixel values of the full-resolution frame), the insertion
axes (:data:`AXES`, :func:`parse_axis`), the frame states (:data:`STATES`) and
:class:`FrameTip` (one frame's tip, state and reason).  The tracker itself is
:mod:`.tracker`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["AXES", "STATES", "TrackerSettings", "FrameTip", "parse_axis"]

#: insertion directions in the image: name -> (unit vector x, y)
AXES: dict[str, tuple[int, int]] = {"+x": (1, 0), "-x": (-1, 0), "+y": (0, 1), "-y": (0, -1)}
_ALIASES = {"right": "+x", "left": "-x", "down": "+y", "up": "-y", "x": "+x", "y": "+y"}


def parse_axis(axis: str) -> str:
    """Normalise an axis name (``+x``, ``-x``, ``+y``, ``-y``, ``left`` ... or ``auto``)."""
    a = _ALIASES.get(axis.strip().lower(), axis.strip().lower())
    if a != "auto" and a not in AXES:
        raise ValueError(f"axis must be auto, +x, -x, +y, -y (or right, left, down, up), got {axis!r}")
    return a


@dataclass(frozen=True)
class TrackerSettings:
    """Tuning of :class:`TipTracker` (pixel values refer to the full-resolution frame).

    Attributes
    ----------
    axis : str
        Direction the needle advances in the image (``+x``, ``-x``, ``+y``, ``-y``)
        or ``auto`` (decided on the first detection).
    downsample : int or None
        Working-image reduction; ``None`` picks ``ceil(max(h, w) / 720)``.
    needle_width_px : float
        Approximate needle width.
    background : str
        ``leading`` (needle-free leading frames are the background), ``none``
        (morphological background of each frame, for sequences whose first frame
        already shows the needle) or ``auto`` (resolved by the caller:
        :func:`needle_id.tracking.track` uses ``none`` for image folders and
        ``leading`` for videos and experiments; the tracker itself treats it as
        ``leading``).
    k_noise, level_fraction : float
        Response threshold: ``max(k_noise * noise, level_fraction * needle level)``.
    max_gap_px, min_length_px : float
        Gap along the needle that ends it; minimum traced length.
    gate_px : float or None
        Largest tip change per frame beyond the predicted advance (``None``: adaptive).
    entry_margin : float
        A first detection must start within this fraction of the image from the
        entry side (the needle comes in from outside the field of view).
    min_darkness : float
        A first detection must be at least this much darker than the background
        (fraction of the local brightness), and not brighter on either side.
    lost_frames : int
        Frames without the needle before the track is dropped.
    n_shape : int
        Shape samples per frame.
    reference : bool
        Read the sub-pixel tip on the frame relative to a needle-free full-resolution reference
        (static scenery behind the tip cancels): in ``leading`` mode the leading frames, in
        ``none`` mode the first needle frame, for bands beyond its tip.
    """

    axis: str = "auto"
    downsample: int | None = None
    needle_width_px: float = 5.0
    background: str = "auto"
    k_noise: float = 4.0
    level_fraction: float = 0.2
    max_gap_px: float = 16.0
    min_length_px: float = 12.0
    gate_px: float | None = None
    entry_margin: float = 0.05
    min_darkness: float = 0.1
    lost_frames: int = 5
    n_shape: int = 20
    reference: bool = True


#: the states a frame can be in (``FrameTip.state``)
STATES = ("found", "no needle yet", "occluded", "lost", "implausible")


@dataclass(frozen=True)
class FrameTip:
    """Tracking result of one frame in image pixels.

    ``state`` is one of :data:`STATES`: ``found`` (a tip), ``no needle yet`` (before the
    needle was first seen), ``occluded`` (a track exists but the needle is not seen in its
    band, for up to ``lost_frames`` frames), ``lost`` (the track was dropped and the
    needle is not re-found) or ``implausible`` (a candidate was seen but rejected: a jump
    beyond the gate, a tip at noise level, or a track that does not advance along its
    axis).  ``reason`` says why for every state but ``found``; ``x``/``y`` are NaN then.
    ``sigma_px`` is the tip's standard error along the needle (the end model's fit and where
    along a fade the end is seen).
    """

    frame: int
    x: float
    y: float
    quality: float
    reason: str
    shape_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    state: str = ""
    sigma_px: float = float("nan")

    def __post_init__(self) -> None:
        if not self.state:
            st = "found" if np.isfinite(self.x) else (
                self.reason if self.reason in STATES else "implausible" if self.reason == "ambiguous" else "occluded")
            object.__setattr__(self, "state", st)
        if self.state not in STATES:
            raise ValueError(f"unknown tracking state {self.state!r} (one of {', '.join(STATES)})")

    @property
    def found(self) -> bool:
        """True when the frame has a tip (state ``found``)."""
        return self.state == "found" and bool(np.isfinite(self.x))
