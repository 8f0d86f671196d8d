"""Frame-by-frame needle tip tracker (image pixels; see :mod:`.sync` for mm).

Each frame is cropped to a multiple of the working downsampling factor, reduced
(``INTER_AREA``), normalised by its illumination and compared with the background
(:mod:`.segmentation`).  The line response is viewed in *canonical* orientation
(insertion along increasing rows).  Without a track the needle is detected as the
strongest elongated component starting at the entry side; with a track only a
band around the predicted centreline is examined, up to a gate ahead of the
predicted tip (prediction = last tip + recent advance), which keeps the tracker
off static or remote distractors and rejects jumps.  The tip is then refined to
sub-pixel precision on the full-resolution frame (:mod:`.tip`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .centerline import Centerline, detect_initial, fit_centerline, tip_from_profile, trace_band
from .segmentation import BackgroundModel, darkness, line_filter, noise_level, normalise
from .states import AXES, STATES, FrameTip, TrackerSettings, parse_axis
from .tip import _med, refine_tip

__all__ = ["STATES", "TrackerSettings", "FrameTip", "TipTracker", "AXES", "parse_axis"]


@dataclass
class _Track:
    line: Centerline
    level: float
    tips: list[float]
    lost: int = 0


class TipTracker:
    """Stateful tracker: feed frames in order with :meth:`process`.

    Parameters
    ----------
    shape : (int, int)
        Frame ``(height, width)``.
    settings : TrackerSettings, optional
    """

    def __init__(self, shape: tuple[int, int], settings: TrackerSettings | None = None) -> None:
        self.settings = settings or TrackerSettings()
        h, w = shape
        self.f = self.settings.downsample or int(np.ceil(max(h, w) / 720))
        self.hc, self.wc = (h // self.f) * self.f, (w // self.f) * self.f
        self.axis: str | None = None if parse_axis(self.settings.axis) == "auto" else parse_axis(self.settings.axis)
        self.width_w = self.settings.needle_width_px / self.f
        self.sigma = max(0.8, 0.35 * self.width_w)
        self.bg = BackgroundModel(scale_px=max(20.0, 8 * self.width_w))
        #: full-resolution gray reference: the needle-free leading frames (``leading`` mode) or the
        #: first needle frame (``none`` mode, valid beyond its tip); the sub-pixel tip is read on the
        #: frame relative to it, so static scenery (a dark target, an old track, grid lines) behind a
        #: faint tip vanishes and a glint stands out as brighter
        self.ref_gray: np.ndarray | None = None
        self._ref_stack: list[np.ndarray] = []
        self._first_tip_s: float | None = None
        self.mode: str | None = None if self.settings.background == "auto" else self.settings.background
        self.track: _Track | None = None
        self.ever_found = False
        self.entry_row: float | None = None
        self._canon_width = 0
        self.noise = 0.0
        #: half width of the sub-pixel tip's cross band on the previous frame (tried first)
        self._band_half: float | None = None

    # -- orientation -------------------------------------------------------------------------
    def _canon(self, img: np.ndarray, axis: str) -> np.ndarray:
        v = {"+y": img, "-y": img[::-1], "+x": img.T, "-x": img.T[::-1]}[axis]
        return np.ascontiguousarray(v)

    def to_image(self, s: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Canonical full-resolution ``(s, c)`` to image ``(x, y)``."""
        a = self.axis
        if a == "+y":
            return c, s
        if a == "-y":
            return c, self.hc - 1 - s
        if a == "+x":
            return s, c
        return self.wc - 1 - s, c

    def _full(self, v: np.ndarray | float) -> np.ndarray:
        return self.f * np.asarray(v, float) + 0.5 * (self.f - 1)

    def _work(self, v: np.ndarray | float) -> np.ndarray:
        return (np.asarray(v, float) - 0.5 * (self.f - 1)) / self.f

    # -- per frame ---------------------------------------------------------------------------
    def _response(self, gray: np.ndarray, box: tuple[int, int, int, int] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Normalised working frame, line response and signed background difference.

        With ``box = (r0, r1, c0, c1)`` (working image, original orientation) the
        response is computed inside the box only (zero elsewhere): the fast path
        while a track exists.
        """
        f = self.f
        h, w = self.hc // f, self.wc // f
        pad = int(np.ceil(3 * self.sigma + 3 * self.width_w + 3))
        if box is None:
            r0, r1, c0, c1 = 0, h, 0, w
            R0, R1, C0, C1 = 0, h, 0, w
        else:
            r0, r1, c0, c1 = max(0, box[0] - pad), min(h, box[1] + pad), max(0, box[2] - pad), min(w, box[3] + pad)
            # only a region of interest is reduced and normalised: the box plus the reach of the
            # illumination blur (3 scales), so the normalisation inside the box is that of the whole frame
            m = int(np.ceil(3.0 * self.bg.scale_px))
            R0, R1, C0, C1 = max(0, r0 - m), min(h, r1 + m), max(0, c0 - m), min(w, c1 + m)
        g = gray[R0 * f: R1 * f, C0 * f: C1 * f]
        work = g.astype(np.float32) if f == 1 else cv2.resize(
            g, (C1 - C0, R1 - R0), interpolation=cv2.INTER_AREA).astype(np.float32)
        norm = normalise(work, self.bg.scale_px)
        sub = norm[r0 - R0: r1 - R0, c0 - C0: c1 - C0]
        diff = None
        if self.mode == "leading" and self.bg.image is not None:
            diff = self.bg.image[r0:r1, c0:c1] - sub
            r_sub = line_filter(np.maximum(diff, 0.0), self.sigma)
        else:
            r_sub = line_filter(darkness(sub, None, self.width_w), self.sigma)
        if box is None:
            return norm, r_sub, diff
        resp = np.zeros((h, w), np.float32)
        resp[r0:r1, c0:c1] = r_sub
        return norm, resp, None

    def _box(self, s_lo: float, s_hi: float, c_lo: float, c_hi: float, shape: tuple[int, int]
             ) -> tuple[int, int, int, int]:
        """Canonical working box to ``(r0, r1, c0, c1)`` in the original working orientation."""
        h, w = shape
        a = self.axis
        s_lo, s_hi, c_lo, c_hi = int(np.floor(s_lo)), int(np.ceil(s_hi)), int(np.floor(c_lo)), int(np.ceil(c_hi))
        if a == "+y":
            return s_lo, s_hi + 1, c_lo, c_hi + 1
        if a == "-y":
            return h - 1 - s_hi, h - s_lo, c_lo, c_hi + 1
        if a == "+x":
            return c_lo, c_hi + 1, s_lo, s_hi + 1
        return c_lo, c_hi + 1, w - 1 - s_hi, w - s_lo

    def _plausible(self, s: np.ndarray, c: np.ndarray, diff: np.ndarray | None) -> bool:
        """A needle is clearly and only darker than the background along its length.

        Rejects e.g. a bright old track that shifted slightly (it darkens on one side
        and brightens on the other).
        """
        if c.size == 0:
            return False
        margin = 2 * self.width_w + 2
        if not margin <= float(np.median(c)) <= self._canon_width - 1 - margin:
            return False  # hugging the image border across the axis: a frame edge, not a needle
        if diff is None:
            return True
        hw = int(np.ceil(2 * self.width_w + 2))
        rows = s.astype(int)[:, None]
        cols = np.clip(np.rint(c).astype(int)[:, None] + np.arange(-hw, hw + 1)[None, :], 0, diff.shape[1] - 1)
        band = diff[rows, cols]
        dark, bright = float(np.median(band.max(axis=1))), float(np.median((-band).max(axis=1)))
        return dark >= self.settings.min_darkness and bright <= 0.5 * dark

    def _detect(self, resp: np.ndarray, diff: np.ndarray | None, thr: float, axes: list[str]):
        best = None
        for a in axes:
            R = self._canon(resp, a)
            self._canon_width = R.shape[1]
            max_entry = self.settings.entry_margin * R.shape[0] + 2.0 if self.entry_row is None \
                else self.entry_row + 0.05 * R.shape[0] + 2.0
            det = detect_initial(R, thr, self.settings.min_length_px / self.f, max_entry)
            if det is None or not self._plausible(det[0], det[1], None if diff is None else self._canon(diff, a)):
                continue
            if best is None or det[3] > best[1][3]:
                best = (a, det, R)
        return best

    def _flank_clutter(self, R: np.ndarray, line: Centerline, s_arr: np.ndarray, hw: np.ndarray) -> float:
        """90th percentile of the response flanking the band (both sides, 3 widths wide)."""
        h, w = R.shape
        if s_arr.size == 0:
            return np.inf
        step = max(1, s_arr.size // 200)
        ss = s_arr[::step]
        hh = np.asarray(hw, float)[::step]
        flank = np.arange(1.0, 3.0 * self.width_w + 2.0)
        offs = np.concatenate([-(hh[:, None] + flank[None, :]), hh[:, None] + flank[None, :]], axis=1)
        cols = np.rint(line(ss.astype(float))[:, None] + offs).astype(int)
        inside = (cols >= 0) & (cols < w)
        vals = R[np.broadcast_to(ss[:, None], cols.shape)[inside], cols[inside]]
        return float(np.percentile(vals, 90.0)) + 1e-6 if vals.size >= 20 else np.inf

    def _update_reference(self, gray: np.ndarray) -> None:
        """Add a needle-free frame to the full-resolution reference (median of 5, then exponential)."""
        if not self.settings.reference:
            return
        g = np.asarray(gray)
        if len(self._ref_stack) < 5:
            # the median is taken when the reference is first needed (or complete): the leading
            # frames' medians in between were never read
            self._ref_stack.append(g.copy())
            self.ref_gray = None
            if len(self._ref_stack) == 5:
                self._ref_median()
        else:
            assert self.ref_gray is not None      # taken when the fifth frame came in
            cv2.accumulateWeighted(g.astype(np.float32, copy=False), self.ref_gray, self.bg.alpha)

    def _ref_median(self) -> None:
        self.ref_gray = np.median(np.stack(self._ref_stack), axis=0).astype(np.float32)

    def _reference(self, gray: np.ndarray, s_band: float) -> np.ndarray | None:
        """The needle-free reference for a band starting at canonical row ``s_band``, if any."""
        if self.ref_gray is None and self._ref_stack and self.mode != "none":
            self._ref_median()
        ref = self.ref_gray
        if ref is None or ref.shape != gray.shape[:2]:
            return None
        if self.mode == "none":
            # the first needle frame is needle-free only beyond its own tip (plus a margin)
            if self._first_tip_s is None or s_band < self._first_tip_s + 2.0 * self.settings.needle_width_px:
                return None
        return ref

    def process(self, index: int, gray: np.ndarray) -> FrameTip:
        """Track one gray frame (frames must come in time order)."""
        st = self.settings
        if self.mode is None:
            self.mode = "leading"
        tr = self.track
        box = None
        if tr is not None and self.axis is not None:
            adv = _med(np.diff(tr.tips[-4:])) if len(tr.tips) >= 2 else 0.0
            gate = st.gate_px / self.f if st.gate_px else (
                np.inf if len(tr.tips) < 2 else 3.0 * abs(adv) + 4.0 * self.width_w + 4.0)
            hw_w = (self.hc if self.axis in ("+y", "-y") else self.wc) // self.f
            s_hi = float(min(hw_w, tr.line.s1 + adv + gate + 1))
            ss = np.linspace(max(0.0, tr.line.s0 - 5), s_hi, 16)
            cc = tr.line(ss)
            hw = 2.0 * self.width_w + 2.0 + 0.1 * max(0.0, s_hi - tr.line.s1)
            box = self._box(ss[0], s_hi, cc.min() - hw, cc.max() + hw,
                            (self.hc // self.f, self.wc // self.f))
        norm, resp, diff = self._response(gray, box)
        if self.mode == "leading" and not self.bg.ready:
            self.bg.update(norm)
            self._update_reference(gray)
            return FrameTip(index, np.nan, np.nan, 0.0, "leading frame taken as background", state="no needle yet")
        if tr is None:
            self.noise = noise_level(resp)
        thr = st.k_noise * self.noise
        if tr is not None:
            thr = max(thr, st.level_fraction * tr.level)
        if tr is None:
            axes = [self.axis] if self.axis else list(AXES)
            best = self._detect(resp, diff, thr, axes)
            if best is None:
                if self.mode == "leading" and not self.ever_found:
                    self.bg.update(norm)
                    self._update_reference(gray)
                if self.ever_found:
                    return FrameTip(index, np.nan, np.nan, 0.0, "track dropped; no needle found from the entry side",
                                    state="lost")
                return FrameTip(index, np.nan, np.nan, 0.0, "no needle-like structure from the entry side",
                                state="no needle yet")
            self.axis, (s, c, w, _), R = best
            line = fit_centerline(s, c, w)
            level = float(np.median(R[s.astype(int), np.clip(np.rint(c).astype(int), 0, R.shape[1] - 1)]))
            valid_frac = 1.0
            tips: list[float] = []
        else:
            assert self.axis is not None
            R = self._canon(resp, self.axis)
            line, level, tips = tr.line, tr.level, tr.tips
            adv = _med(np.diff(tips[-4:])) if len(tips) >= 2 else 0.0
            gate = st.gate_px / self.f if st.gate_px else (
                R.shape[0] if len(tips) < 2 else 3.0 * abs(adv) + 4.0 * self.width_w + 4.0)
            pred = line.s1 + adv
            s_hi = int(min(R.shape[0], pred + gate + 1))
            s_arr = np.arange(max(0, int(line.s0) - 5), s_hi)
            hw = 2.0 * self.width_w + 2.0 + 0.1 * np.clip(s_arr - line.s1, 0, None)
            s, peak, c = trace_band(R, line, s_arr[0], s_hi, hw)
            if self.mode == "none":
                # the frame's own background leaves static clutter everywhere (template, box
                # edges, bubbles): the full-frame clutter level overstates what lies beside the
                # needle, so the threshold follows the clutter flanking the predicted centreline
                thr = max(st.k_noise * min(self.noise, self._flank_clutter(R, line, s_arr, hw)),
                          st.level_fraction * level)
            valid = peak > thr
            k = tip_from_profile(valid, int(st.max_gap_px / self.f))
            n_ok = int(valid[: k + 1].sum()) if k >= 0 else 0
            if k < 0 or n_ok < st.min_length_px / self.f or s[k] < pred - gate:
                tr.lost += 1
                if tr.lost > st.lost_frames:
                    self.track = None
                if k >= 0 and n_ok >= st.min_length_px / self.f:
                    return FrameTip(index, np.nan, np.nan, 0.0, "tip jumped back beyond the gate (ambiguous)",
                                    state="implausible")
                return FrameTip(index, np.nan, np.nan, 0.0,
                                "needle not seen in its band" + ("; track dropped" if self.track is None else ""),
                                state="lost" if self.track is None else "occluded")
            sel = valid & (s <= s[k])
            line = fit_centerline(s[sel], c[sel], peak[sel])
            valid_frac = float(sel.sum()) / max(1.0, s[k] - s[0] + 1)
            level = 0.8 * level + 0.2 * _med(peak[sel])
        # sub-pixel refinement on the full-resolution frame
        f, o = self.f, 0.5 * (self.f - 1)
        back = max(40.0, 8 * st.needle_width_px)
        ref = self._reference(gray, float(self._full(line.s1)) - back - 2 * st.needle_width_px)
        est = refine_tip(gray, self.to_image, lambda q: f * line((q - o) / f) + o,
                         lambda q: line.slope((q - o) / f), float(self._full(line.s1)), st.needle_width_px,
                         back_px=back, ahead_px=max(36.0, 3 * st.needle_width_px),
                         s_min=float(self._full(line.s0)), reference=ref, half_px=self._band_half)
        s_tip, c_tip = est.s, est.c
        overrun = est.overrun
        self._band_half = est.band_half if np.isfinite(est.band_half) else None
        if overrun and np.isfinite(s_tip) and s_tip < float(self._full(line.s1)) - back / 3:
            # the coarse tip ran on over clutter ahead of the needle: refine again around the end
            est = refine_tip(gray, self.to_image, lambda q: f * line((q - o) / f) + o,
                             lambda q: line.slope((q - o) / f), s_tip, st.needle_width_px, back_px=back,
                             ahead_px=max(36.0, 3 * st.needle_width_px), s_min=float(self._full(line.s0)),
                             reference=self._reference(gray, s_tip - back - 2 * st.needle_width_px),
                             half_px=self._band_half)
            s_tip, c_tip = est.s, est.c
        d_tip = s_tip - float(self._full(line.s1))
        lim = 3 * f + 2 * st.needle_width_px + est.taper  # a fading tip ends beyond the coarse one
        if not np.isfinite(s_tip) or d_tip > lim or d_tip < (-back + 2 * st.needle_width_px if overrun or np.isfinite(est.sd) else -lim):
            s_tip, c_tip = float(self._full(line.s1)), float(f * line(line.s1) + o)
        self.ever_found = True
        if self.mode == "none" and st.reference and self._first_tip_s is None:
            # the first frame with the needle: needle-free beyond its tip, a reference there later
            self._first_tip_s = float(s_tip)
            self.ref_gray = np.asarray(gray, np.float32).copy()
        if self.entry_row is None:
            self.entry_row = line.s0
        self.track = _Track(line, level, (tips + [self._work(s_tip).item()])[-8:])
        ss = np.linspace(line.s0, self._work(s_tip), st.n_shape)
        sx, sy = self.to_image(self._full(ss), self._full(line(ss)))
        x, y = self.to_image(np.array(s_tip), np.array(c_tip))
        q = float(np.clip((est.snr - 3.0) / 12.0, 0.0, 1.0) * min(1.0, valid_frac))
        if q <= 0.0:
            # the track goes on (the needle may reappear), but a tip at noise level is no tip
            return FrameTip(index, np.nan, np.nan, 0.0, f"tip contrast at noise level (SNR {est.snr:.1f}, quality 0)",
                            state="implausible")
        return FrameTip(index, float(x), float(y), q, "", np.c_[sx, sy], "found", float(est.sd))
