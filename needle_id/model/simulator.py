"""Forward simulator of the two-body needle model (depth-stored cutting path).

``simulate`` is the one entry point: parameter sets and an insertion in, a
:class:`~needle_id.model.result.SimulationResult` out.  The physics follows the
paper's eqs. (12)-(23) with the decisions of ``docs/model.md``; the time
stepping is in :mod:`needle_id.model.kernel`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from functools import lru_cache

import numpy as np

from .. import __version__
from ..errors import ParameterError, ProfileError
from ..params import CarrierParams, LuGreParams, NeedleParams, TemplateParams, TissueParams
from .forces import check_cutting_force, cutting_force_N, lugre_segments
from .grid import graded_time_grid
from .base_forces import base_forces
from .extensions import (base_angle_integrals, deadband_nodes, lag_event_times, pre_curvature_force,
                         stiffening_base_loads, weighted_tables)
from .kernel import run_kernel
from .kernel_sls import sls_pack
from .modes import mode_set
from .profile import InsertionProfile, RotationSchedule
from .result import SimulationResult
from .settings import ModelOptions, SimulationSettings, SolverSettings
from .tables import galerkin_tables, mass_stiffness

__all__ = ["simulate", "simulate_constant_velocity"]

#: segment velocities above minus this [m/s] count as "not retracting" (round-off of sampled profiles)
RETRACTION_ROUNDOFF_M_S = 1e-9


@lru_cache(maxsize=8)
def _gauss(points: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, 1]."""
    xi, wq = np.polynomial.legendre.leggauss(points)
    return 0.5 * (xi + 1.0), 0.5 * wq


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


@lru_cache(maxsize=256)
def _record(obj) -> dict:
    """``asdict`` of a frozen parameter or settings record, cached (it is a large share of a 1 ms run)."""
    return asdict(obj)


def _info_record(obj) -> dict:
    try:
        return dict(_record(obj))
    except TypeError:          # unhashable field values
        return asdict(obj)


@lru_cache(maxsize=64)
def _combined(opts: ModelOptions, sol: SolverSettings) -> SimulationSettings:
    return SimulationSettings.combine(opts, sol)


def _check_grid(time_grid: np.ndarray, T: float) -> np.ndarray:
    g = np.array(time_grid, dtype=float)
    if g.ndim != 1 or g.size < 2 or not np.all(np.isfinite(g)):
        raise ParameterError("time_grid must be a 1-D array of at least two finite times")
    if abs(g[0]) > 1e-12 * T or abs(g[-1] - T) > 1e-9 * T or np.any(np.diff(g) <= 0):
        raise ParameterError(f"time_grid must increase strictly from 0 to the profile duration {T:g} s "
                             f"(got {g[0]:g} .. {g[-1]:g} s)")
    g[0], g[-1] = 0.0, T
    return g


def _resolve(settings: SimulationSettings | None, options: ModelOptions | None,
             solver: SolverSettings | None) -> tuple[ModelOptions, SolverSettings]:
    if settings is not None:
        if options is not None or solver is not None:
            raise ParameterError("give either settings= or options=/solver=, not both")
        return settings.split()
    return options or ModelOptions(), solver or SolverSettings()


@lru_cache(maxsize=64)
def _profile_data(profile: InsertionProfile) -> tuple:
    """Knots, segment velocities, running maximum, cut segments of a profile (cached by identity)."""
    v_ref = profile.max_speed_m_s
    if v_ref <= 0:
        raise ProfileError("the insertion profile never moves")
    kt, kx = profile.time_s, profile.position_m
    kv = profile.segment_velocity_m_s
    cmax = np.maximum.accumulate(kx)[:-1]
    ctol = 1e-12 + 1e-9 * profile.max_depth_m
    cuts = (kv > 0) & (kx[1:] > cmax + ctol)
    return kt, kx, kv, cmax, ctol, v_ref, cuts


@lru_cache(maxsize=256)
def _rotation_times(rotations: RotationSchedule, profile: InsertionProfile) -> np.ndarray:
    return np.ascontiguousarray(rotations.event_times_s(profile), dtype=float)


@lru_cache(maxsize=256)
def _friction_data(profile: InsertionProfile, fric: LuGreParams) -> tuple[np.ndarray, np.ndarray]:
    kt, kv = profile.time_s, _profile_data(profile)[2]
    if fric.is_zero:
        return np.ones((4, kv.size)), np.zeros(4)
    lpar = np.array([fric.bristle_stiffness_N_m2, fric.bristle_damping_Ns_m2, fric.viscous_Ns_m2, 1.0])
    return np.array(lugre_segments(kt, kv, fric)), lpar


