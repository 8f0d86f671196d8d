"""Camera calibration: image pixels to needle-plane millimetres.

Three ways to a :class:`Calibration`:

* :func:`calibrate_board` -- checkerboard (or ChArUco) views: intrinsics,
  distortion, and the homography from the undistorted image to the board lying in
  the needle plane (``plane_image``); reports the reprojection error [px].
* :func:`scale_from_points` -- two marked points a known distance apart.
* :func:`scale_from_grid` -- a regular grid behind the phantom with a known
  pitch; the grid period is found from the spectrum of the background.

Calibrations are saved and loaded as JSON (:meth:`Calibration.save`,
:meth:`Calibration.load`).  Failures raise :class:`DatasetError` naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from ..errors import DatasetError
from ..io import write_json

__all__ = ["Calibration", "calibrate_board", "scale_from_points", "scale_from_grid", "grid_period_px"]


@dataclass(frozen=True)
class Calibration:
    """Mapping from image pixels to needle-plane millimetres.

    Attributes
    ----------
    image_size : tuple of int
        ``(width, height)`` of the images it applies to.
    homography : ndarray
        3x3 map from *undistorted* image pixels to plane mm.
    mm_per_px : float
        Local scale at the image centre.
    method : str
        ``"checkerboard"``, ``"charuco"``, ``"points"`` or ``"grid"``.
    camera_matrix, dist_coeffs : ndarray or None
        Intrinsics and distortion (board calibrations only).
    reprojection_error_px : float or None
        RMS reprojection error of the intrinsic calibration.
    info : dict
        Method details (views used, grid period, source files ...).
    """

    image_size: tuple[int, int]
    homography: np.ndarray
    mm_per_px: float
    method: str
    camera_matrix: np.ndarray | None = None
    dist_coeffs: np.ndarray | None = None
    reprojection_error_px: float | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_scale(cls, mm_per_px: float, image_size: tuple[int, int], method: str,
                   info: dict[str, Any] | None = None) -> "Calibration":
        """A pure scale (no distortion, axes aligned with the image)."""
        H = np.diag([mm_per_px, mm_per_px, 1.0])
        return cls(tuple(int(v) for v in image_size), H, float(mm_per_px), method,  # type: ignore[arg-type]
                   info=dict(info or {}))

    def undistort_points(self, xy: np.ndarray) -> np.ndarray:
        """Undistort pixel coordinates (N x 2); identity without intrinsics."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if self.camera_matrix is None or self.dist_coeffs is None:
            return xy
        out = cv2.undistortPoints(xy.reshape(-1, 1, 2), self.camera_matrix, self.dist_coeffs,
                                  P=self.camera_matrix)
        return out.reshape(-1, 2)

    def image_to_plane(self, xy: np.ndarray) -> np.ndarray:
        """Plane coordinates [mm] of image points (N x 2, distorted pixels)."""
        u = self.undistort_points(xy)
        p = np.c_[u, np.ones(len(u))] @ self.homography.T
        return p[:, :2] / p[:, 2:3]

    def check_image_size(self, shape: Sequence[int], path: object = None) -> None:
        """Raise :class:`DatasetError` if frames of ``shape`` (h, w) do not match."""
        h, w = int(shape[0]), int(shape[1])
        if (w, h) != tuple(self.image_size):
            raise DatasetError(f"calibration is for {self.image_size[0]}x{self.image_size[1]} images, "
                               f"the frames are {w}x{h}", path=path)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dictionary."""
        return dict(schema="needle-id calibration 1", method=self.method, image_size=list(self.image_size),
                    mm_per_px=self.mm_per_px, homography=self.homography,
                    camera_matrix=self.camera_matrix, dist_coeffs=self.dist_coeffs,
                    reprojection_error_px=self.reprojection_error_px, info=self.info)

    def save(self, path: str | os.PathLike) -> None:
        """Write the calibration as JSON."""
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Calibration":
        """Read a calibration JSON; raises :class:`DatasetError` naming the file if invalid."""
        p = Path(path)
        try:
            d = json.loads(p.read_text())
            H = np.asarray(d["homography"], float).reshape(3, 3)
            cm = None if d.get("camera_matrix") is None else np.asarray(d["camera_matrix"], float).reshape(3, 3)
            dc = None if d.get("dist_coeffs") is None else np.asarray(d["dist_coeffs"], float).ravel()
            size = tuple(int(v) for v in d["image_size"])
            if len(size) != 2 or not np.all(np.isfinite(H)) or float(d["mm_per_px"]) <= 0:
                raise ValueError("bad image_size, homography or mm_per_px")
            return cls(size, H, float(d["mm_per_px"]), str(d["method"]), cm, dc,  # type: ignore[arg-type]
                       d.get("reprojection_error_px"), dict(d.get("info") or {}))
        except FileNotFoundError:
            raise DatasetError("calibration file not found", path=p) from None
        except (ValueError, KeyError, TypeError) as exc:
            raise DatasetError(f"invalid calibration JSON ({exc})", path=p) from None


def _local_scale(H: np.ndarray, x: float, y: float) -> float:
    """sqrt(|det J|) of the homography at (x, y): mm per px."""
    eps = 0.5
    pts = np.array([[x, y, 1], [x + eps, y, 1], [x, y + eps, 1]], float) @ H.T
    pts = pts[:, :2] / pts[:, 2:3]
    J = np.c_[pts[1] - pts[0], pts[2] - pts[0]] / eps
    return float(np.sqrt(abs(np.linalg.det(J))))


def _read_gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DatasetError("unreadable calibration image", path=path)
    return img


def _find_board(img: np.ndarray, inner: tuple[int, int], square_mm: float, board: str,
                path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Image corners (N x 2) and their board coordinates (N x 3, mm) in one view."""
    if board == "charuco":
        if not hasattr(cv2, "aruco"):
            raise DatasetError("ChArUco boards need OpenCV's aruco module", path=path)
        sq = (inner[0] + 1, inner[1] + 1)
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_250)
        cb = cv2.aruco.CharucoBoard(sq, square_mm, 0.75 * square_mm, dictionary)
        corners, ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(img)
        if ids is None or len(ids) < 6:
            raise DatasetError("ChArUco board not found (fewer than 6 corners)", path=path)
        obj = cb.getChessboardCorners()[ids.ravel()]
        return corners.reshape(-1, 2).astype(np.float64), obj.astype(np.float64)
    ok, corners = cv2.findChessboardCornersSB(img, inner, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        ok, corners = cv2.findChessboardCorners(img, inner)
        if ok:
            corners = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3))
    if not ok:
        raise DatasetError(f"checkerboard with {inner[0]}x{inner[1]} inner corners not found", path=path)
    gx, gy = np.meshgrid(np.arange(inner[0]), np.arange(inner[1]))
    obj = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)] * square_mm
    return _canonical_order(corners.reshape(-1, 2).astype(np.float64), inner), obj


