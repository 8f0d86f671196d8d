"""The shape check of the AMIRo stepped insertions: reader -> joint fit -> residual structure.

What is computed (:func:`analyse_shapes`)
-----------------------------------------
* **Null**: a straight needle (zero deviation from the chord).
* **Base fit**: ``K_s`` and ``F_c`` fitted jointly to the four stops (:mod:`.compare`).
* **Profile over K_s**: ``F_c`` re-fitted at each ``K_s`` of a log grid (from the best
  of a coarse ``F_c`` scan, so a profile point is not a local minimum); the 95 %
  interval is where the profile SSE is within ``3.84 SSE / N_eff`` of its minimum
  (``N_eff`` from the residual correlation length), reported conservatively as the
  nearest grid points outside it.  An interval that reaches the grid's end is open on
  that side (not identified there).  Each grid point also records the model's tip
  deflection from the insertion axis at the last stop, which the chord frame cannot
  see but which says whether the fitted point is physically plausible.
* **Extensions** (the catalogue's pre-curvature and base misalignment angle, as the
  simulator's ``ModelOptions``): each fitted together with ``K_s`` and ``F_c``; it
  "beats the camera accuracy" when ``rms_0^2 - rms_1^2 > sigma^2`` with ``sigma`` the
  camera accuracy below.
* **Camera accuracy** ``sigma``: the RMS out-of-plane distance of the four curves
  (a single-bend, non-rotated needle is planar, so this is reconstruction error plus
  any real torsion; the point-to-point scatter about a local cubic is only ~0.5 um,
  i.e. the published curves are smooth fits and their scatter says nothing).
* **Residual structure**: RMS and max per stop, and the RMS over the base, middle
  and tip thirds of the visible length.
* **Not identifiable from shapes**: ``C_s`` and the insertion speed (only their
  product shapes the cut path; the best fit is re-evaluated with ``C_s`` x 10 to show
  by how much), the bevel angle (only ``F_c cos(alpha)`` and a small axial load act),
  friction (axial load only, no force recorded), the phantom's ``E``, ``K_I0``, ``V_l``
  and ``m`` (only ``F_c`` enters).
* **Repeat spread**: the lab's FBG ``kc`` at each stop over the 9 insertion holes
  (median, range, coefficient of variation).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .camera import DEPTHS_MM, CameraShape, read_camera_shape, read_fbg_fit, read_needle_length
from .compare import ShapeFit, ShapeFitter
from .model import ShapeModel, ShapeParams

__all__ = ["ShapeCheckSettings", "ShapeCheck", "analyse_shapes", "kc_spread"]


@dataclass(frozen=True)
class ShapeCheckSettings:
    """Settings of :func:`analyse_shapes`.

    Attributes
    ----------
    start : ShapeParams
        Start of the base fit.
    ks_grid : tuple of float
        ``K_s`` values of the profile [N/m^2].
    fc_scan : tuple of float
        ``F_c`` values [N] scanned at each profile point to start its fit from the best.
    step_m : float
        Fixed insertion step of the fitted model [m].
    model : ShapeModel
        Fixed assumptions (length replaced by ``needle_params.json``).
    extensions : tuple of str
        Extensions tested.
    n_insertions : int
        Insertion holes of the FBG ``kc`` spread.
    """

    start: ShapeParams = field(default_factory=lambda: ShapeParams(3e4, 0.5))
    ks_grid: tuple[float, ...] = (3e2, 1e3, 3e3, 1e4, 3e4, 1e5, 3e5)
    fc_scan: tuple[float, ...] = (0.03, 0.1, 0.3, 1.0, 3.0, 5.0)
    step_m: float = 2e-4
    model: ShapeModel = field(default_factory=ShapeModel)
    extensions: tuple[str, ...] = ("pre_curvature_1_m", "base_angle_rad")
    n_insertions: int = 9


@dataclass(frozen=True)
class ShapeCheck:
    """Result of :func:`analyse_shapes` (SI units; :meth:`summary` is the report's record)."""

    shapes: tuple[CameraShape, ...]
    model: ShapeModel
    null_rms_m: float
    camera_sigma_m: float
    base: ShapeFit
    profile_ks: tuple[float, ...]
    profile_sse_m2: tuple[float, ...]
    profile_fc_N: tuple[float, ...]
    profile_tip_m: tuple[float, ...]
    ks_interval: tuple[float | None, float | None]
    extensions: dict[str, ShapeFit]
    cs_times10_rms_m: float
    tip_deflection_m: tuple[float, ...]
    kc: dict[int, dict[int, float]]
    runtime_s: float

    def beats_noise(self, name: str) -> bool:
        """Whether extension ``name`` lowers the RMS by more than the camera accuracy (in quadrature)."""
        f = self.extensions[name]
        return self.base.rms_m ** 2 - f.rms_m ** 2 > self.camera_sigma_m ** 2

    def caveats(self, small_deflection: float = 0.1) -> tuple[str, ...]:
        """Why the fitted values cannot be read as phantom properties (empty: no objection found).

        ``small_deflection``: the largest tip deflection from the insertion axis, as a fraction
        of the inserted depth, for which the linear Euler-Bernoulli needle and the small-angle
        tissue springs of the model hold.
        """
        out = []
        worst = max(range(len(self.shapes)), key=lambda i: abs(self.tip_deflection_m[i]) / self.shapes[i].depth_m)
        tip, depth = abs(self.tip_deflection_m[worst]), self.shapes[worst].depth_m
        if tip > small_deflection * depth:
            out.append(f"the fitted model's tip is {1e3 * tip:.1f} mm off its insertion axis at {1e3 * depth:g} mm "
                       f"({100 * tip / depth:.0f} % of the depth, above {100 * small_deflection:.0f} %): outside the "
                       "small-deflection range of the model, so K_s and F_c are fit coefficients, not phantom values")
        if self.base.at_bounds:
            out.append(f"base fit: {', '.join(self.base.at_bounds)} at a search bound")
        lo, hi = self.ks_interval
        if lo is None or hi is None:
            out.append("the K_s profile interval is open "
                       + ("below" if lo is None and hi is not None else "above" if hi is None and lo is not None
                          else "on both sides") + ": K_s is not identified from these shapes")
        for n, f in self.extensions.items():
            if n in f.at_bounds:
                out.append(f"extension {n} at its search bound")
        excess2 = self.base.rms_m ** 2 - self.camera_sigma_m ** 2
        if excess2 > self.camera_sigma_m ** 2:
            out.append(f"the model misses the shapes by {1e3 * math.sqrt(excess2):.3f} mm RMS beyond the camera "
                       f"accuracy ({1e3 * self.camera_sigma_m:.3f} mm): the interval is set by the misfit")
        if self.kc:
            cvs = [kc_spread(self.kc, L)["cv"] for L in DEPTHS_MM if all(L in v for v in self.kc.values())]
            if cvs:
                out.append(f"one insertion hole only: the lab's FBG curvature varies by {100 * min(cvs):.0f}-"
                           f"{100 * max(cvs):.0f} % (CV) across the {len(self.kc)} holes, so these values describe "
                           "this hole, not the phantom")
        return tuple(out)

    def structure(self) -> dict:
        """Residual RMS per stop and per third of the visible length (base, middle, tip) [m]."""
        per = {}
        for s, r in zip(self.shapes, self.base.residuals_m):
            thirds = np.array_split(r, 3)
            per[f"{1e3 * s.depth_m:g}"] = {
                "rms_m": float(np.sqrt(np.mean(r ** 2))), "max_abs_m": float(np.max(np.abs(r))),
                "rms_base_third_m": float(np.sqrt(np.mean(thirds[0] ** 2))),
                "rms_middle_third_m": float(np.sqrt(np.mean(thirds[1] ** 2))),
                "rms_tip_third_m": float(np.sqrt(np.mean(thirds[2] ** 2))),
                "u_of_max_from_tip_m": float(s.u_m[int(np.argmax(np.abs(r)))]),
            }
        return per

    def summary(self) -> dict:
        """Plain-JSON record of the check."""
        p = self.base.params
        return {
            "data": [{"depth_m": s.depth_m, "visible_arc_m": s.arc_length_m, "max_chord_deviation_m": s.max_deflection_m,
                      "out_of_plane_rms_m": s.out_of_plane_rms_m, "file": s.path} for s in self.shapes],
            "model": {"needle_length_m": self.model.length_m, "guide_length_m": self.model.guide_length_m,
                      "C_s_Ns_m2": self.model.damping_Cs_Ns_m2, "speed_m_s": self.model.speed_m_s,
                      "bevel_angle_deg": self.model.bevel_angle_deg, "n_modes": self.model.n_modes},
            "camera_sigma_m": self.camera_sigma_m,
            "null_rms_m": self.null_rms_m,
            "base_fit": {"K_s_N_m2": p.K_s_N_m2, "F_c_N": p.F_c_N, "rms_m": self.base.rms_m,
                         "max_abs_m": self.base.max_abs_m, "n_points": self.base.n_points,
                         "n_eff": self.base.n_eff, "sign": self.base.sign,
                         "model_tip_deflection_from_axis_m": list(self.tip_deflection_m)},
            "profile_K_s": {"K_s_N_m2": list(self.profile_ks), "sse_m2": list(self.profile_sse_m2),
                            "rms_m": [math.sqrt(x / self.base.n_points) for x in self.profile_sse_m2],
                            "F_c_N": list(self.profile_fc_N), "tip_deflection_last_stop_m": list(self.profile_tip_m),
                            "threshold_m2": self.base.delta_sse_95_m2,
                            "interval_95_N_m2": list(self.ks_interval)},
            "extensions": {n: {"value": getattr(f.params, n), "K_s_N_m2": f.params.K_s_N_m2,
                               "F_c_N": f.params.F_c_N, "rms_m": f.rms_m,
                               "beats_camera_accuracy": self.beats_noise(n)}
                           for n, f in self.extensions.items()},
            "residual_structure": self.structure(),
            "caveats": list(self.caveats()),
            "not_identifiable": {
                "C_s_times_speed": f"best fit re-evaluated with C_s x 10: RMS {1e3 * self.cs_times10_rms_m:.3f} mm "
                                   f"(was {1e3 * self.base.rms_m:.3f} mm)",
                "bevel_angle": "only F_c cos(alpha) (and a small axial load) acts on the shape",
                "friction": "acts through the axial load only; no force recorded",
                "E_K_I0_V_l_m": "only the cutting force F_c enters the shape",
                "insertion_axis": "chord frame: a rigid rotation (axis misalignment) is invisible",
            },
            "fbg_kc_1_m": {str(L): kc_spread(self.kc, L) for L in DEPTHS_MM},
            "runtime_s": self.runtime_s,
        }


def kc_spread(kc: dict[int, dict[int, float]], depth_mm: int) -> dict:
    """Median, range and coefficient of variation of ``kc`` over the insertions at one stop [1/m]."""
    v = np.array([kc[i][depth_mm] for i in sorted(kc)])
    return {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
            "cv": float(np.std(v, ddof=1) / np.mean(v)), "insertion1": float(kc[min(kc)][depth_mm])}


def _interval(ks: np.ndarray, sse: np.ndarray, thr: float) -> tuple[float | None, float | None]:
    """Conservative grid interval: the nearest grid points *outside* the threshold (None: open)."""
    i = np.flatnonzero(sse <= sse.min() + thr)
    lo = None if i[0] == 0 else float(ks[i[0] - 1])
    hi = None if i[-1] == ks.size - 1 else float(ks[i[-1] + 1])
    return lo, hi


def analyse_shapes(root: str | Path, settings: ShapeCheckSettings | None = None) -> ShapeCheck:
    """Run the shape check on the AMIRo folder ``root`` (see the module docstring)."""
    from ...model import simulate  # noqa: F401  (fail early if the model cannot load)
    from .model import stepped_shapes

    t0 = time.perf_counter()
    st = settings or ShapeCheckSettings()
    model = replace(st.model, length_m=read_needle_length(root))
    shapes = tuple(read_camera_shape(root, L) for L in DEPTHS_MM)
    fitter = ShapeFitter(shapes, model, st.step_m)
    allw = np.concatenate([s.w_m for s in shapes])
    null_rms = float(np.sqrt(np.mean(allw ** 2)))
    sigma = float(np.sqrt(np.mean(np.concatenate([s.out_of_plane_m for s in shapes]) ** 2)))

    base = fitter.fit(st.start)
    prof, fcs, ptip = [], [], []
    last = (np.array([model.model_length_m]),)
    for ks in st.ks_grid:
        scan = [replace(base.params, K_s_N_m2=ks, F_c_N=fc) for fc in st.fc_scan]
        begin = min(scan, key=lambda q: fitter.evaluate(q).sse_m2)   # a coarse scan first: no local minimum
        f = fitter.fit(begin, ("F_c_N",))
        prof.append(f.sse_m2)
        fcs.append(f.params.F_c_N)
        ptip.append(float(stepped_shapes(model, f.params, fitter.depths_m[-1:], last, step_m=st.step_m)[0][0]))
    ks_arr, sse_arr = np.asarray(st.ks_grid), np.asarray(prof)
    if sse_arr.min() < base.sse_m2:           # the grid found a better point: restart there
        base = fitter.fit(replace(base.params, K_s_N_m2=float(ks_arr[np.argmin(sse_arr)])))
    interval = _interval(ks_arr, sse_arr, base.delta_sse_95_m2)

    ext = {n: fitter.fit(base.params, ("K_s_N_m2", "F_c_N", n), max_nfev=30) for n in st.extensions}
    cs10 = ShapeFitter(shapes, replace(model, damping_Cs_Ns_m2=10 * model.damping_Cs_Ns_m2), st.step_m)
    cs10_rms = cs10.evaluate(base.params, (), base.sign).rms_m
    tips = stepped_shapes(model, base.params, fitter.depths_m, tuple(np.array([model.model_length_m]) for _ in shapes),
                          step_m=st.step_m)
    kc = {i: {L: read_fbg_fit(root, i, L).kc_1_m for L in DEPTHS_MM} for i in range(1, st.n_insertions + 1)}
    return ShapeCheck(shapes=shapes, model=model, null_rms_m=null_rms, camera_sigma_m=sigma, base=base,
                      profile_ks=tuple(float(k) for k in ks_arr), profile_sse_m2=tuple(float(x) for x in sse_arr),
                      profile_fc_N=tuple(fcs), profile_tip_m=tuple(ptip),
                      ks_interval=interval, extensions=ext, cs_times10_rms_m=float(cs10_rms),
                      tip_deflection_m=tuple(float(t[0]) for t in tips), kc=kc,
                      runtime_s=time.perf_counter() - t0)