@lru_cache(maxsize=32)
def _needle_data(n: int, l: float, rhoA: float, EI: float, table_step_m: float) -> tuple:
    """Kernel matrices, tables and mode constants of one needle discretisation (cached)."""
    modes = mode_set(n, l)
    tabs = galerkin_tables(n, l, table_step_m)
    M, K = mass_stiffness(rhoA, EI, modes)
    b = modes.wavenumber_1_m
    mats = (M, K, np.ascontiguousarray(tabs.Q0), modes.dW(l), modes.tip_kernel_coefficients(), b,
            np.exp(-b * l))
    ktabs = (tabs.A, tabs.dA, tabs.Q1, tabs.dQ1, tabs.E, tabs.dE, tabs.step_m)
    btabs = (tabs.a0, tabs.da0, tabs.a1, tabs.da1, tabs.step_m)
    shape = (modes.beta, b, modes.gamma, modes.kappa, modes.gm1_exp_beta)
    return mats, ktabs, btabs, shape


@lru_cache(maxsize=256)
def _events(profile: InsertionProfile, rotations: RotationSchedule, entry_depth_m: float) -> np.ndarray:
    """Times a step must end on: rotations, velocity changes, entry ramp end, return to uncut tissue."""
    kt, kx, kv, cmax, ctol, _, _ = _profile_data(profile)
    ev = [_rotation_times(rotations, profile), profile.breakpoints_s()]
    if 0.0 < entry_depth_m < profile.max_depth_m:
        ev.append(np.array([profile.time_at_depth(entry_depth_m)]))
    back = (kv > 0) & (kx[:-1] < cmax - ctol) & (kx[1:] > cmax + ctol)
    if back.any():
        ev.append(kt[:-1][back] + (cmax[back] - kx[:-1][back]) / kv[back])
    T = profile.duration_s
    e = np.unique(np.concatenate(ev))
    e = e[(e > 1e-12 * T) & (e < T * (1 - 1e-12))]
    return np.concatenate([e, [T]])


_DUMMY_TABS: dict[int, tuple] = {}


def _dummy_tables(n: int) -> tuple:
    """Placeholder weighted tables (never read) with the kernel's array ranks."""
    if n not in _DUMMY_TABS:
        z3, z2 = np.zeros((3, n, n)), np.zeros((3, n))
        _DUMMY_TABS[n] = (z3, z3, z2, z2, z2, z2, 1.0)
    return _DUMMY_TABS[n]


_NO_NODES = (np.zeros(1), np.zeros(1))
#: sub-intervals (2 Gauss points each) over the inserted length for the strain-stiffening term
_STIFF_SUB = 48


_NO_SLS = np.zeros(5)


def _sls_data(opts: ModelOptions, n: int, l: float, table_step_m: float) -> np.ndarray:
    """Kernel data of the SLS path springs, one flat array (:func:`~needle_id.model.kernel_sls.sls_pack`)."""
    if opts.sls_ratio == 0.0:
        return _NO_SLS
    return sls_pack(n, l, table_step_m, float(opts.sls_tau_s), float(opts.sls_ratio))


def _layer_kink(opts: ModelOptions, profile: InsertionProfile) -> np.ndarray:
    """Time the tip reaches a layer interface (empty without one): a node of the step grid.

    The path-spring stiffness jumps there; inside a fixed step the jump made the response
    depend on where in the step it fell (a misfit rugged in the layer depth at the step's
    scale, which a gradient refit cannot follow), so fixed stepping puts a node there, as
    adaptive stepping always did.
    """
    if opts.layer_ratio != 1.0 and 0.0 < opts.layer_depth_m < profile.max_depth_m:
        return np.array([profile.time_at_depth(opts.layer_depth_m)])
    return np.zeros(0)


def _extension_data(opts: ModelOptions, n: int, l: float, EI: float, table_step_m: float,
                    shape: tuple, has_template: bool) -> tuple[tuple, np.ndarray, tuple]:
    """Kernel data of the model extensions: ``ext`` for the step, rest state, ``bext`` for base forces."""
    clear_on = has_template and opts.template_clearance_m > 0.0
    tis_on = opts.stiffness_gradient_1_m != 0.0 or opts.layer_ratio != 1.0
    theta = float(opts.base_angle_rad)
    if tis_on or theta != 0.0:
        wt = weighted_tables(n, l, table_step_m, float(opts.stiffness_gradient_1_m))
    else:
        wt = _dummy_tables(n)
    tq = deadband_nodes() if clear_on else _NO_NODES
    if opts.pre_curvature_1_m != 0.0:
        fpre, phi0 = pre_curvature_force(n, l, EI, float(opts.pre_curvature_1_m))
    else:
        fpre, phi0 = np.zeros(n), np.zeros(n)
    g, dl, r = float(opts.stiffness_gradient_1_m), float(opts.layer_depth_m), float(opts.layer_ratio)
    sq = deadband_nodes(_STIFF_SUB) if opts.stiffening_1_m2 != 0.0 else _NO_NODES
    ext = (clear_on, float(opts.template_clearance_m), shape, tis_on, g, dl, r, wt, theta, fpre,
           tq[0], tq[1], float(opts.stiffening_1_m2), sq[0], sq[1], _sls_data(opts, n, l, table_step_m))
    bext = (clear_on, tis_on, g, dl, r, wt)
    return ext, phi0, bext


