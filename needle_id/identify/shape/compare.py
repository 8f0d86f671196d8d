"""Fit the quasi-static model shape to the four camera shapes jointly, and judge the residual.

Frame
-----
Data and model are compared in the **chord frame** of :mod:`.camera`: for each stop
the model deflection ``w(x)`` is sampled at the camera points' needle coordinates
``x = l - u`` (``u`` = distance from the tip along the needle; inextensible needle,
tips aligned as the authors align camera and FBG), and its signed distance from the
chord between the first visible point and the tip is taken.  The camera's sign is
arbitrary: one sign for all four stops is chosen (the better of the two); each
curve's own sign is set by :mod:`.camera` from its largest deviation, which is
unambiguous for the single-bend shapes of this experiment (an S-shaped curve could
flip between stops unnoticed).

Fit
---
Least squares over all points of all stops in ``log K_s`` and ``log F_c`` (plus any
extension switched on), with the model on a fixed insertion grid so the residual is
a smooth function of the parameters.  The camera accuracy ``sigma`` is the
out-of-plane RMS of the curves (:mod:`.analysis`; their point scatter about a local
cubic is only ~0.5 um: the published curves are smooth fits).  Intervals are profile
likelihood intervals with the residual variance and an **effective** number of
independent points ``N_eff = N / tau`` (``tau``: the residuals' integrated
autocorrelation time, :func:`correlation_length`), i.e. a Delta SSE threshold of
``3.84 * SSE / N_eff`` (95 %).  An extension "beats the camera accuracy" when it
lowers the joint residual RMS by more than ``sigma`` in quadrature
(``rms_0^2 - rms_1^2 > sigma^2``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from .camera import CameraShape
from .model import ShapeModel, ShapeParams, stepped_shapes

__all__ = ["chord_deviation", "ShapeFit", "ShapeFitter", "correlation_length"]


def chord_deviation(x: NDArray, w: NDArray) -> NDArray:
    """Signed distance of the points ``(x, w)`` from the line through the first and last one."""
    x, w = np.asarray(x, float), np.asarray(w, float)
    d = np.array([x[-1] - x[0], w[-1] - w[0]])
    d /= math.hypot(*d)
    return -(x - x[0]) * d[1] + (w - w[0]) * d[0]


def correlation_length(r: NDArray, c: float = 5.0) -> float:
    """Integrated autocorrelation time of the residuals ``r`` in points (>= 1).

    ``tau = 1 + 2 sum_{k=1}^{M} rho_k`` with Sokal's automatic window, the smallest
    ``M >= c tau(M)``: the factor by which correlated residuals inflate the variance
    of a mean (or of a least-squares estimate) over white ones, so ``N_eff = N / tau``
    (AR(1): ``(1 + phi) / (1 - phi)``; a moving average over ``L`` points: about ``L``).
    """
    r = np.asarray(r, float) - np.mean(r)
    if r.size < 2 or not np.any(r):
        return 1.0
    ac = np.correlate(r, r, "full")[r.size - 1:] / np.dot(r, r)
    tau = 1.0
    for m in range(1, r.size):
        tau += 2.0 * ac[m]
        if m >= c * tau:
            break
    return float(max(1.0, tau))


@dataclass(frozen=True)
class ShapeFit:
    """One joint fit.

    Attributes
    ----------
    params : ShapeParams
        Best parameters.
    free : tuple of str
        The fitted parameter names.
    residuals_m : tuple of ndarray
        Data minus model per stop, in the chord frame [m].
    sign : int
        Sign applied to the model deviation.
    sse_m2 : float
        Sum of squared residuals [m^2].
    n_points, n_eff : int, float
        Points and effective independent points.
    """

    params: ShapeParams
    free: tuple[str, ...]
    residuals_m: tuple[NDArray, ...]
    sign: int
    sse_m2: float
    n_points: int
    n_eff: float

    @property
    def rms_m(self) -> float:
        """Joint residual RMS [m]."""
        return math.sqrt(self.sse_m2 / self.n_points)

    @property
    def max_abs_m(self) -> float:
        """Largest residual [m]."""
        return float(max(np.max(np.abs(r)) for r in self.residuals_m))

    @property
    def at_bounds(self) -> tuple[str, ...]:
        """Free parameters within 0.1 % (log-parametrised: relative) of a search bound."""
        out = []
        for n in self.free:
            v, (lo, hi) = getattr(self.params, n), _BOUNDS[n]
            tol = 1e-3 * (abs(v) if n in _LOG else hi - lo)
            if abs(v - lo) <= tol or abs(hi - v) <= tol:
                out.append(n)
        return tuple(out)

    @property
    def delta_sse_95_m2(self) -> float:
        """95 % profile-likelihood threshold ``3.84 SSE / N_eff`` [m^2]."""
        return 3.84 * self.sse_m2 / self.n_eff


_LOG = {"K_s_N_m2", "F_c_N"}
#: Search bounds of the log-parametrised ones (K_s [N/m^2], F_c [N]).
_BOUNDS = {"K_s_N_m2": (1e2, 1e7), "F_c_N": (1e-3, 5.0),
           "pre_curvature_1_m": (-20.0, 20.0), "base_angle_rad": (-0.3, 0.3)}


@dataclass(frozen=True)
class ShapeFitter:
    """Joint least-squares fit of :func:`stepped_shapes` to camera shapes.

    Attributes
    ----------
    shapes : tuple of CameraShape
        The stops (any order of increasing depth).
    model : ShapeModel
        Fixed assumptions (fixed insertion grid by default, ``step_m``).
    step_m : float or None
        Fixed insertion step of the model [m]; ``None`` = the model's adaptive default.
    """

    shapes: tuple[CameraShape, ...]
    model: ShapeModel = field(default_factory=ShapeModel)
    step_m: float | None = 1e-4

    @property
    def depths_m(self) -> tuple[float, ...]:
        """Stop depths [m]."""
        return tuple(s.depth_m for s in self.shapes)

    @property
    def x_m(self) -> tuple[NDArray, ...]:
        """Needle coordinate of each camera point [m]."""
        return tuple(self.model.model_length_m - s.u_m for s in self.shapes)

    def model_deviation(self, p: ShapeParams) -> tuple[NDArray, ...]:
        """Model chord-frame deviation at the camera points, per stop [m]."""
        ws = stepped_shapes(self.model, p, self.depths_m, self.x_m, step_m=self.step_m)
        return tuple(chord_deviation(x, w) for x, w in zip(self.x_m, ws))

    def residuals(self, p: ShapeParams, sign: int | None = None) -> tuple[tuple[NDArray, ...], int]:
        """Data minus model per stop, and the sign used (best of +-1 when ``sign`` is None)."""
        dev = self.model_deviation(p)
        best = None
        for sg in ((1, -1) if sign is None else (sign,)):
            r = tuple(s.w_m - sg * d for s, d in zip(self.shapes, dev))
            sse = sum(float(np.dot(x, x)) for x in r)
            if best is None or sse < best[0]:
                best = (sse, r, sg)
        return best[1], best[2]

    def fit(self, start: ShapeParams, free: tuple[str, ...] = ("K_s_N_m2", "F_c_N"),
            scales: dict[str, float] | None = None, max_nfev: int = 60) -> ShapeFit:
        """Minimise the joint SSE over the ``free`` parameters from ``start``.

        Log-parametrised for ``K_s`` and ``F_c``; linear (with ``scales``) for the
        extensions.  Both signs are tried.
        """
        from scipy.optimize import least_squares

        scales = {"pre_curvature_1_m": 1.0, "base_angle_rad": 0.01, **(scales or {})}

        def unpack(z):
            kw = {}
            for name, v in zip(free, z):
                kw[name] = math.exp(v) if name in _LOG else v * scales[name]
            return replace(start, **kw)

        z0 = [math.log(getattr(start, n)) if n in _LOG else getattr(start, n) / scales[n] for n in free]
        best = None
        for sg in (1, -1):
            def fun(z, sg=sg):
                r, _ = self.residuals(unpack(z), sg)
                return 1e3 * np.concatenate(r)
            lo = [math.log(_BOUNDS[n][0]) if n in _LOG else _BOUNDS[n][0] / scales[n] for n in free]
            hi = [math.log(_BOUNDS[n][1]) if n in _LOG else _BOUNDS[n][1] / scales[n] for n in free]
            sol = least_squares(fun, np.clip(z0, lo, hi), bounds=(lo, hi), diff_step=1e-3, xtol=1e-6,
                                ftol=1e-8, max_nfev=max_nfev)
            if best is None or sol.cost < best[0].cost:
                best = (sol, sg)
        p = unpack(best[0].x)
        return self.evaluate(p, free, best[1])

    def evaluate(self, p: ShapeParams, free: tuple[str, ...] = (), sign: int | None = None) -> ShapeFit:
        """Residual summary of parameters ``p`` (no fitting)."""
        r, sg = self.residuals(p, sign)
        allr = np.concatenate(r)
        sse = float(np.dot(allr, allr))
        tau = float(np.mean([correlation_length(x) for x in r]))
        return ShapeFit(params=p, free=tuple(free), residuals_m=r, sign=sg, sse_m2=sse,
                        n_points=int(allr.size), n_eff=allr.size / tau)

    def profile(self, best: ShapeFit, name: str, values: NDArray) -> NDArray:
        """Profile SSE over ``name`` at ``values``, re-fitting the other free parameters."""
        others = tuple(n for n in best.free if n != name)
        out = []
        start = best.params
        for v in values:
            p = replace(start, **{name: float(v)})
            f = self.fit(p, others) if others else self.evaluate(p, (), best.sign)
            out.append(f.sse_m2)
            start = f.params
        return np.asarray(out)
