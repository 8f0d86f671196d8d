"""Insertion camera of the virtual rig: pinhole + distortion, needle frames, checkerboards.

Everything is drawn in needle-plane (board) coordinates [mm] and projected with
``cv2.projectPoints``, so the lens distortion applies to the needle, the
distractors and the calibration board alike.  Polygons are filled with
sub-pixel precision (``shift``) and anti-aliasing, then blurred (optics) and
noised (sensor).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .truth import BoardTruth, CameraTruth

__all__ = ["Camera", "Scene", "board_poses", "make_scene", "render_board", "render_frame"]

_SHIFT = 4
_SCALE = float(1 << _SHIFT)
_SUPERSAMPLE = 6


@dataclass(frozen=True, eq=False)
class Camera:
    """Pinhole camera with OpenCV distortion and a pose relative to the needle plane."""

    K: NDArray[np.float64]
    dist: NDArray[np.float64]
    rvec: NDArray[np.float64]
    tvec: NDArray[np.float64]
    size: tuple[int, int]

    @classmethod
    def from_truth(cls, cam: CameraTruth) -> Camera:
        """Camera of a truth file."""
        K = np.array([[cam.fx_px, 0.0, cam.cx_px], [0.0, cam.fy_px, cam.cy_px], [0.0, 0.0, 1.0]])
        return cls(K, np.array(cam.distortion, float), np.array(cam.rvec, float),
                   np.array(cam.tvec_mm, float), (cam.width_px, cam.height_px))

    def project(self, xy_mm: NDArray, rvec: NDArray | None = None, tvec: NDArray | None = None) -> NDArray:
        """Pixel coordinates (N, 2) of plane points (N, 2) [mm] (or 3-D board points (N, 3))."""
        p = np.asarray(xy_mm, float).reshape(-1, np.shape(xy_mm)[-1])
        if p.shape[1] == 2:
            p = np.column_stack([p, np.zeros(len(p))])
        uv, _ = cv2.projectPoints(p, self.rvec if rvec is None else rvec,
                                  self.tvec if tvec is None else tvec, self.K, self.dist)
        return uv.reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class Scene:
    """Static background of the insertion view (float32 image) and the camera."""

    camera: Camera
    background: NDArray[np.float32]
    lighting: NDArray[np.float32]


def _fill(img: NDArray, poly_px: NDArray, value: float) -> None:
    pts = np.round(poly_px * _SCALE).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(img, [pts], float(value), lineType=cv2.LINE_AA, shift=_SHIFT)


def _coverage(shape: tuple[int, int], polys: list[NDArray], ss: int = _SUPERSAMPLE) -> NDArray[np.float32]:
    """Exact-area pixel coverage of polygons (supersampled ``ss`` x ``ss``, then box-averaged).

    OpenCV's anti-aliased fill widens shapes by about half a pixel; this does not,
    so the drawn needle edge and tip are where the projection puts them.
    """
    cov = np.zeros(shape, np.float32)
    h, w = shape
    for p in polys:
        x0, y0 = np.floor(p.min(axis=0)).astype(int) - 2
        x1, y1 = np.ceil(p.max(axis=0)).astype(int) + 3
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            continue
        hi = np.zeros(((y1 - y0) * ss, (x1 - x0) * ss), np.uint8)
        q = ((p - np.array([x0, y0])) + 0.5) * ss - 0.5        # pixel centres map onto block centres
        pts = np.round(q * _SCALE).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(hi, [pts], 255, lineType=cv2.LINE_8, shift=_SHIFT)
        lo = cv2.resize(hi, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        cov[y0:y1, x0:x1] = np.maximum(cov[y0:y1, x0:x1], lo)
    return cov


def _strip(cam: Camera, center_mm: NDArray, half_width_mm: float | NDArray) -> NDArray:
    """Pixel polygon of a strip of given half width around a plane polyline."""
    c = np.asarray(center_mm, float)
    tang = np.gradient(c, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    nrm = np.column_stack([-tang[:, 1], tang[:, 0]])
    hw = np.broadcast_to(np.asarray(half_width_mm, float), (len(c),))[:, None]
    outline = np.vstack([c + hw * nrm, (c - hw * nrm)[::-1]])
    return cam.project(outline)


def _circle(center: NDArray, r: float, n: int = 24) -> NDArray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([center[0] + r * np.cos(a), center[1] + r * np.sin(a)])


def make_scene(cam_truth: CameraTruth, rng: np.random.Generator) -> Scene:
    """Phantom background: uneven lighting, gel surface, box wall, old track, bubbles.

    Parameters
    ----------
    cam_truth : CameraTruth
        Camera, entry point and insertion direction.
    rng : numpy.random.Generator
        Seeded generator (bubble and track placement).
    """
    cam = Camera.from_truth(cam_truth)
    w, h = cam.size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (w / 2)) ** 2
    light = (1.0 - cam_truth.vignetting * r2) * (1.0 + 0.06 * (xx / w - 0.5) - 0.04 * (yy / h - 0.5))
    img = np.full((h, w), cam_truth.background_gray, np.float32)
    e = np.array(cam_truth.entry_point_mm, float)
    d = np.array(cam_truth.insertion_direction, float)
    d /= np.linalg.norm(d)
    n = np.array([-d[1], d[0]])

    def line(s_from: float, s_to: float, lat: float, npts: int = 60) -> NDArray:
        ss = np.linspace(s_from, s_to, npts)
        return e + ss[:, None] * d + lat * n

    def across(at: float, lat_from: float, lat_to: float) -> NDArray:
        ll = np.linspace(lat_from, lat_to, 80)
        return e + at * d + ll[:, None] * n

    # air outside the gel is brighter; the gel surface shows a dark meniscus line
    air = np.vstack([across(0.0, -200, 200), across(-200.0, 200, -200)])
    _fill(img, cam.project(air), cam_truth.background_gray + 22.0)
    _fill(img, _strip(cam, across(0.0, -200, 200), 0.35), cam_truth.background_gray - 55.0)
    # acrylic side wall of the box, parallel to the insertion (5 mm thick)
    sw = cam_truth.side_wall_mm
    _fill(img, _strip(cam, line(-200, 400, sw + 2.5), 2.5), cam_truth.background_gray - 25.0)
    _fill(img, _strip(cam, line(-200, 400, sw), 0.3), cam_truth.background_gray - 80.0)
    _fill(img, _strip(cam, line(-200, 400, sw + 5.0), 0.3), cam_truth.background_gray - 70.0)
    # an older insertion track (faint, curved) and bubbles
    lat0, curv = rng.uniform(-9.0, -5.0), rng.uniform(-8.0, -4.0)
    ss = np.linspace(0.0, rng.uniform(100.0, 125.0), 120)
    track = e + ss[:, None] * d + (lat0 + curv * (ss / 140.0) ** 2)[:, None] * n
    _fill(img, _strip(cam, track, 0.45), cam_truth.background_gray - 28.0)
    for _ in range(cam_truth.n_bubbles):
        c = e + rng.uniform(8.0, 150.0) * d + rng.uniform(-20.0, cam_truth.side_wall_mm - 2.0) * n
        r = rng.uniform(0.4, 1.8)
        _fill(img, cam.project(_circle(c, r)), cam_truth.background_gray - 70.0)
        _fill(img, cam.project(_circle(c, 0.55 * r)), cam_truth.background_gray + 30.0)
    return Scene(cam, img, light.astype(np.float32))


def needle_outline_mm(entry_mm: NDArray, direction: NDArray, x_m: NDArray, w_m: NDArray,
                      depth_m: float, length_m: float) -> NDArray:
    """Centre line of the needle in plane coordinates [mm] for needle coordinates ``x_m``."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    n = np.array([-d[1], d[0]])
    s_mm = 1e3 * (np.asarray(x_m) - (length_m - depth_m))
    return np.asarray(entry_mm, float) + s_mm[:, None] * d + 1e3 * np.asarray(w_m)[:, None] * n


