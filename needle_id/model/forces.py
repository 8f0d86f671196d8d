"""Needle-tissue interaction force laws: fracture cutting force, entry build-up, LuGre.

* Cutting (eqs. 20-22 with A(V) = 1): ``F_c = w_c K_ID(V)^2 / E'`` with
  ``K_ID = K_I0 / (1 - (V / V_l)^m)`` and ``E' = E / (1 - nu^2)``; components
  ``F_c_xi = F_c sin(alpha)`` (axial) and ``F_c_eta = F_c cos(alpha)``
  (transverse), so that ``F_c_xi = F_c_eta tan(alpha)`` as in the paper.
* Entry build-up: the fraction of the bevel inside the tissue scales the force
  (``"ramped"``) or the full force acts from first contact (``"literal"``).
* LuGre friction per unit inserted length, integrated exactly for a
  piecewise-constant velocity.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ImplausibleForceError, ParameterError
from ..params import LuGreParams, NeedleParams, TissueParams

__all__ = [
    "EntryMode",
    "PLAUSIBLE_CUTTING_FORCE_N",
    "cutting_force_N",
    "cutting_components_N",
    "entry_factor",
    "check_cutting_force",
    "lugre_steady_N_m",
    "lugre_response",
    "lugre_segments",
]

EntryMode = Literal["ramped", "literal"]

#: Range of cutting forces (magnitude) regarded as physically plausible [N].
PLAUSIBLE_CUTTING_FORCE_N = (1e-3, 20.0)


def cutting_force_N(velocity_m_s: ArrayLike, tissue: TissueParams, needle: NeedleParams) -> NDArray:
    """Magnitude of the fracture cutting force F_c(V) of (20)-(22) [N].

    Raises
    ------
    ParameterError
        If any velocity reaches the limiting crack speed V_l.
    """
    v = np.abs(np.asarray(velocity_m_s, dtype=float))
    vl = tissue.limiting_crack_speed_m_s
    if np.any(v >= vl):
        raise ParameterError(
            f"insertion velocity {1e3 * float(v.max()):.4g} mm/s reaches the limiting crack "
            f"speed V_l = {1e3 * vl:.4g} mm/s of tissue '{tissue.name}'; K_ID of eq. (21) is "
            "singular there")
    kid = tissue.K_I0_Pa_sqrt_m / (1.0 - (v / vl) ** tissue.crack_exponent_m)
    return needle.effective_cutting_width_m * kid**2 / tissue.plane_strain_modulus_Pa


def cutting_components_N(magnitude_N: ArrayLike, needle: NeedleParams) -> tuple[NDArray, NDArray]:
    """Split F_c into (axial F_c_xi, transverse F_c_eta) by the bevel angle."""
    f = np.asarray(magnitude_N, dtype=float)
    a = needle.bevel_angle_rad
    return f * math.sin(a), f * math.cos(a)


def entry_factor(depth_m: ArrayLike, bevel_length_m: float, mode: EntryMode) -> NDArray:
    """Fraction of the cutting force acting at tip depth ``depth_m``.

    ``"literal"``: 1 as soon as the tip is in the tissue (depth > 0).
    ``"ramped"``: linear build-up ``depth / l_b`` while the bevel enters, then 1.
    """
    d = np.asarray(depth_m, dtype=float)
    if mode == "literal":
        return (d > 0.0).astype(float)
    if mode == "ramped":
        return np.clip(d / bevel_length_m, 0.0, 1.0)
    raise ParameterError(f"entry = {mode!r}: must be 'ramped' or 'literal'")


def check_cutting_force(force_N: ArrayLike, tissue: TissueParams, *, allow: bool = False) -> None:
    """Refuse cutting forces outside :data:`PLAUSIBLE_CUTTING_FORCE_N`.

    Parameters
    ----------
    force_N : array_like
        Cutting-force magnitudes over the velocities of a run [N].
    tissue : TissueParams
        Tissue, named in the message.
    allow : bool
        Warn with :class:`~needle_id.errors.ImplausibleForceWarning` instead of raising.
    """
    import warnings

    from ..errors import ImplausibleForceWarning

    f = np.asarray(force_N, dtype=float)
    lo, hi = PLAUSIBLE_CUTTING_FORCE_N
    if f.size == 0 or (f.min() >= lo and f.max() <= hi):
        return
    msg = (f"cutting force of tissue '{tissue.name}' is {f.min():.3g} to {f.max():.3g} N, outside "
           f"the plausible range {lo:g} to {hi:g} N (K_I0 = {tissue.K_I0_Pa_sqrt_m:.4g} Pa sqrt(m); "
           "see MODEL-NOTES point 8)")
    if allow:
        warnings.warn(msg, ImplausibleForceWarning, stacklevel=3)
    else:
        raise ImplausibleForceError(msg + "; pass allow_implausible_force=True to run anyway")


def lugre_steady_N_m(velocity_m_s: ArrayLike, p: LuGreParams) -> NDArray:
    """Steady-state LuGre friction per unit length, signed with the velocity [N/m]."""
    v = np.asarray(velocity_m_s, dtype=float)
    g = p.coulomb_N_m + (p.static_N_m - p.coulomb_N_m) * np.exp(-(v / p.stribeck_velocity_m_s) ** 2)
    return np.sign(v) * g + p.viscous_Ns_m2 * v


def lugre_response(times_s: NDArray, knot_times_s: NDArray, knot_velocity_m_s: NDArray,
                   p: LuGreParams) -> NDArray:
    """LuGre friction per unit length [N/m] at ``times_s`` for a piecewise-constant velocity.

    Parameters
    ----------
    times_s : ndarray
        Sorted evaluation times.
    knot_times_s : ndarray
        Knot times of the piecewise-linear position; the velocity on
        ``[knot_times_s[j], knot_times_s[j+1])`` is ``knot_velocity_m_s[j]``.
    knot_velocity_m_s : ndarray
        Segment velocities, one fewer than knots.
    p : LuGreParams
        Friction parameters; the bristle state starts at zero.

    Returns
    -------
    ndarray
        ``sigma0 z + sigma1 dz/dt + sigma2 v`` at each time: the friction
        force per unit inserted length opposing the motion (positive while inserting).

    Notes
    -----
    With constant v the bristle ODE ``dz/dt = v - sigma0 |v| z / g(v)`` is linear
    and is solved exactly: ``z -> z_ss + (z - z_ss) exp(-sigma0 |v| dt / g)``.
    """
    t = np.asarray(times_s, dtype=float)
    if p.is_zero:
        return np.zeros_like(t)
    kt = np.asarray(knot_times_s, dtype=float)
    kv = np.asarray(knot_velocity_m_s, dtype=float)
    z_start, zss, rate, g = lugre_segments(kt, kv, p)
    s0 = p.bristle_stiffness_N_m2
    seg = np.clip(np.searchsorted(kt, t, side="left") - 1, 0, kv.size - 1)
    dt = t - kt[seg]
    z_t = zss[seg] + (z_start[seg] - zss[seg]) * np.exp(-rate[seg] * dt)
    v = kv[seg]
    zdot = v - s0 * np.abs(v) * z_t / g[seg]
    return s0 * z_t + p.bristle_damping_Ns_m2 * zdot + p.viscous_Ns_m2 * v


def lugre_segments(knot_times_s: NDArray, knot_velocity_m_s: NDArray,
                   p: LuGreParams) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Per-segment constants of the exact LuGre solution for a piecewise-constant velocity.

    Returns ``(z_start, z_ss, rate, g)``: bristle state at each segment start,
    its steady state, decay rate ``sigma0 |v| / g(v)`` and ``g(v)``; on segment j
    ``z(t) = z_ss + (z_start - z_ss) exp(-rate (t - t_j))``.
    """
    kt = np.asarray(knot_times_s, dtype=float)
    kv = np.asarray(knot_velocity_m_s, dtype=float)
    s0 = p.bristle_stiffness_N_m2
    g = p.coulomb_N_m + (p.static_N_m - p.coulomb_N_m) * np.exp(-(kv / p.stribeck_velocity_m_s) ** 2)
    g = np.maximum(g, 1e-300)
    zss = np.sign(kv) * g / s0
    rate = s0 * np.abs(kv) / g
    decay = np.exp(-rate * np.diff(kt))
    z_start = np.empty_like(kv)
    z = 0.0
    for j in range(kv.size):
        z_start[j] = z
        z = zss[j] + (z - zss[j]) * decay[j]
    return z_start, zss, rate, g
