"""Each insertion's own cutting force, from its base axial force and its tracked curve.

The carrier's axial force during an insertion is (``needle_id.model.base_forces``)

    Fx = m_c a + F_c (sin(alpha) + cos(alpha) psi) + q x,

with ``F_c`` the cutting-force magnitude at the tip, ``alpha`` the bevel angle, ``psi``
the tip slope, ``q`` the friction per inserted length and ``x`` the depth. At constant
velocity (the cruise window, beyond the bevel, acceleration zero) ``F_c`` and ``q`` are
constants of the trial, so a linear least squares of the tared ``Fx`` on the two
columns ``sin(alpha) + cos(alpha) psi(x)`` and ``x`` gives that trial's own ``F_c``
and friction. ``psi`` is taken from the trial's tracked deflection against depth
(smoothed derivative; the tip moves along its own tangent in the cut path), so
nothing of the fitted model enters. The constant part ``sin(alpha)`` separates
``F_c`` from friction even though ``psi`` grows about linearly with depth.

Why: every trial of a phantom has its own cutting toughness (and so its own
cutting force), and the condition means of 3 repeats scatter by the trial
scatter / sqrt(3); the final fit, given one cutting law for all conditions, reads
those differences as velocity dependence, i.e. C_s, which trades off with K_s
(docs/identification.md, "Third pass"). With each condition's measured force the
final fit simulates the force that condition really had.

The final fit uses insertions without rotations and without the template; the
held-out check also rotated ones (a rotation flips the transverse force, whose sign the
slope correction carries) and template ones.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ParameterError
from ._fitresult import _check_series, _constant_velocity_motion, _longest_run, _pre_motion_offset, _savgol
from .problem import DeflectionProblem, InsertionCondition, TissueModel

__all__ = ["InsertionForceRecord", "SLOPE_WINDOW_M", "attach_insertion_forces", "insertion_cutting_force",
           "model_slopes", "tip_slope_from_curve"]

#: Width of the Savitzky-Golay derivative of the tracked (and the simulated) curve. 16 mm: the
#: tracking noise in the slope regressor biases F_c low (errors in variables: -0.2 % at 8 mm,
#: -0.03 % at 16 mm on family-06 with 0.03 mm noise); the smoothing's own bias cancels because
#: the simulated curve is processed on the same depths with the same window (slope_correction).
SLOPE_WINDOW_M = 16e-3


def tip_slope_from_curve(depth_m: ArrayLike, deflection_m: ArrayLike, window_m: float = SLOPE_WINDOW_M
                         ) -> tuple[NDArray, NDArray]:
    """Smoothed slope d(deflection)/d(depth) of a tracked curve on a uniform 0.5 mm grid.

    Returns ``(grid_m, slope)``: a Savitzky-Golay derivative (cubic, ``window_m`` wide). A
    global polynomial was tried instead and is worse (-7 % in F_c at 50 mm/s on a rig
    phantom: it cannot follow the entry part of the curve).
    """
    d = np.asarray(depth_m, float)
    w = np.asarray(deflection_m, float)
    ok = np.isfinite(d) & np.isfinite(w)
    d, w = d[ok], w[ok]
    order = np.argsort(d)
    d, w = d[order], w[order]
    if d.size < 8:
        raise ParameterError("tip_slope_from_curve: fewer than 8 tracked points")
    h = 5e-4
    grid = np.arange(d[0], d[-1] + 1e-12, h)
    wg = np.interp(grid, d, w)
    return grid, _savgol(wg, h, window_m, 1)


def insertion_cutting_force(time_s: ArrayLike, position_m: ArrayLike, axial_force_N: ArrayLike,
                            velocity_m_s: float, slope_depth_m: ArrayLike, tip_slope: ArrayLike, *,
                            bevel_angle_rad: float, bevel_length_m: float, end_margin_m: float = 2e-3,
                            velocity_tolerance: float = 0.05, min_window_s: float = 0.2,
                            label: str = "") -> dict[str, Any]:
    """Cutting-force magnitude ``F_c`` and friction per length of one insertion (module docstring).

    Parameters
    ----------
    time_s, position_m, axial_force_N : array_like
        The insertion's robot position (depth below the surface, 0 at contact) and base
        ``Fx`` on one uniform time base.
    velocity_m_s : float
        Set insertion velocity.
    slope_depth_m, tip_slope : array_like
        Tip slope against depth (increasing depths), e.g. :func:`tip_slope_from_curve`
        of the tracked curve, times a model correction (:func:`slope_correction`).
    bevel_angle_rad, bevel_length_m : float
        Needle bevel (the window starts 0.5 mm beyond the bevel length).

    Returns
    -------
    dict
        ``cutting_force_N`` (magnitude), ``cutting_force_se_N`` (white-noise standard
        error), ``friction_N_m``, ``offset_N`` (median force before motion),
        ``window_m`` (depth range used), ``n_samples``.

    Raises
    ------
    ParameterError
        Bad series or no steady window.
    """
    name = f"insertion {label or '?'}"
    t, x, F = _check_series(name, 20, time_s=time_s, position_m=position_m, axial_force_N=axial_force_N)
    dt, v, moving, plateau = _constant_velocity_motion(name, t, x, velocity_m_s)
    grid, slope = np.asarray(slope_depth_m, float), np.asarray(tip_slope, float)
    x_hi = min(float(x.max()) - end_margin_m, float(grid[-1]))
    ok = (np.abs(v - plateau) <= velocity_tolerance * plateau) & (x >= bevel_length_m + 0.5e-3) \
        & (x >= grid[0]) & (x <= x_hi)
    run = _longest_run(ok)
    if run is None:
        raise ParameterError(f"{name}: no steady window beyond the bevel")
    i0, i1 = run
    if (i1 - i0) * dt < min_window_s:
        raise ParameterError(f"{name}: the steady window lasts {(i1 - i0) * dt:.3g} s (< {min_window_s:g} s)")
    offset, _ = _pre_motion_offset(F, v, x, plateau, moving)
    w = slice(i0, i1)
    psi = np.interp(x[w], grid, slope)
    A = np.column_stack([math.sin(bevel_angle_rad) + math.cos(bevel_angle_rad) * psi, x[w]])
    fw = F[w] - offset
    coef, *_ = np.linalg.lstsq(A, fw, rcond=None)
    r = fw - A @ coef
    dof = max(fw.size - 2, 1)
    cov = np.linalg.inv(A.T @ A) * float(r @ r) / dof
    return {"cutting_force_N": float(coef[0]), "cutting_force_se_N": float(math.sqrt(cov[0, 0])),
            "friction_N_m": float(coef[-1]), "offset_N": offset,
            "window_m": (float(x[i0]), float(x[i1 - 1])), "n_samples": int(i1 - i0)}


@dataclass(frozen=True, eq=False)
class InsertionForceRecord:
    """One insertion's robot position and base axial force on one time base (SI units)."""

    time_s: NDArray
    position_m: NDArray
    axial_force_N: NDArray
    label: str = ""


