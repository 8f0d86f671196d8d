"""The paper's delay-state form (25)-(28) for constant insertion velocity.

A cross-check of the depth-stored path of :mod:`needle_id.model.simulator`
with an independent representation and integrator.

For constant V the delayed tissue term of (24) is a convolution of the tip
deflection with the mode kernels; (25)-(26) turn it into extra ODE states.
Written as first-order ODEs in time, with ``b = beta_i / l`` and
``w = sum(phi)`` the tip deflection, the states are the convolution moments

* ``Mc_i, Ms_i`` (the paper's trigonometric states varphi_ij):
  ``Mc' = V (w - b Ms)``, ``Ms' = V b Mc``;
* ``Me_i, Mf_i`` (the paper's hyperbolic states chi_ij):
  ``Me' = V (w - b Me)``, ``Mf' = V (w exp(-b l) + b Mf)``;

and the delayed term of (24) is ``K_s g_i`` with
``g_i = c1 Mc + c2 Ms + c3 Me + c4 Mf`` (the ``varsigma`` of (28)).  (The
printed (25) has a derivative on phi in its second line and the opposite sign
convention for lambda; the form above follows from (24) directly, see
``docs/model.md``.)  The ODE of size 6n is solved with SciPy's adaptive Radau
IIA method and an analytic Jacobian, restarted at every rotation and at the end
of the bevel build-up.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from ..errors import ProfileError
from ..params import NeedleParams, TemplateParams, TissueParams
from .forces import cutting_components_N, cutting_force_N, entry_factor, lugre_response
from .modes import mode_set
from .profile import RotationSchedule
from .settings import SimulationSettings
from .tables import galerkin_tables, hermite_eval, mass_stiffness

__all__ = ["simulate_delay_form"]


def simulate_delay_form(needle: NeedleParams, tissue: TissueParams, velocity_m_s: float,
                        depth_m: float, rotations: RotationSchedule | None = None,
                        template: TemplateParams | None = None,
                        settings: SimulationSettings | None = None, *, rtol: float = 1e-6,
                        n_out: int = 1401) -> dict[str, np.ndarray]:
    """Constant-velocity insertion solved in the paper's delay-state form.

    Returns
    -------
    dict
        ``time_s``, ``depth_m``, ``tip_deflection_m`` and ``phi`` at ``n_out`` times.
    """
    settings = settings or SimulationSettings()
    rotations = rotations or RotationSchedule()
    if depth_m > needle.length_m:
        raise ProfileError(f"depth {1e3 * depth_m:g} mm is beyond the needle length")
    V = float(velocity_m_s)
    n, l = settings.n_modes, needle.length_m
    modes = mode_set(n, l)
    tabs = galerkin_tables(n, l, settings.table_step_m)
    b = modes.wavenumber_1_m
    c = modes.tip_kernel_coefficients()
    Mm, Km = mass_stiffness(needle.mass_per_length_kg_m, needle.bending_stiffness_Nm2, modes)
    M, K = float(Mm[0, 0]), np.diag(Km)
    dWl = modes.dW(l)
    Q0 = tabs.Q0
    Ks, Cs = tissue.stiffness_Ks_N_m2, tissue.damping_Cs_Ns_m2
    fc = float(cutting_force_N(V, tissue, needle))
    fxi0, feta0 = (float(v) for v in cutting_components_N(fc, needle))
    T_end = depth_m / V
    rot_t = np.array([d / V for d in rotations.depths_m] if rotations.depths_m else rotations.times_s)
    tipcorr = 1.0 if settings.tip_force == "resolved" else 0.0
    material = settings.damping_frame == "material"
    ebl = np.exp(-b * l)
    fr = tissue.friction
    kt = template.distributed_stiffness_N_m2 if template is not None else 0.0

    def matrices(t: float):
        X = V * t
        A = hermite_eval(tabs.A, tabs.dA, tabs.step_m, X)
        Q1 = hermite_eval(tabs.Q1, tabs.dQ1, tabs.step_m, X)
        base = np.diag(K) + Ks * A
        qf = 0.0 if fr.is_zero else float(lugre_response(np.array([t]), np.array([0.0, T_end]),
                                                          np.array([V]), fr)[0])
        base = base + qf * Q1
        if template is not None:
            lo = np.clip(l - X - template.distance_m - template.length_m, 0.0, l)
            hi = np.clip(l - X - template.distance_m, 0.0, l)
            base = base + kt * (hermite_eval(tabs.A, tabs.dA, tabs.step_m, l - lo)
                                - hermite_eval(tabs.A, tabs.dA, tabs.step_m, l - hi))
        if material:
            base = base - Cs * V * hermite_eval(tabs.E, tabs.dE, tabs.step_m, X)
        return X, A, base

    def forces(t: float, sign: float):
        X = V * t
        f = float(entry_factor(X, needle.bevel_length_m, settings.entry))
        return f * fxi0, sign * f * feta0

    def rhs(t, y, sign):
        phi, v, m = y[:n], y[n:2 * n], y[2 * n:].reshape(n, 4)
        X, A, base = matrices(t)
        fxi, feta = forces(t, sign)
        psi = dWl @ phi
        w = phi.sum()
        g = (c * m).sum(axis=1)
        force = (feta - tipcorr * fxi * psi) - base @ phi - (fxi + feta * psi) * (Q0 @ phi) \
            - Cs * A @ v + Ks * g
        dm = np.empty((n, 4))
        dm[:, 0] = V * (w - b * m[:, 1])
        dm[:, 1] = V * b * m[:, 0]
        dm[:, 2] = V * (w - b * m[:, 2])
        dm[:, 3] = V * (w * ebl + b * m[:, 3])
        return np.concatenate([v, force / M, dm.ravel()])

    def jac(t, y, sign):
        phi = y[:n]
        X, A, base = matrices(t)
        fxi, feta = forces(t, sign)
        psi = dWl @ phi
        J = np.zeros((6 * n, 6 * n))
        J[:n, n:2 * n] = np.eye(n)
        dF = -base - (fxi + feta * psi) * Q0 - feta * np.outer(Q0 @ phi, dWl) \
            - tipcorr * fxi * np.outer(np.ones(n), dWl)
        J[n:2 * n, :n] = dF / M
        J[n:2 * n, n:2 * n] = -Cs * A / M
        for i in range(n):
            for k in range(4):
                J[n + i, 2 * n + 4 * i + k] = Ks * c[i, k] / M
            r = 2 * n + 4 * i
            J[r + 0, :n] = V
            J[r + 0, r + 1] = -V * b[i]
            J[r + 1, r + 0] = V * b[i]
            J[r + 2, :n] = V
            J[r + 2, r + 2] = -V * b[i]
            J[r + 3, :n] = V * ebl[i]
            J[r + 3, r + 3] = V * b[i]
        return J

    breaks = sorted(set([0.0, T_end] + [float(x) for x in rot_t]
                        + ([needle.bevel_length_m / V] if settings.entry == "ramped"
                           and needle.bevel_length_m / V < T_end else [])))
    t_out = np.linspace(0.0, T_end, n_out)
    y = np.zeros(6 * n)
    ts, ys = [0.0], [y.copy()]
    for a, bnd in zip(breaks[:-1], breaks[1:]):
        sign = rotations.initial_sign * (-1.0) ** np.searchsorted(rot_t, 0.5 * (a + bnd))
        sel = t_out[(t_out > a) & (t_out <= bnd)]
        sol = solve_ivp(rhs, (a, bnd), y, method="Radau", jac=jac, args=(sign,), rtol=rtol,
                        atol=1e-14, dense_output=True, first_step=1e-9)
        if not sol.success:
            raise RuntimeError(f"delay-state integration failed: {sol.message}")
        y = sol.y[:, -1].copy()
        if sel.size:
            ts.extend(sel.tolist())
            ys.extend(sol.sol(sel).T)
    Y = np.array(ys)
    t_arr = np.array(ts)
    return dict(time_s=t_arr, depth_m=V * t_arr, tip_deflection_m=Y[:, :n].sum(axis=1), phi=Y[:, :n])