def render_frame(scene: Scene, cam_truth: CameraTruth, centre_mm: NDArray, radius_mm: float,
                 rng: np.random.Generator, occluders_mm: list[NDArray] | None = None,
                 gain: float = 1.0) -> NDArray[np.uint8]:
    """One grayscale frame with the needle along ``centre_mm`` (base to tip).

    Parameters
    ----------
    scene : Scene
        Camera and static background.
    cam_truth : CameraTruth
        Grey levels, blur and noise.
    centre_mm : ndarray, shape (N, 2)
        Needle centre line in plane coordinates [mm], from the base to the tip.
    radius_mm : float
        Half width of the drawn needle; the tip end is square, centred on the last point.
    rng : numpy.random.Generator
        Sensor noise.
    occluders_mm : list of ndarray, optional
        Plane polygons drawn over the needle (the grid template).
    gain : float
        Global exposure factor.

    Returns
    -------
    ndarray of uint8, shape (height, width)
    """
    cam = scene.camera
    w, h = cam.size
    cov = _coverage((h, w), [_strip(cam, centre_mm, radius_mm)])
    img = scene.background * (1.0 - cov) + cam_truth.needle_gray * cov
    for occ in occluders_mm or []:
        _fill(img, cam.project(occ), 95.0)
    img = img * scene.lighting * gain
    img = cv2.GaussianBlur(img, (0, 0), cam_truth.blur_sigma_px)
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cam_truth.noise_std)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def board_corners_mm(board: BoardTruth) -> NDArray:
    """Inner-corner board coordinates (N, 2) [mm], row-major as OpenCV orders them."""
    nx, ny = board.inner_corners
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny)), -1).reshape(-1, 2) * board.square_mm
    return g + np.asarray(board.origin_in_plane_mm, float)


