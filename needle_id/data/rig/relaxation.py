"""Indentation relaxation of the phantom: flat-punch Sneddon force with a Prony modulus."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .sensors import MotionPlan, trapezoid_moves
from .truth import RelaxationTruth

__all__ = ["indenter_force_N", "relaxation_record"]


def indenter_force_N(plan: MotionPlan, youngs_modulus_Pa: float, poisson_ratio: float,
                     model: RelaxationTruth) -> NDArray[np.float64]:
    """Force on a flat cylindrical punch for an arbitrary indentation history.

    Parameters
    ----------
    plan : MotionPlan
        Indenter depth ``delta(t)`` (``position_m``) on a uniform clock.
    youngs_modulus_Pa : float
        Long-time (relaxed) modulus ``E_inf`` of the tissue.
    poisson_ratio : float
        Poisson ratio nu.
    model : RelaxationTruth
        Indenter diameter and Prony terms ``E(t) = E_inf (1 + sum g_i exp(-t/tau_i))``.

    Returns
    -------
    ndarray
        ``F(t) = 2 a / (1 - nu^2) * int_0^t E(t - s) d(delta)/ds ds`` [N] (Sneddon's
        flat punch with the viscoelastic correspondence principle).  The hereditary
        integral is evaluated exactly for a piecewise-linear delta by recursive
        convolution.
    """
    a = 0.5e-3 * model.indenter_diameter_mm
    c = 2.0 * a * youngs_modulus_Pa / (1.0 - poisson_ratio**2)
    t, d = plan.time_s, plan.position_m
    dt = np.diff(t)
    dd = np.diff(d)
    force = c * d.copy()
    for g, tau in zip(model.prony_ratios, model.prony_tau_s):
        e = np.exp(-dt / tau)
        # contribution of a linear segment of slope r over dt: r tau (1 - e)
        inc = np.where(dt > 0, dd / dt, 0.0) * tau * (1.0 - e)
        h = np.empty_like(d)
        h[0] = 0.0
        for k in range(dt.size):          # short recursion (1 kHz, ~60 s): fine in Python
            h[k + 1] = h[k] * e[k] + inc[k]
        force += c * g * h
    return force


def relaxation_record(rng: np.random.Generator, depth_mm: float, velocity_mm_s: float, hold_s: float,
                      pre_s: float, youngs_modulus_Pa: float, poisson_ratio: float,
                      model: RelaxationTruth) -> dict[str, NDArray[np.float64]]:
    """One indentation test: ramp at ``velocity_mm_s`` to ``depth_mm`` and hold.

    Returns the columns ``time_s, indenter_position_mm, force_N`` with load-cell
    noise, a small bias and quantisation (1 kHz by default).
    """
    plan = trapezoid_moves([(pre_s, 1e-3 * depth_mm, 1e-3 * velocity_mm_s), (hold_s, 1e-3 * depth_mm, 0.0)],
                           1e-3 * model.acceleration_mm_s2, rate_Hz=model.sample_rate_Hz)
    f = indenter_force_N(plan, youngs_modulus_Pa, poisson_ratio, model)
    f = f + rng.normal(0.0, model.bias_N) + rng.normal(0.0, model.noise_N, f.size)
    f = np.round(f / model.resolution_N) * model.resolution_N
    pos = np.round(1e3 * plan.position_m / model.position_resolution_mm) * model.position_resolution_mm
    return {"time_s": plan.time_s, "indenter_position_mm": pos, "force_N": f}