def _canonical_order(corners: np.ndarray, inner: tuple[int, int]) -> np.ndarray:
    """Order checkerboard corners so board x runs toward image right and y toward image bottom.

    OpenCV's detectors may return the grid from either end (a plain checkerboard
    has no marked origin); this fixes the convention of ``docs/datasets.md``:
    the board origin is the inner corner nearest the image's top-left.
    """
    g = corners.reshape(inner[1], inner[0], 2)
    if np.mean(g[:, -1, 0] - g[:, 0, 0]) < 0:
        g = g[:, ::-1]
    if np.mean(g[-1, :, 1] - g[0, :, 1]) < 0:
        g = g[::-1]
    return np.ascontiguousarray(g).reshape(-1, 2)


def calibrate_board(images: Sequence[str | os.PathLike], inner_corners: tuple[int, int], square_mm: float,
                    plane_image: str | os.PathLike, board: str = "checkerboard", min_views: int = 3,
                    max_error_px: float = 1.0) -> Calibration:
    """Calibrate intrinsics from board views and the needle plane from ``plane_image``.

    Parameters
    ----------
    images : sequence of path
        Board views (the plane image may be among them).
    inner_corners : (int, int)
        Inner corners per row and column (squares minus one).
    square_mm : float
        Square side [mm].
    plane_image : path
        The view with the board lying in the needle plane; its board coordinates
        become the plane coordinates.
    board : {"checkerboard", "charuco"}
    min_views : int
        Minimum number of views with a detected board.
    max_error_px : float
        Largest acceptable RMS reprojection error.

    Raises
    ------
    DatasetError
        Board not found in the plane image, too few views, mixed resolutions or a
        reprojection error above ``max_error_px`` (naming the file).
    """
    paths = [Path(p) for p in images]
    plane = Path(plane_image)
    if plane not in paths:
        paths.append(plane)
    size: tuple[int, int] | None = None
    img_pts, obj_pts, used, failed = [], [], [], []
    for p in paths:
        img = _read_gray(p)
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif (img.shape[1], img.shape[0]) != size:
            raise DatasetError(f"calibration image is {img.shape[1]}x{img.shape[0]}, the others "
                               f"{size[0]}x{size[1]}", path=p)
        try:
            ip, op = _find_board(img, tuple(inner_corners), square_mm, board, p)  # type: ignore[arg-type]
        except DatasetError:
            if p == plane:
                raise
            failed.append(str(p))
            continue
        img_pts.append(ip.astype(np.float32))
        obj_pts.append(op.astype(np.float32))
        used.append(p)
    assert size is not None
    if len(used) < min_views:
        raise DatasetError(f"board found in only {len(used)} of {len(paths)} images (need {min_views}); "
                           f"failed: {', '.join(failed) or 'none'}", path=paths[0].parent)
    err, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None)
    if not np.isfinite(err) or err > max_error_px:
        raise DatasetError(f"reprojection error {err:.3f} px exceeds {max_error_px} px", path=paths[0].parent)
    k = used.index(plane)
    und = cv2.undistortPoints(img_pts[k].reshape(-1, 1, 2).astype(np.float64), K, dist, P=K).reshape(-1, 2)
    H, _ = cv2.findHomography(und, obj_pts[k][:, :2].astype(np.float64), 0)
    if H is None:
        raise DatasetError("homography to the needle plane failed", path=plane)
    proj = np.c_[und, np.ones(len(und))] @ H.T
    plane_rms_mm = float(np.sqrt(np.mean(np.sum((proj[:, :2] / proj[:, 2:3] - obj_pts[k][:, :2]) ** 2, 1))))
    mmpp = _local_scale(H, size[0] / 2, size[1] / 2)
    return Calibration(size, H, mmpp, board, K, dist.ravel(), float(err),
                       dict(views=[str(p) for p in used], failed=failed, plane_image=str(plane),
                            inner_corners=list(inner_corners), square_mm=square_mm,
                            plane_fit_rms_mm=plane_rms_mm))