def render_board(cam_truth: CameraTruth, board: BoardTruth, rvec: NDArray, tvec: NDArray,
                 rng: np.random.Generator) -> NDArray[np.uint8]:
    """A calibration image: the checkerboard (on a white sheet) seen by the insertion camera."""
    cam = Camera.from_truth(cam_truth)
    w, h = cam.size
    nx, ny = board.inner_corners
    sq = board.square_mm
    o = np.asarray(board.origin_in_plane_mm, float)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (w / 2)) ** 2
    img = np.full((h, w), 110.0, np.float32)

    def rect(x0: float, y0: float, x1: float, y1: float, k: int = 6) -> NDArray:
        t = np.linspace(0, 1, k, endpoint=False)
        pts = np.vstack([np.column_stack([x0 + (x1 - x0) * t, np.full(k, y0)]),
                         np.column_stack([np.full(k, x1), y0 + (y1 - y0) * t]),
                         np.column_stack([x1 + (x0 - x1) * t, np.full(k, y1)]),
                         np.column_stack([np.full(k, x0), y1 + (y0 - y1) * t])])
        return cam.project(pts + o, rvec, tvec)

    m = 1.2 * sq
    _fill(img, rect(-sq - m, -sq - m, nx * sq + m, ny * sq + m, 12), 235.0)
    squares = [rect(i * sq, j * sq, (i + 1) * sq, (j + 1) * sq)
               for i in range(-1, nx) for j in range(-1, ny) if (i + j) % 2 == 0]
    cov = _coverage((h, w), squares)
    img = img * (1.0 - cov) + 25.0 * cov
    img = img * (1.0 - cam_truth.vignetting * r2)
    img = cv2.GaussianBlur(img, (0, 0), cam_truth.blur_sigma_px)
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cam_truth.noise_std)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def board_poses(cam_truth: CameraTruth, board: BoardTruth, rng: np.random.Generator
                ) -> list[tuple[NDArray, NDArray]]:
    """Random board poses (camera-from-board rvec, tvec) with every corner well inside the image.

    The first pose is the board lying in the needle plane (the camera's plane pose).
    """
    cam = Camera.from_truth(cam_truth)
    w, h = cam.size
    nx, ny = board.inner_corners
    sq = board.square_mm
    o = np.asarray(board.origin_in_plane_mm, float)
    centre = o + 0.5 * sq * np.array([nx - 1, ny - 1])
    R0, _ = cv2.Rodrigues(cam.rvec)
    poses = [(cam.rvec.copy(), cam.tvec.copy())]
    outline = np.array([[-sq, -sq], [nx * sq, -sq], [nx * sq, ny * sq], [-sq, ny * sq]]) + o
    tries = 0
    while len(poses) < board.n_poses + 1:
        tries += 1
        if tries > 10000:
            raise RuntimeError("could not place the calibration board inside the image")
        ang = np.radians(rng.uniform(-board.max_tilt_deg, board.max_tilt_deg, 3) * np.array([1, 1, 0.6]))
        Rb, _ = cv2.Rodrigues(ang)
        shift = np.array([rng.uniform(-60, 60), rng.uniform(-15, 15), rng.uniform(-60, 40)])
        # rotate the board about its centre, then move it
        R = R0 @ Rb
        t = cam.tvec + R0 @ np.array([centre[0], centre[1], 0.0]) - R @ np.array([centre[0], centre[1], 0.0]) \
            + R0 @ shift
        rv, _ = cv2.Rodrigues(R)
        uv = cam.project(np.column_stack([outline, np.zeros(4)]), rv.ravel(), t)
        if np.all((uv[:, 0] > 15) & (uv[:, 0] < w - 15) & (uv[:, 1] > 15) & (uv[:, 1] < h - 15)):
            poses.append((rv.ravel(), t))
    return poses