def simulate(needle: NeedleParams, tissue: TissueParams, profile: InsertionProfile,
             rotations: RotationSchedule | None = None, template: TemplateParams | None = None,
             carrier: CarrierParams | None = None,
             settings: SimulationSettings | None = None, *,
             options: ModelOptions | None = None,
             solver: SolverSettings | None = None,
             time_grid: np.ndarray | None = None) -> SimulationResult:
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
        Options and solver settings in the flat compatibility form (fixed
        stepping unless ``stepping="adaptive"``); not together with
        ``options`` / ``solver``.
    options : ModelOptions, optional
        Physics choices (entry build-up, tip force, damping frame).
    solver : SolverSettings, optional
        Numerics (modes, adaptive or fixed stepping, tolerance, ...); the
        default is adaptive stepping converged well below 0.01 mm.
    time_grid : ndarray, optional
        Step exactly through these times (from 0 to the profile's duration),
        e.g. ``result.time_s`` of an adaptive run: replays that run's steps, so
        results for nearby parameters are smooth functions of the parameters
        (what finite-difference Jacobians need).  Overrides the stepping mode.

    Returns
    -------
    SimulationResult
    """
    t_start = time.perf_counter()
    opts, sol = _resolve(settings, options, solver)
    rotations = rotations or RotationSchedule()
    carrier = carrier or CarrierParams()
    _check_geometry(needle, profile, template)
    if opts.sls_ratio != 0.0 and np.any(profile.segment_velocity_m_s < -RETRACTION_ROUNDOFF_M_S):
        raise ProfileError("the SLS path springs (sls_ratio > 0) need a profile that never retracts the "
                           "tip (the Maxwell state of withdrawn tissue is not tracked)")
    n, l = sol.n_modes, needle.length_m
    modes = mode_set(n, l)
    rhoA, EI = needle.mass_per_length_kg_m, needle.bending_stiffness_Nm2

    # ---- prescribed motion, per knot interval (cached per profile object) -------
    pdat = _profile_data(profile)
    kt, kx, kv, cmax, ctol, v_ref, cuts = pdat
    rot_t = _rotation_times(rotations, profile)
    fc_seg = np.zeros_like(kv)
    if cuts.any():
        fc_seg[cuts] = cutting_force_N(kv[cuts], tissue, needle)
        check_cutting_force(np.array([fc_seg[cuts].min(), fc_seg[cuts].max()]), tissue,
                            allow=opts.allow_implausible_force)
    lug, lpar = _friction_data(profile, tissue.friction)
    a = needle.bevel_angle_rad
    ramped = opts.entry == "ramped"
    lag_on = rot_t.size > 0 and (opts.rotation_delay_m > 0.0 or opts.rotation_span_m > 0.0)
    if lag_on:
        rot_d, lag_ev = lag_event_times(kt, kx, rot_t, opts.rotation_delay_m, opts.rotation_span_m)
    else:
        rot_d, lag_ev = rot_t, rot_t[:0]
    mot = (kt, kx, kv, cmax, fc_seg, lug, lpar, rot_t,
           float(rotations.initial_sign), math.sin(a), math.cos(a), ramped,
           float(needle.bevel_length_m), ctol, lag_on, rot_d, float(opts.rotation_delay_m),
           float(opts.rotation_span_m))

    # ---- grid or events --------------------------------------------------------
    T = profile.duration_s
    adaptive = sol.stepping == "adaptive"
    h_nom = sol.step_m / v_ref
    if time_grid is not None:
        grid = _check_grid(time_grid, T)
        adaptive = False
        events = grid[-1:]
    elif adaptive:
        grid = np.array([0.0, T])
        events = _events(profile, rotations, needle.bevel_length_m if ramped else 0.0)
        extra = np.concatenate([lag_ev, _layer_kink(opts, profile)])
        if extra.size:
            events = np.unique(np.concatenate([events, extra[extra < T * (1 - 1e-12)]]))
    else:
        events = np.concatenate([rot_t, profile.breakpoints_s(), lag_ev, _layer_kink(opts, profile)])
        grid = graded_time_grid(T, events, h_nom, sol.grading_first_fraction, sol.grading_growth)
        events = grid[-1:]
    xi, wq = _gauss(sol.quadrature_points)
    mats, ktabs, btabs, shape = _needle_data(n, l, rhoA, EI, sol.table_step_m)
    dWl = mats[3]
    if template is not None:
        tmpl = (True, template.distributed_stiffness_N_m2, template.distance_m, template.length_m)
    else:
        tmpl = (False, 0.0, 0.0, 0.0)
    par = (l, tissue.stiffness_Ks_N_m2, tissue.damping_Cs_Ns_m2, opts.damping_frame == "material",
           1.0 if opts.tip_force == "resolved" else 0.0, sol.max_slope_iterations, sol.slope_tolerance)
    h_max = sol.effective_max_step_m / v_ref
    max_steps = int(200 * profile.max_depth_m / sol.step_m + 100 * (events.size + 1)) + 10_000
    ext, phi0, bext = _extension_data(opts, n, l, EI, sol.table_step_m, shape, template is not None)
    out = run_kernel(mats, ktabs, mot, tmpl, xi, wq, par, grid, events, adaptive,
                     sol.effective_tolerance_m, h_max, min(h_max, 1e-4 * h_nom), max_steps, ext, phi0)
    t, st, pres, pdepth, pval, iters, itsum, solves, rejected, failed = out
    if failed:
        raise ParameterError(f"adaptive stepping did not finish within {max_steps} steps "
                             f"(tolerance {sol.effective_tolerance_m:g} m); loosen the tolerance")
    phi, dphi, ddphi = (np.ascontiguousarray(st[:, k * n:(k + 1) * n]) for k in range(3))
    sls_v = st[:, 11 * n + 3:11 * n + 5] if opts.sls_ratio != 0.0 else None
    P0, P1 = st[:, 7 * n].copy(), st[:, 7 * n + 1].copy()
    X, Fxi_n, Feta_n, qf_n = (pres[:, k].copy() for k in (0, 2, 3, 4))
    h = np.diff(t)

    # ---- base forces (12a-c) at the nodes -----------------------------------------
    if opts.base_angle_rad != 0.0:
        # the reference of the path springs is p(d) + theta (l - x): add its moments
        i0, i1 = base_angle_integrals(X, l, ext[4], ext[5], ext[6])
        th = float(opts.base_angle_rad)
        P1 = P1 + th * (l * i0 - i1)
        P0 = P0 + th * i0
    V_n = pres[:, 1].copy()
    acc_n = profile.acceleration(t)
    if template is not None:
        tmpl_b = (True, template.distributed_stiffness_N_m2, template.distance_m, template.length_m)
    else:
        tmpl_b = (False, 0.0, 0.0, 0.0)
    if bext[0]:
        # the dead-band template's load as the kernel applied it (kernel_template.deadband_load)
        bext = (*bext, pres[:, 5].copy(), pres[:, 6].copy())
    else:
        bext = (*bext, np.zeros(1), np.zeros(1))
    w_tip, psi, friction, Fx, Fy, Mz = base_forces(
        X, V_n, acc_n, phi, dphi, ddphi, P0, P1, Fxi_n, Feta_n, qf_n, dWl, shape, btabs, tmpl_b,
        (l, tissue.stiffness_Ks_N_m2, tissue.damping_Cs_Ns_m2, opts.damping_frame == "material",
         rhoA, carrier.mass_kg, carrier.gravity_m_s2), bext)
    if opts.stiffening_1_m2 != 0.0:
        fs, ms = stiffening_base_loads(X, phi, modes, pdepth, pval, tissue.stiffness_Ks_N_m2,
                                       float(opts.stiffening_1_m2), float(opts.base_angle_rad), ext[4],
                                       ext[5], ext[6], deadband_nodes(_STIFF_SUB))
        Fy, Mz = Fy + fs, Mz - ms
    if sls_v is not None:
        # Maxwell arms: + r K_s v per length on the needle (V0 = int v, V1 = int v (X - d))
        rk = float(opts.sls_ratio) * tissue.stiffness_Ks_N_m2
        Fy = Fy - rk * sls_v[:, 0]
        Mz = Mz + rk * (l * sls_v[:, 0] - sls_v[:, 1])

    info = dict(
        label=profile.label,
        needle=_info_record(needle), tissue=_info_record(tissue),
        template=_info_record(template) if template is not None else None,
        carrier=_info_record(carrier), settings=_info_record(_combined(opts, sol)),
        options=_info_record(opts), solver=_info_record(sol),
        rotations=dict(depths_m=list(rotations.depths_m), times_s=list(rotations.times_s),
                       initial_sign=rotations.initial_sign, event_times_s=rot_t.tolist()),
        step_mm=1e3 * sol.step_m, n_steps=int(h.size),
        stepping="grid" if time_grid is not None else sol.stepping,
        tolerance_m=sol.effective_tolerance_m if adaptive else None,
        step_solves=int(solves), rejected_steps=int(rejected),
        max_slope_iterations_used=int(iters), slope_iterations=int(itsum),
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