def model_slopes(model: TissueModel, values: Sequence[float], condition: InsertionCondition,
                 depth_m: ArrayLike | None = None, window_m: float = SLOPE_WINDOW_M
                 ) -> tuple[NDArray, NDArray, NDArray]:
    """A simulated insertion's curve slope (processed as the data) and its signed tip slope.

    Returns ``(depth_m, curve_slope, signed_psi)``: ``curve_slope`` is
    :func:`tip_slope_from_curve` of the simulated tip curve sampled at ``depth_m`` (the
    tracked curve's depths; the simulation's own nodes if None), ``signed_psi`` the tip
    slope times the sign of the transverse cutting component (flipped by each rotation,
    taken from the simulation's cutting components as ``Feta tan(alpha) / Fxi``), i.e.
    the coefficient of ``F_c cos(alpha)`` in ``Fx``.
    """
    res = model.run(values, dataclasses.replace(condition, cutting_force_N=None))
    first = np.flatnonzero(np.diff(np.r_[-np.inf, np.maximum.accumulate(res.depth_m)]) > 0)   # first reach
    x = res.depth_m[first]
    ok = x > 1e-3
    if depth_m is None:
        grid, s_curve = tip_slope_from_curve(x[ok], res.tip_deflection_m[first][ok], window_m)
    else:
        d = np.asarray(depth_m, float)
        d = d[(d >= x[ok][0]) & (d <= x[-1])]
        grid, s_curve = tip_slope_from_curve(d, res.tip_deflection_at_depth(d), window_m)
    fxi, feta = res.cutting_axial_N[first], res.cutting_transverse_N[first]
    tan_a = math.tan(model.needle.bevel_angle_rad)
    with np.errstate(divide="ignore", invalid="ignore"):
        sign = np.where(np.abs(fxi) > 0, np.clip(feta * tan_a / fxi, -1.0, 1.0), 1.0)
    return grid, s_curve, np.interp(grid, x, sign * res.tip_slope_rad[first])


