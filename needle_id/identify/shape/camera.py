"""Read the stepped-insertion needle shapes (stereo camera) and the lab's FBG fits.

The folder is the ``needle_3CH_3AA`` experiment of the public AMIRo repository
(Johns Hopkins; no licence stated, so it is only read, never copied).  Layout,
relative to the root (the folder holding ``data/``)::

    data/needle_3CH_3AA/needle_params.json                     needle length [mm]
    data/needle_3CH_3AA/02-09-2021_Insertion-Expmt-2/
        Insertion<N>/<L>/FBGdata_3d-params.txt                  kc, w_init (1/mm)
        Insertion1/<L>/left-right_3d-pts.txt                    200 x 4, x y z 1 [mm]
        Insertion1/<L>/Jig-Camera-Comp_arclengths-mm.txt        L, FBG, Camera [mm]

Geometry of one camera curve (:func:`read_camera_shape`)
--------------------------------------------------------
1. **Plane.** The needle bends once and is not rotated, so its centreline lies in
   one plane: the plane through the centroid spanned by the two leading singular
   vectors of the centred points (total least squares).  The distance of each point
   from it is kept as ``out_of_plane_m`` (a noise and planarity check).
2. **Arc length.** ``s`` is the cumulative length of the polyline of the 3-D points
   (base end first); it is compared with the authors' ``Camera`` arc length in the
   tests.  ``u = s[-1] - s`` is the distance from the tip along the needle.
3. **Alignment: the chord.** In the plane, the axis is the chord from the first
   visible point to the tip and the deflection ``w`` is the signed distance from it,
   positive on the side of the largest deviation.  The chord was chosen over the base
   tangent because the camera does not see the base or the entry point (the visible
   part is 5-6 mm shorter than the insertion depth) and no camera-to-robot transform
   is published, so a "base tangent" would be the derivative of the noisiest end of
   the curve; the chord is fixed by the two end points and has no free angle.  The
   model shape is put in the same chord frame over the same arc-length window before
   it is compared (:mod:`.compare`).  The price: a rigid rotation of the whole shape
   (an insertion-axis misalignment) is invisible, only curvature is compared.

All returned lengths are SI [m]; the files are in millimetres.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ...errors import DatasetError

__all__ = ["EXPERIMENT", "NEEDLE_DIR", "DEPTHS_MM", "CameraShape", "FbgFit", "read_camera_shape",
           "read_fbg_fit", "read_arclengths", "read_needle_length", "camera_shape_from_points"]

#: Needle folder below the root.
NEEDLE_DIR = Path("data/needle_3CH_3AA")
#: Experiment folder below the root.
EXPERIMENT = NEEDLE_DIR / "02-09-2021_Insertion-Expmt-2"
#: The four stops of every insertion [mm].
DEPTHS_MM = (75, 80, 85, 90)


@dataclass(frozen=True)
class CameraShape:
    """One stereo-camera centreline in its own plane, chord aligned (see module docstring).

    Attributes
    ----------
    depth_m : float
        Insertion depth of the stop [m].
    s_m : ndarray
        Arc length from the first visible point [m].
    w_m : ndarray
        Signed in-plane deflection from the chord [m] (positive on the side of the largest one).
    out_of_plane_m : ndarray
        Signed distance of each point from the fitted plane [m].
    path : str
        The file read.
    """

    depth_m: float
    s_m: NDArray[np.float64]
    w_m: NDArray[np.float64]
    out_of_plane_m: NDArray[np.float64]
    path: str = ""

    @property
    def arc_length_m(self) -> float:
        """Visible arc length [m]."""
        return float(self.s_m[-1])

    @property
    def u_m(self) -> NDArray[np.float64]:
        """Distance from the tip along the needle [m]."""
        return self.s_m[-1] - self.s_m

    @property
    def max_deflection_m(self) -> float:
        """Largest deviation from the chord [m]."""
        return float(np.max(np.abs(self.w_m)))

    @property
    def out_of_plane_rms_m(self) -> float:
        """RMS distance from the fitted plane [m]."""
        return float(np.sqrt(np.mean(self.out_of_plane_m ** 2)))


@dataclass(frozen=True)
class FbgFit:
    """The lab's fit of one stop's FBG curvatures (its Lie-group rod model), SI units.

    Attributes
    ----------
    insertion, depth_mm : int
        Insertion-hole number and stop [mm].
    kc_1_m : float
        Intrinsic curvature kc [1/m] (file: 1/mm).
    w_init_1_m : tuple of float
        Base curvature/torsion vector [1/m].
    """

    insertion: int
    depth_mm: int
    kc_1_m: float
    w_init_1_m: tuple[float, float, float]


def camera_shape_from_points(xyz_m: NDArray, depth_m: float, path: str = "") -> CameraShape:
    """Plane, arc length and chord deflection of a 3-D centreline ``xyz_m`` (N x 3, base first) [m]."""
    p = np.asarray(xyz_m, float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 10:
        raise DatasetError(f"need an N x 3 centreline with N >= 10, got shape {p.shape}", path=path or None)
    if not np.all(np.isfinite(p)):
        raise DatasetError("centreline has non-finite coordinates", path=path or None)
    c = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    normal = vt[2]
    oop = c @ normal
    ds = np.linalg.norm(np.diff(p, axis=0), axis=1)
    if np.any(ds <= 0):
        raise DatasetError("centreline has repeated points (zero arc-length step)", path=path or None)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    q = c - np.outer(oop, normal)                      # projected into the plane
    e1 = q[-1] - q[0]
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    w = (q - q[0]) @ e2
    if abs(w.min()) > abs(w.max()):
        w = -w
    return CameraShape(depth_m=float(depth_m), s_m=s, w_m=w, out_of_plane_m=oop, path=str(path))


def _stop_dir(root: Path, insertion: int, depth_mm: int) -> Path:
    return Path(root) / EXPERIMENT / f"Insertion{insertion}" / str(depth_mm)


def read_camera_shape(root: str | os.PathLike, depth_mm: int, insertion: int = 1) -> CameraShape:
    """Read ``Insertion<insertion>/<depth_mm>/left-right_3d-pts.txt`` (mm, ``x y z 1``)."""
    path = _stop_dir(Path(root), insertion, depth_mm) / "left-right_3d-pts.txt"
    if not path.is_file():
        raise DatasetError("camera centreline file not found", path=path)
    try:
        a = np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise DatasetError(f"not a whitespace-separated numeric table: {exc}", path=path) from None
    if a.shape[1] not in (3, 4):
        raise DatasetError(f"expected 3 or 4 columns (x y z [1]), found {a.shape[1]}", path=path)
    if a.shape[1] == 4 and not np.allclose(a[:, 3], 1.0):
        raise DatasetError("4th (homogeneous) column is not 1 everywhere", path=path)
    return camera_shape_from_points(1e-3 * a[:, :3], 1e-3 * depth_mm, path=str(path))


def read_fbg_fit(root: str | os.PathLike, insertion: int, depth_mm: int) -> FbgFit:
    """Read ``FBGdata_3d-params.txt`` (header ``kc,w_init_1,w_init_2,w_init_3``, 1/mm)."""
    path = _stop_dir(Path(root), insertion, depth_mm) / "FBGdata_3d-params.txt"
    if not path.is_file():
        raise DatasetError("FBG parameter file not found", path=path)
    lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) < 2 or [h.strip() for h in lines[0].split(",")][:4] != ["kc", "w_init_1", "w_init_2", "w_init_3"]:
        raise DatasetError("expected a header 'kc,w_init_1,w_init_2,w_init_3' and one data row", path=path)
    try:
        v = [float(x) for x in lines[1].split(",")[:4]]
    except ValueError:
        raise DatasetError(f"data row is not numeric: {lines[1]!r}", path=path) from None
    if len(v) != 4 or not np.all(np.isfinite(v)):
        raise DatasetError(f"data row needs 4 finite numbers: {lines[1]!r}", path=path)
    return FbgFit(insertion, depth_mm, 1e3 * v[0], (1e3 * v[1], 1e3 * v[2], 1e3 * v[3]))


def read_arclengths(root: str | os.PathLike, depth_mm: int, insertion: int = 1) -> dict[str, float]:
    """Read ``Jig-Camera-Comp_arclengths-mm.txt``: ``{"L", "FBG", "Camera"}`` in metres."""
    path = _stop_dir(Path(root), insertion, depth_mm) / "Jig-Camera-Comp_arclengths-mm.txt"
    if not path.is_file():
        raise DatasetError("arc-length file not found", path=path)
    lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    head = [h.strip() for h in lines[0].split(",")] if lines else []
    if len(lines) < 2 or not {"L", "FBG", "Camera"} <= set(head):
        raise DatasetError("expected a header with columns L,FBG,Camera and a data row", path=path)
    try:
        row = [float(x) for x in lines[1].split(",")]
    except ValueError:
        raise DatasetError(f"data row is not numeric: {lines[1]!r}", path=path) from None
    if len(row) != len(head):
        raise DatasetError(f"{len(head)} columns in the header, {len(row)} in the data row", path=path)
    return {k: 1e-3 * row[head.index(k)] for k in ("L", "FBG", "Camera")}


def read_needle_length(root: str | os.PathLike) -> float:
    """Needle length [m] from ``needle_params.json`` (key ``length``, mm)."""
    path = Path(root) / NEEDLE_DIR / "needle_params.json"
    if not path.is_file():
        raise DatasetError("needle parameter file not found", path=path)
    try:
        length = float(json.loads(path.read_text())["length"])
    except (ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"needs a JSON object with a numeric 'length' [mm] ({exc})", path=path) from None
    if not (np.isfinite(length) and length > 0):
        raise DatasetError(f"'length' must be > 0 mm, got {length!r}", path=path)
    return 1e-3 * length