def scale_from_points(p1: Sequence[float], p2: Sequence[float], distance_mm: float,
                      image_size: tuple[int, int]) -> Calibration:
    """Scale from two marked image points ``distance_mm`` apart (pixels, x then y)."""
    d_px = float(np.hypot(p2[0] - p1[0], p2[1] - p1[1]))
    if d_px <= 0 or not distance_mm > 0:
        raise DatasetError(f"two distinct points and a positive distance are needed (got {d_px} px, "
                           f"{distance_mm} mm)")
    return Calibration.from_scale(distance_mm / d_px, image_size, "points",
                                  dict(p1_px=list(p1), p2_px=list(p2), distance_mm=distance_mm))


def _period_1d(profile: np.ndarray, min_px: float, max_px: float) -> tuple[float, float]:
    """Fundamental period [px] of a profile and its spectral peak-to-median ratio.

    The strongest peak may be a sub-harmonic (heavier lines every second line);
    a clear peak at twice its frequency is taken instead when the odd (3rd)
    harmonic is weak, as it is for alternating line weights but not for thin lines.
    """
    x = profile - np.convolve(profile, np.ones(15) / 15, mode="same")
    x = x[8:-8] * np.hanning(x.size - 16)
    n = 8 * x.size
    spec = np.abs(np.fft.rfft(x, n))
    f = np.fft.rfftfreq(n)
    ok = (f >= 1.0 / max_px) & (f <= 1.0 / min_px)
    if not ok.any():
        return float("nan"), 0.0
    base = float(np.median(spec[ok])) + 1e-12

    def peak_near(f0: float, tol: float) -> int:
        win = np.nonzero((f > 0) & (np.abs(f - f0) <= tol))[0]
        return int(win[np.argmax(spec[win])]) if win.size else -1

    k = int(np.nonzero(ok)[0][np.argmax(spec[ok])])
    for _ in range(2):
        # lines every P/2 with every second one heavier: strong even, weak odd harmonics of 1/P;
        # thin lines every P: the 3rd harmonic is about as strong as the 2nd
        k2, k3 = peak_near(2 * f[k], 0.08 * f[k]), peak_near(3 * f[k], 0.12 * f[k])
        if k2 < 0 or not ok[k2] or spec[k2] < 0.25 * spec[k] or spec[k2] / base < 4.0:
            break
        if k3 >= 0 and spec[k3] >= 0.5 * spec[k2]:
            break
        k = k2
    a, b, c = np.log(spec[k - 1:k + 2] + 1e-12)
    dk = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) != 0 else 0.0
    return float(1.0 / (f[k] + dk * (f[1] - f[0]))), float(spec[k] / base)