def attach_insertion_forces(problem: DeflectionProblem, records: Mapping[str, Sequence[InsertionForceRecord]],
                            values: Sequence[float], *, min_trials: int = 1, rotations_and_template: bool = False
                            ) -> tuple[DeflectionProblem, list[dict[str, Any]]]:
    """The problem with each condition's measured cutting force (and each repeat's).

    ``records[name]`` are the robot/F-T records of condition ``name``'s repeats, in the
    order of its measurement's ``repeats_m``. Conditions with rotations or the template,
    without records, or whose records do not match the repeats keep the tissue's cutting
    law (a row with ``used = False`` and the reason says so). ``values`` (the free
    parameters, e.g. the fit's optimum) set the slope correction. ``rotations_and_template``:
    also extract rotated and template insertions (the sign of the transverse cutting
    component after a rotation comes from the simulation, :func:`model_slopes`, and the
    tip-slope correction is additive there; the template acts on the shaft, not on
    ``Fx``); used for the held-out check, whose conditions include both.

    Returns the new problem and one row per trial (condition, label, force, se, friction).
    """
    model = problem.model
    needle = model.needle
    out, rows = [], []
    for m in problem.measurements:
        c = m.condition
        recs = list(records.get(c.name, ()))
        why = ("rotations or template" if (c.rotation_depths_m or c.template) and not rotations_and_template else
               "no force records" if not recs else
               f"{len(recs)} force records for {m.n_repeats} repeats" if len(recs) != m.n_repeats else "")
        forces = []
        if not why:
            try:
                # the tip's tangent is not the direction the tip moves in (the shaft bends behind
                # it: psi is 3-7 % below the curve's slope); the simulated ratio, sampled and
                # differentiated like the data, corrects it (docs/identification.md, "Fourth pass")
                grid, s_model, psi_model = model_slopes(model, values, c, m.depth_m)
                with np.errstate(divide="ignore", invalid="ignore"):
                    ratio = np.where(np.abs(s_model) > 1e-4, psi_model / s_model, 1.0)
                for rec, w in zip(recs, m.repeats_m):
                    gd, sl = tip_slope_from_curve(m.depth_m, w)
                    # multiplicative correction; additive after a rotation (the slope crosses zero there)
                    psi = (sl + np.interp(gd, grid, psi_model - s_model) if c.rotation_depths_m
                           else sl * np.interp(gd, grid, ratio))
                    r = insertion_cutting_force(rec.time_s, rec.position_m, rec.axial_force_N, c.velocity_m_s,
                                                gd, psi,
                                                bevel_angle_rad=needle.bevel_angle_rad,
                                                bevel_length_m=needle.bevel_length_m, label=rec.label)
                    forces.append(r["cutting_force_N"])
                    rows.append(dict(condition=c.name, label=rec.label, used=True, **{
                        k: r[k] for k in ("cutting_force_N", "cutting_force_se_N", "friction_N_m")}))
                if min(forces) <= 0 or len(forces) < min_trials:
                    raise ParameterError(f"non-positive or too few forces {forces}")
            except (ParameterError, ValueError) as exc:
                why = f"force extraction failed: {exc}"
                rows = [r for r in rows if r["condition"] != c.name]
        if why:
            rows.append(dict(condition=c.name, label="", used=False, reason=why))
            out.append(m)
            continue
        f = np.asarray(forces, float)
        out.append(dataclasses.replace(m, condition=dataclasses.replace(c, cutting_force_N=float(f.mean())),
                                       trial_force_N=f))
    return DeflectionProblem(model, tuple(out)), rows
