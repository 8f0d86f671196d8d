"""Upstream (fixed) parameters of the final fit whose uncertainty must be carried into it.

The final fit holds the cutting parameters K_I0, V_l, m at the cutting fit's
values. A :class:`Nuisance` describes them in the cutting fit's own, nearly
linear coordinates ``z = (K_I0, u, m)`` with ``V_l = V_max (1 + exp(u))``
(``V_max`` the fastest cutting velocity), together with the fit's covariance in
``z``; :mod:`needle_id.identify.uncertainty` propagates it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from ..params import TissueParams

__all__ = ["Nuisance", "cutting_nuisance", "u_from_vl", "vl_from_u"]


def vl_from_u(u: float, vmax_m_s: float) -> float:
    """The limiting crack speed ``V_l = V_max (1 + exp(u))`` [m/s] of the coordinate ``u``.

    ``u`` is clipped at 700 so that ``exp`` cannot overflow (``V_l`` is then
    ~1e304 ``V_max``, no velocity dependence).
    """
    return float(vmax_m_s) * (1.0 + math.exp(min(float(u), 700.0)))


def u_from_vl(vl_m_s: float, vmax_m_s: float) -> float:
    """The coordinate ``u = log(V_l / V_max - 1)`` of a limiting crack speed above ``V_max``.

    The inverse of :func:`vl_from_u`; ``V_l <= V_max`` gives about -690, not an error.
    """
    return math.log(max(float(vl_m_s) / float(vmax_m_s) - 1.0, 1e-300))


@dataclass(frozen=True, eq=False)
class Nuisance:
    """Uncertain fixed parameters in coordinates ``z`` with covariance ``covariance``.

    Attributes
    ----------
    names : tuple of str
        Names of the coordinates (for reports).
    z : ndarray
        Their values at the estimate.
    covariance : ndarray
        Covariance of ``z``.
    vmax_m_s : float
        Fastest cutting velocity (defines ``u``).
    """

    names: tuple[str, ...]
    z: NDArray
    covariance: NDArray
    vmax_m_s: float

    @property
    def sd(self) -> NDArray:
        """Standard deviations of the coordinates."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def tissue(self, base: TissueParams, z: NDArray) -> TissueParams:
        """``base`` with the cutting parameters set from coordinates ``z``."""
        k0, u, m = (float(v) for v in z)
        return dataclasses.replace(base, K_I0_Pa_sqrt_m=k0, crack_exponent_m=m,
                                   limiting_crack_speed_m_s=vl_from_u(min(u, 50.0), self.vmax_m_s))


def cutting_nuisance(cutting: Mapping[str, Any]) -> Nuisance | None:
    """The cutting fit's :class:`Nuisance` from its stage result (``None`` without a covariance).

    ``cutting`` needs ``best_fit`` (K_I0, V_l, m), ``covariance_internal`` (3 x 3 in
    ``(K_I0, u, m)``) and ``vmax_m_s``.
    """
    cov = cutting.get("covariance_internal")
    vmax = cutting.get("vmax_m_s")
    bf = cutting.get("best_fit") or {}
    if cov is None or vmax is None or not bf:
        return None
    cov = np.asarray(cov, float)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        return None
    vl = float(bf["limiting_crack_speed_m_s"])
    u = u_from_vl(vl, vmax) if math.isfinite(vl) else 50.0
    return Nuisance(names=("K_I0_Pa_sqrt_m", "u = log(V_l/V_max - 1)", "crack_exponent_m"),
                    z=np.array([float(bf["K_I0_Pa_sqrt_m"]), u, float(bf["crack_exponent_m"])]),
                    covariance=cov, vmax_m_s=float(vmax))
