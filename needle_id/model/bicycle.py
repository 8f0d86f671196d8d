"""Planar kinematic "bicycle" model of a bevel-tip needle (Webster et al. 2006).

This is the baseline the dynamic model is compared against (Khadem et al. 2016,
Table IV).  The needle is inserted along x (depth); the rear wheel follows arcs
of constant curvature ``kappa`` whose sign flips at every 180-degree axial
rotation, and the tip sits ``l2`` (``tip_offset_m``) ahead of it along the
heading ``theta``.  Positive y is the direction of the initial bending.

Each constant-curvature segment is solved in closed form *by tip depth*.  With
signed curvature ``c`` and ``psi = atan(c * l2)`` the tip depth obeys
``sin(theta + psi) = sin(theta0 + psi) + c * cos(psi) * (x_tip - x_tip0)``, and
the rear wheel moves along the chord of its arc,
``dy_r = dx_r * tan((theta + theta0) / 2)``; both are free of 1/c (stable as c -> 0).
Tip depth is monotone in arc length exactly while ``|theta + psi| < pi/2``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from ..errors import ParameterError, ProfileError

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.axes import Axes

__all__ = ["bicycle_deflection", "BicycleFit", "fit_bicycle", "MAX_TIP_OFFSET_M"]

#: Upper bound of the tip offset l2 when it is fitted [m].
MAX_TIP_OFFSET_M = 0.05


def _finite_float(name: str, value: float) -> float:
    if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value)):
        raise ParameterError(f"{name} = {value!r}: must be a finite number")
    return float(value)


def _rotations(rotation_depths_m: Sequence[float]) -> np.ndarray:
    rot = np.asarray(rotation_depths_m, dtype=float).reshape(-1)
    if not np.all(np.isfinite(rot)):
        raise ProfileError(f"rotation_depths_m = {rot.tolist()}: must be finite")
    if np.any(rot <= 0.0):
        raise ProfileError(f"rotation_depths_m = {rot.tolist()}: must be > 0 (depth 0 "
                           "defines the initial bending direction)")
    if np.any(np.diff(rot) <= 0.0):
        raise ProfileError(f"rotation_depths_m = {rot.tolist()}: must be strictly increasing")
    return rot


def _tip_path(depth: np.ndarray, kappa: float, rot: np.ndarray, l2: float,
              clip: bool = False) -> np.ndarray:
    """Tip deflection at validated depths; ``clip`` saturates unreachable depths."""
    out = np.zeros_like(depth)
    edges = np.concatenate(([0.0], rot, [np.inf]))
    theta0, y_r0, sign = 0.0, 0.0, 1.0
    for a, b in zip(edges[:-1], edges[1:]):
        if not np.any(depth >= a):
            break  # nothing left to evaluate (later segments may be unreachable)
        c = sign * kappa
        psi = math.atan(c * l2)
        mask = (depth >= a) & (depth < b)
        n = int(mask.sum())
        # Query points of this segment, then its end point if later depths need it.
        dx_t = np.append(depth[mask], [b] if np.any(depth >= b) else []) - a
        arg = math.sin(theta0 + psi) + c * math.cos(psi) * dx_t
        if clip:
            arg = np.clip(arg, -1.0, 1.0)
        elif np.any(np.abs(arg) > 1.0):
            raise ParameterError(
                f"curvature_1_m = {kappa!r}, tip_offset_m = {l2!r}: the needle turns "
                f"back (heading reaches 90 degrees) before depth {a + dx_t.max():g} m")
        theta = np.arcsin(arg) - psi
        dx_r = dx_t - l2 * (np.cos(theta) - math.cos(theta0))
        y_r = y_r0 + dx_r * np.tan(0.5 * (theta + theta0))
        out[mask] = (y_r + l2 * np.sin(theta))[:n]
        theta0, y_r0, sign = float(theta[-1]), float(y_r[-1]), -sign
    return out


def bicycle_deflection(depth_m: ArrayLike, curvature_1_m: float,
                       rotation_depths_m: Sequence[float] = (),
                       tip_offset_m: float = 0.0) -> np.ndarray:
    """Tip deflection of the planar bicycle model as a function of insertion depth.

    Parameters
    ----------
    depth_m : array_like
        Tip insertion depths x >= 0 [m], any shape and order.
    curvature_1_m : float
        Curvature kappa of the rear-wheel arcs [1/m]; kappa > 0 bends to +y first.
    rotation_depths_m : sequence of float
        Tip depths (> 0, strictly increasing) at which a 180-degree rotation
        flips the sign of the curvature [m].
    tip_offset_m : float
        Distance l2 >= 0 of the tip ahead of the rear wheel [m].

    Returns
    -------
    numpy.ndarray
        Tip deflection y [m], same shape as ``depth_m``; 0 at depth 0, where the
        heading is 0 too (the tip path's slope there is ``kappa * l2``).

    Raises
    ------
    ValueError
        On invalid input, or if the needle turns back (heading 90 deg) before a depth.
    """
    depth = np.asarray(depth_m, dtype=float)
    if not np.all(np.isfinite(depth)):
        raise ProfileError("depth_m: must be finite (no NaN or inf)")
    if np.any(depth < 0.0):
        raise ProfileError(f"depth_m: must be >= 0 (min {depth.min():g})")
    kappa = _finite_float("curvature_1_m", curvature_1_m)
    l2 = _finite_float("tip_offset_m", tip_offset_m)
    if l2 < 0.0:
        raise ParameterError(f"tip_offset_m = {l2!r}: must be >= 0")
    rot = _rotations(rotation_depths_m)
    return _tip_path(depth.reshape(-1), kappa, rot, l2).reshape(depth.shape)


@dataclass(frozen=True)
class BicycleFit:
    """Bicycle model fitted to one measured deflection-versus-depth curve (SI units).

    Parameters
    ----------
    curvature_1_m, curvature_stderr_1_m : float
        Fitted curvature kappa and its standard error [1/m].
    tip_offset_m : float
        Tip offset l2 [m], fitted or held fixed.
    rotation_depths_m : tuple of float
        Depths of the 180-degree rotations [m].
    rmse_m, max_error_m, final_deflection_m : float
        RMS and maximum absolute residual, model deflection at the last depth [m].
    n_points : int
        Number of measured points.
    depth_m, deflection_m : tuple of float
        The measured curve [m].
    tip_offset_stderr_m : float or None
        Standard error of l2 [m]; ``None`` when l2 was held fixed.
    """

    curvature_1_m: float
    curvature_stderr_1_m: float
    tip_offset_m: float
    rotation_depths_m: tuple[float, ...]
    rmse_m: float
    max_error_m: float
    final_deflection_m: float
    n_points: int
    depth_m: tuple[float, ...]
    deflection_m: tuple[float, ...]
    tip_offset_stderr_m: float | None = None

    def __post_init__(self) -> None:
        for name in ("rotation_depths_m", "depth_m", "deflection_m"):
            object.__setattr__(self, name, tuple(float(v) for v in np.ravel(getattr(self, name))))

    def predict(self, depth_m: ArrayLike) -> np.ndarray:
        """Model tip deflection [m] at ``depth_m`` [m]."""
        return bicycle_deflection(depth_m, self.curvature_1_m, self.rotation_depths_m,
                                  self.tip_offset_m)

    def to_pandas(self) -> pd.DataFrame:
        """Measured and model curves in mm, as a :class:`pandas.DataFrame`."""
        import pandas as pd
        x, y = np.array(self.depth_m), np.array(self.deflection_m)
        model = self.predict(x)
        return pd.DataFrame({"depth_mm": 1e3 * x, "measured_deflection_mm": 1e3 * y,
                             "bicycle_deflection_mm": 1e3 * model,
                             "residual_mm": 1e3 * (y - model)})

    def plot(self, ax: Axes | None = None) -> Axes:
        """Plot measured points and model curve (mm) on ``ax`` (a new figure if None)."""
        if ax is None:
            from matplotlib.figure import Figure  # no pyplot: backend independent
            ax = Figure().add_subplot()
        x = np.linspace(0.0, self.depth_m[-1], 400)
        ax.plot(1e3 * np.array(self.depth_m), 1e3 * np.array(self.deflection_m), "o",
                ms=3, label="measured")
        ax.plot(1e3 * x, 1e3 * self.predict(x), "-",
                label=f"bicycle, kappa = {self.curvature_1_m:.3g} 1/m")
        for i, d in enumerate(self.rotation_depths_m):
            ax.axvline(1e3 * d, ls=":", color="grey", label="rotation" if i == 0 else None)
        ax.set_xlabel("insertion depth [mm]")
        ax.set_ylabel("tip deflection [mm]")
        ax.legend()
        return ax

    def summary(self) -> dict[str, float | int | None]:
        """Scalar fields as a plain dict."""
        keys = ("curvature_1_m", "curvature_stderr_1_m", "tip_offset_m", "tip_offset_stderr_m",
                "rmse_m", "max_error_m", "final_deflection_m", "n_points")
        return {k: getattr(self, k) for k in keys}


def _measured(name: str, values: ArrayLike) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1:
        raise ProfileError(f"{name}: must be one-dimensional (got shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        raise ProfileError(f"{name}: must be finite (no NaN or inf)")
    return arr


def fit_bicycle(depth_m: ArrayLike, deflection_m: ArrayLike,
                rotation_depths_m: Sequence[float] = (), *, fit_tip_offset: bool = False,
                tip_offset_m: float = 0.0) -> BicycleFit:
    """Least-squares fit of the bicycle model to a measured deflection curve.

    Parameters
    ----------
    depth_m : array_like
        Measured tip depths [m], >= 0 and strictly increasing (at least 3).
    deflection_m : array_like
        Measured tip deflections [m], same length.
    rotation_depths_m : sequence of float
        Rotation depths [m], strictly increasing, > 0, within the measured range.
    fit_tip_offset : bool
        Also fit l2 within [0, ``MAX_TIP_OFFSET_M``]; otherwise l2 is held fixed.
    tip_offset_m : float
        Fixed l2 [m], or the start value when ``fit_tip_offset`` is True.

    Returns
    -------
    BicycleFit
        The fit; standard errors from ``inv(J^T J) * RSS / (n - p)`` (approximate
        when the fitted l2 sits on a bound).
    """
    x, y = _measured("depth_m", depth_m), _measured("deflection_m", deflection_m)
    if x.size != y.size:
        raise ProfileError(f"depth_m and deflection_m: lengths differ ({x.size} vs {y.size})")
    if x.size < 3:
        raise ProfileError(f"depth_m: at least 3 points are needed (got {x.size})")
    if x[0] < 0.0:
        raise ProfileError(f"depth_m: must be >= 0 (min {x[0]:g})")
    if np.any(np.diff(x) <= 0.0):
        raise ProfileError("depth_m: must be strictly increasing")
    rot = _rotations(rotation_depths_m)
    if rot.size and (rot[0] < x[0] or rot[-1] > x[-1]):
        raise ProfileError(f"rotation_depths_m = {rot.tolist()}: must lie within the "
                           f"measured depth_m range [{x[0]:g}, {x[-1]:g}] m")
    l2 = _finite_float("tip_offset_m", tip_offset_m)
    if not 0.0 <= l2 <= (MAX_TIP_OFFSET_M if fit_tip_offset else np.inf):
        raise ParameterError(f"tip_offset_m = {l2!r}: must be >= 0"
                             + (f" and <= {MAX_TIP_OFFSET_M}" if fit_tip_offset else ""))

    # Start: parabola y ~ kappa x^2 / 2 on the first segment, kept reachable.
    end = rot[0] if rot.size else x[-1]
    sel = (x > 0.0) & (x <= end)
    sel = sel if sel.sum() >= 1 else x > 0.0
    kappa0 = 2.0 * np.sum(y[sel] * x[sel] ** 2) / np.sum(x[sel] ** 4)
    kappa0 = float(np.clip(kappa0, -0.9 / end, 0.9 / end))

    def residual(p: np.ndarray) -> np.ndarray:
        return _tip_path(x, p[0], rot, p[1] if fit_tip_offset else l2, clip=True) - y

    if fit_tip_offset:
        p0, bounds = [kappa0, l2], ([-np.inf, 0.0], [np.inf, MAX_TIP_OFFSET_M])
    else:
        p0, bounds = [kappa0], (-np.inf, np.inf)
    res = least_squares(residual, p0, bounds=bounds, x_scale="jac", method="trf",
                        ftol=1e-14, xtol=1e-14, gtol=1e-14, max_nfev=2000)
    if not res.success:
        warnings.warn(f"fit_bicycle: least_squares did not converge ({res.message})",
                      RuntimeWarning, stacklevel=2)
    kappa = float(res.x[0])
    l2_fit = float(res.x[1]) if fit_tip_offset else l2
    model = bicycle_deflection(x, kappa, rot, l2_fit)  # raises if the path turns back
    r = model - y
    cov = np.linalg.pinv(res.jac.T @ res.jac) * float(r @ r) / (x.size - res.x.size)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return BicycleFit(
        curvature_1_m=kappa, curvature_stderr_1_m=float(se[0]), tip_offset_m=l2_fit,
        rotation_depths_m=tuple(rot), rmse_m=float(np.sqrt(np.mean(r ** 2))),
        max_error_m=float(np.max(np.abs(r))), final_deflection_m=float(model[-1]),
        n_points=int(x.size), depth_m=tuple(x), deflection_m=tuple(y),
        tip_offset_stderr_m=float(se[1]) if fit_tip_offset else None)