def grid_period_px(image: np.ndarray, min_px: float = 6.0, max_px: float | None = None) -> dict[str, float]:
    """Period of a regular grid in a gray image along x and y [px].

    Each axis uses the mean profile of the high-passed image (lines across that
    axis add up); the FFT peak (zero-padded, log-parabola refined) gives the period.
    """
    img = np.asarray(image, np.float32)
    hp = img - cv2.GaussianBlur(img, (0, 0), 8.0)
    max_px = max_px or min(img.shape) / 4
    px, rx = _period_1d(np.median(hp, axis=0), min_px, max_px)
    py, ry = _period_1d(np.median(hp, axis=1), min_px, max_px)
    return dict(period_x_px=px, period_y_px=py, peak_ratio_x=rx, peak_ratio_y=ry)


def scale_from_grid(image: np.ndarray, pitch_mm: float, path: object = None, min_px: float = 6.0,
                    max_px: float | None = None, min_peak_ratio: float = 4.0) -> Calibration:
    """Scale from a regular grid of known ``pitch_mm`` behind the phantom.

    When both axes show a clear period (peak to median spectrum ratio >=
    ``min_peak_ratio``) and they agree within 10 %, each axis gets its own scale;
    if one is twice the other, the shorter (fundamental) period is used; otherwise
    the clearer axis gives an isotropic scale.

    Raises
    ------
    DatasetError
        No clear periodic grid in the image.
    """
    g = grid_period_px(image, min_px, max_px)
    cand = [(g[f"period_{a}_px"], g[f"peak_ratio_{a}"]) for a in "xy"
            if np.isfinite(g[f"period_{a}_px"]) and g[f"peak_ratio_{a}"] >= min_peak_ratio]
    if not cand:
        raise DatasetError(f"no regular grid found (spectral peak ratios {g['peak_ratio_x']:.1f}, "
                           f"{g['peak_ratio_y']:.1f} < {min_peak_ratio})", path=path)
    if len(cand) == 2 and abs(cand[0][0] - cand[1][0]) > 0.1 * max(cand[0][0], cand[1][0]):
        lo, hi = sorted(cand)
        # one axis locked onto every second line: keep the fundamental, else the clearer axis
        cand = [lo] if abs(hi[0] / lo[0] - 2.0) < 0.2 else [max(cand, key=lambda t: t[1])]
    period = float(np.mean([c[0] for c in cand]))
    h, w = np.asarray(image).shape[:2]
    cal = Calibration.from_scale(pitch_mm / period, (w, h), "grid",
                                 dict(g, period_px=period, pitch_mm=pitch_mm, source=str(path)))
    if len(cand) == 2:  # both axes clear: keep their (slightly) different pixel scales
        sx, sy = pitch_mm / g["period_x_px"], pitch_mm / g["period_y_px"]
        cal = dataclasses.replace(cal, homography=np.diag([sx, sy, 1.0]), mm_per_px=float(np.sqrt(sx * sy)))
    return cal
