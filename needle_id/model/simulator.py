"""Forward simulator of the two-body needle model (depth-stored cutting path).

``simulate`` is the one entry point: parameter sets and an insertion in, a
:class:`~needle_id.model.result.SimulationResult` out.  The physics follows the
paper's eqs. (12)-(23) with the decisions of ``docs/model.md``; the time
stepping is in :mod:`needle_id.model.kernel`.
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from .. import __version__
from ..errors import ParameterError, ProfileError
from ..params import CarrierParams, NeedleParams, TemplateParams, TissueParams
from .forces import check_cutting_force, cutting_components_N, cutting_force_N, entry_factor, lugre_response
from .grid import graded_time_grid
from .kernel import run_kernel
from .modes import mode_set
from .profile import InsertionProfile, RotationSchedule
from .result import SimulationResult
from .settings import SimulationSettings
from .tables import galerkin_tables, hermite_eval, mass_stiffness

__all__ = ["simulate", "simulate_constant_velocity"]

_RADAU_C = np.array([1.0 / 3.0, 1.0])


def _check_geometry(needle: NeedleParams, profile: InsertionProfile,
                    template: TemplateParams | None) -> None:
    depth = profile.max_depth_m
    if depth > needle.length_m:
        raise ProfileError(f"insertion depth {1e3 * depth:g} mm is beyond the needle length "
                           f"{1e3 * needle.length_m:g} mm (allowed: 0 < depth <= length)")
    if template is not None:
        room = needle.length_m - template.distance_m - template.length_m
        if depth > room:
            raise ProfileError(
                f"insertion depth {1e3 * depth:g} mm drives the carrier into the template: with "
                f"the template at {1e3 * template.distance_m:g} mm from the tissue and "
                f"{1e3 * template.length_m:g} mm long the depth must be <= {1e3 * room:g} mm")


def _running_max(profile: InsertionProfile, t: np.ndarray) -> np.ndarray:
    """max over [0, t] of X for a piecewise-linear profile."""
    kt, kx = profile.time_s, profile.position_m
    cm = np.maximum.accumulate(kx)
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, kt.size - 1)
    return np.maximum(cm[seg], profile.position(t))


def simulate(needle: NeedleParams, tissue: TissueParams, profile: InsertionProfile,
             rotations: RotationSchedule | None = None, template: TemplateParams | None = None,
             carrier: CarrierParams | None = None,
             settings: SimulationSettings | None = None) -> SimulationResult:
    """Simulate one needle insertion.

    Parameters
    ----------
    needle, tissue : NeedleParams, TissueParams
        Parameter sets.
    profile : InsertionProfile
        Carrier position X(t); the tip is at the tissue surface at X = 0.
    rotations : RotationSchedule, optional
        180-degree axial rotations (by depth or time) and the initial bevel sign.
    template : TemplateParams, optional
        Grid template; ``None`` (default) means no template.
    carrier : CarrierParams, optional
        Carrier mass for the base forces (default: Table II, 0.045 kg).
    settings : SimulationSettings, optional
        Numerical and modelling settings (converged defaults).

    Returns
    -------
    SimulationResult
    """
    t_start = time.perf_counter()
    settings = settings or SimulationSettings()
    rotations = rotations or RotationSchedule()
    carrier = carrier or CarrierParams()
    _check_geometry(needle, profile, template)
    n, l = settings.n_modes, needle.length_m
    modes = mode_set(n, l)
    tabs = galerkin_tables(n, l, settings.table_step_m)
    rhoA, EI = needle.mass_per_length_kg_m, needle.bending_stiffness_Nm2

    # ---- time grid ----------------------------------------------------------
    rot_t = rotations.event_times_s(profile)
    v_ref = profile.max_speed_m_s
    if v_ref <= 0:
        raise ProfileError("the insertion profile never moves")
    h_nom = settings.step_m / v_ref
    events = np.concatenate([rot_t, profile.breakpoints_s()])
    t = graded_time_grid(profile.duration_s, events, h_nom,
                         settings.grading_first_fraction, settings.grading_growth)
    h = np.diff(t)
    xi, wq = np.polynomial.legendre.leggauss(settings.quadrature_points)
    xi, wq = 0.5 * (xi + 1.0), 0.5 * wq
    ts = t[:-1, None] + _RADAU_C[None, :] * h[:, None]                          # (N, 2)
    tq = t[:-1, None, None] + _RADAU_C[None, :, None] * xi[None, None, :] * h[:, None, None]
    X = profile.position(t)
    Xs, Vs = profile.position(ts), profile.velocity(ts)
    Xq, Vq = profile.position(tq), profile.velocity(tq)
    # cutting happens where the tip advances into uncut tissue
    tol = 1e-12 + 1e-9 * profile.max_depth_m
    fresh_q = (Xq >= _running_max(profile, tq) - tol) & (Vq > 0)
    fresh_s = (Xs >= _running_max(profile, ts) - tol) & (Vs > 0)

    # ---- forces fixed by the motion --------------------------------------------
    v_cut = Vs[fresh_s]
    if v_cut.size:
        mags = cutting_force_N(np.array([v_cut.min(), v_cut.max()]), tissue, needle)
        check_cutting_force(mags, tissue, allow=settings.allow_implausible_force)
    Fc = np.where(fresh_s, cutting_force_N(np.where(fresh_s, Vs, 0.0), tissue, needle), 0.0)
    Fc = Fc * entry_factor(Xs, needle.bevel_length_m, settings.entry)
    sign = rotations.initial_sign * (-1.0) ** np.searchsorted(rot_t, ts, side="left")
    Fxi, Feta = cutting_components_N(Fc, needle)
    Feta = sign * Feta
    fric = tissue.friction
    qf = lugre_response(ts.ravel(), profile.time_s, profile.segment_velocity_m_s, fric).reshape(ts.shape)

    # ---- template matrices -----------------------------------------------------
    if template is not None:
        kt = template.distributed_stiffness_N_m2
        lo = np.clip(l - Xs - template.distance_m - template.length_m, 0.0, l)
        hi = np.clip(l - Xs - template.distance_m, 0.0, l)
        Tk = kt * (hermite_eval(tabs.A, tabs.dA, tabs.step_m, l - lo)
                   - hermite_eval(tabs.A, tabs.dA, tabs.step_m, l - hi))
    else:
        Tk = np.zeros(Xs.shape + (n, n))

    M, K = mass_stiffness(rhoA, EI, modes)
    dWl = modes.dW(l)
    ccoef = modes.tip_kernel_coefficients()
    out = run_kernel(M, K, np.ascontiguousarray(tabs.Q0), dWl, ccoef, modes.wavenumber_1_m, l,
                     tabs.A, tabs.dA, tabs.Q1, tabs.dQ1, tabs.E, tabs.dE, tabs.step_m,
                     t, X, Xs, Vs, Feta, Fxi, qf, np.ascontiguousarray(Tk),
                     Xq, Vq, fresh_q, xi, wq,
                     tissue.stiffness_Ks_N_m2, tissue.damping_Cs_Ns_m2,
                     settings.damping_frame == "material",
                     1.0 if settings.tip_force == "resolved" else 0.0,
                     settings.max_slope_iterations, settings.slope_tolerance)
    phi, dphi, ddphi, moments, P0, P1, pdepth, pval, iters = out

    # ---- base forces (12a-c) ----------------------------------------------------
    # quantities at the grid nodes: stage-2 values of step k are those at t[k+1]
    def at_nodes(stage_vals: np.ndarray, first: float = 0.0) -> np.ndarray:
        return np.concatenate([[first], stage_vals[:, 1]])

    Fxi_n, Feta_n, qf_n = at_nodes(Fxi), at_nodes(Feta), at_nodes(qf)
    V_n = profile.velocity(t)
    acc_n = profile.acceleration(t)
    w_tip = phi.sum(axis=1)
    psi = phi @ dWl
    Ks, Cs = tissue.stiffness_Ks_N_m2, tissue.damping_Cs_Ns_m2
    a0X = hermite_eval(tabs.a0, tabs.da0, tabs.step_m, X)
    a1X = hermite_eval(tabs.a1, tabs.da1, tabs.step_m, X)
    a0l, a1l = tabs.a0[-1], tabs.a1[-1]
    w_entry = np.einsum("ti,ti->t", modes.W(l - X), phi)         # w at the tissue surface
    tip_y = Feta_n - Fxi_n * psi                                   # transverse tip force
    tip_x = Fxi_n + Feta_n * psi                                   # axial compression at the tip
    damp_rate = np.einsum("ti,ti->t", a0X, dphi)
    damp_mom = np.einsum("ti,ti->t", a1X, dphi)
    if settings.damping_frame == "material":
        damp_rate = damp_rate - V_n * (w_tip - w_entry)
        damp_mom = damp_mom - V_n * (l * w_tip - (l - X) * w_entry - np.einsum("ti,ti->t", a0X, phi))
    tissue_y = -(Ks * (np.einsum("ti,ti->t", a0X, phi) - P0) + Cs * damp_rate)
    tissue_m = -(Ks * (np.einsum("ti,ti->t", a1X, phi) - (l * P0 - P1)) + Cs * damp_mom)
    if template is not None:
        lo_n = np.clip(l - X - template.distance_m - template.length_m, 0.0, l)
        hi_n = np.clip(l - X - template.distance_m, 0.0, l)
        span0 = (hermite_eval(tabs.a0, tabs.da0, tabs.step_m, l - lo_n)
                 - hermite_eval(tabs.a0, tabs.da0, tabs.step_m, l - hi_n))
        span1 = (hermite_eval(tabs.a1, tabs.da1, tabs.step_m, l - lo_n)
                 - hermite_eval(tabs.a1, tabs.da1, tabs.step_m, l - hi_n))
        templ_y = -kt * np.einsum("ti,ti->t", span0, phi)
        templ_m = -kt * np.einsum("ti,ti->t", span1, phi)
    else:
        templ_y = templ_m = np.zeros_like(t)
    fric_y = -qf_n * (w_tip - w_entry)
    fric_m = -qf_n * (l * w_tip - (l - X) * w_entry) + qf_n * np.einsum("ti,ti->t", a0X, phi)
    fy_total = tip_y + tissue_y + templ_y + fric_y
    friction = qf_n * X
    Fx = carrier.mass_kg * acc_n + tip_x + friction
    Fy = carrier.mass_kg * carrier.gravity_m_s2 + rhoA * ddphi @ a0l - fy_total
    Mz = (-rhoA * (V_n * (dphi @ a0l) + acc_n * (phi @ a0l) + ddphi @ a1l)
          + w_tip * tip_x + qf_n * np.einsum("ti,ti->t", a0X, phi)
          + l * tip_y + tissue_m + templ_m + fric_m)

    info = dict(
        label=profile.label,
        needle=asdict(needle), tissue=asdict(tissue),
        template=asdict(template) if template is not None else None,
        carrier=asdict(carrier), settings=asdict(settings),
        rotations=dict(depths_m=list(rotations.depths_m), times_s=list(rotations.times_s),
                       initial_sign=rotations.initial_sign, event_times_s=rot_t.tolist()),
        step_mm=1e3 * settings.step_m, n_steps=int(h.size),
        max_slope_iterations_used=int(iters.max()) if iters.size else 0,
        package_version=__version__,
        run_time_s=time.perf_counter() - t_start,
    )
    for a in (t, X, phi, dphi, ddphi):
        a.setflags(write=False)
    return SimulationResult(
        time_s=t, depth_m=X, phi=phi, dphi=dphi, ddphi=ddphi,
        tip_deflection_m=w_tip, tip_slope_rad=psi,
        cutting_axial_N=Fxi_n, cutting_transverse_N=Feta_n, friction_N=friction,
        Fx_N=Fx, Fy_N=Fy, Mz_Nm=Mz, path_depth_m=pdepth, path_deflection_m=pval,
        modes=modes, info=info)


def simulate_constant_velocity(needle: NeedleParams, tissue: TissueParams, velocity_m_s: float,
                               depth_m: float, **kwargs) -> SimulationResult:
    """Shorthand for :func:`simulate` with :meth:`InsertionProfile.constant_velocity`."""
    if velocity_m_s <= 0:
        raise ParameterError(f"velocity = {velocity_m_s!r} m/s: must be > 0")
    return simulate(needle, tissue, InsertionProfile.constant_velocity(velocity_m_s, depth_m), **kwargs)
