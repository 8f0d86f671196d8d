"""Experiment-design advice for the final fit: how well the insertions determine K_s and C_s,
and which extra insertions would determine them to a target.

The final fit's trial-clustered sandwich (:mod:`~needle_id.identify.uncertainty`) is

    V = A^-1 [ sum_c J_c^T S_c J_c / n_c ] A^-1 + (measured forces' error) + (cutting),

``A = sum_c J_c^T J_c``, ``J_c`` the curve Jacobian of calibration condition ``c`` in
log parameters, ``S_c`` the covariance of its repeats (less what each repeat's own
measured cutting force explains), ``n_c`` its repeats. The repeats enter only through
``G_c = J_c^T S_c J_c = H_c Sigma_c H_c`` (``H_c = J_c^T J_c``), i.e. through the
scatter ``Sigma_c`` of the *per-trial* log parameters that condition's repeats show.

Prediction for another protocol (:func:`predict_protocol`): the per-trial scatter is
pooled over the conditions (:func:`trial_scatter`: least squares of ``G_c = H_c Sigma H_c``
over the conditions, weighted by their degrees of freedom; a random-effects model: every
trial has its own K_s, C_s, the same spread at every velocity), every condition
``c`` of the candidate contributes ``H_c Sigma H_c / n_c`` (a new velocity with its
Jacobian simulated at the fitted values), the measured forces' systematic error
(:data:`~needle_id.identify.sandwich_terms.FORCE_SYSTEMATIC_REL_SD` per condition, not
reduced by repeats) and the lack-of-fit factor are kept, the propagated cutting
covariance is kept as it is (it nearly vanishes with measured forces), and the t
quantile uses the Welch-Satterthwaite degrees of freedom of the candidate. The
reported figure is the relative 95 % half-width ``(hi - lo) / 2 / value =
sinh(t sd_log)``, as the recovery benchmark counts it.

:func:`tissue_design` evaluates: more repeats of the current calibration conditions,
the same insertions 1.5 x deeper (within the needle's free length), and each
candidate extra velocity (alone, the two best together, all together) with the
smallest number of repeats per condition that reaches the target.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from ..errors import ParameterError
from .problem import FITTABLE_PARAMETERS, DeflectionProblem
from .sandwich_terms import FORCE_SYSTEMATIC_REL_SD, condition_force_sensitivity
from .uncertainty import finite_jacobian, satterthwaite_dof

__all__ = ["TARGET_REL_HALF_WIDTH", "trial_scatter", "predict_protocol", "rel_half_width", "tissue_design",
           "tissue_design_lines", "MAX_REPEATS"]

#: Default target: relative 95 % half-width of K_s and C_s.
TARGET_REL_HALF_WIDTH = 0.05
#: Largest number of repeats per condition the advice searches.
MAX_REPEATS = 60
#: Candidate extra calibration velocities [mm/s] (those below the limit set by the cutting
#: protocol and V_l and not yet tested are evaluated).
CANDIDATE_VELOCITIES_MM_S = (2.0, 5.0, 30.0, 40.0, 60.0, 80.0, 100.0)
#: (Only those between the slowest recorded insertion and the fastest cutting velocity tested.)
#: Deeper calibration insertions evaluated: this factor times the deepest one (at most 0.9 x the
#: needle's free length).
DEPTH_FACTOR = 1.5


def rel_half_width(sd_log: NDArray, df: NDArray, level: float = 0.95) -> NDArray:
    """Relative half-width ``sinh(t sd)`` of the interval ``exp(log v -+ t sd)``."""
    sd = np.asarray(sd_log, float)
    q = stats.t.ppf(0.5 + level / 2, np.asarray(df, float))
    return np.sinh(q * sd)


def trial_scatter(jacobians: Sequence[NDArray], deviations: Sequence[NDArray]) -> NDArray:
    """Pooled covariance of the per-trial log parameters the repeats show (module docstring).

    Solves ``G_c = H_c Sigma H_c`` (``G_c = J_c^T D_c^T D_c J_c / (n_c - 1)``) for the
    symmetric ``Sigma`` by least squares over the conditions, each weighted by
    ``sqrt(n_c - 1) / ||H_c||``; negative eigenvalues are clipped to zero.

    Parameters
    ----------
    jacobians : sequence of ndarray, each (L_c, p)
    deviations : sequence of ndarray, each (n_c, L_c)
        Repeats minus their mean (conditions with one repeat are skipped).
    """
    p = np.asarray(jacobians[0]).shape[1]
    pairs = [(a, b) for a in range(p) for b in range(a, p)]
    iu = np.triu_indices(p)
    rows, rhs = [], []
    for Jc, D in zip(jacobians, deviations):
        Jc, D = np.asarray(Jc, float), np.asarray(D, float)
        n = D.shape[0]
        if n < 2:
            continue
        H = Jc.T @ Jc
        g = D @ Jc
        G = g.T @ g / (n - 1)
        w = math.sqrt(n - 1) / max(float(np.linalg.norm(H)), 1e-300)
        cols = []
        for a, b in pairs:
            E = np.zeros((p, p))
            E[a, b] = E[b, a] = 1.0
            cols.append((H @ E @ H)[iu])
        rows.append(w * np.column_stack(cols))
        rhs.append(w * G[iu])
    if not rows:
        raise ParameterError("trial_scatter: no condition has two or more repeats")
    x, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    S = np.zeros((p, p))
    for (a, b), v in zip(pairs, x):
        S[a, b] = S[b, a] = v
    lam, vec = np.linalg.eigh(S)
    return (vec * np.clip(lam, 0.0, None)) @ vec.T


def predict_protocol(jacobians: Sequence[NDArray], n_repeats: Sequence[int], scatter: NDArray, *,
                     force_sensitivity: Sequence[NDArray | None] | None = None,
                     force_rel_sd: float = FORCE_SYSTEMATIC_REL_SD, lack_of_fit: float = 1.0,
                     extra_covariance: NDArray | None = None, level: float = 0.95) -> dict[str, Any]:
    """Predicted covariance, degrees of freedom and relative half-widths of a protocol.

    Parameters
    ----------
    jacobians : sequence of ndarray, each (L_c, p)
        Curve Jacobian (log parameters) of every calibration condition of the protocol.
    n_repeats : sequence of int
        Repeats of each condition.
    scatter : ndarray (p, p)
        Per-trial log-parameter covariance (:func:`trial_scatter`).
    force_sensitivity : sequence of (ndarray or None), optional
        d curve / d log measured force per condition (None: no measured force).
    force_rel_sd, lack_of_fit, extra_covariance :
        As in :func:`~needle_id.identify.final_fit.fit_tissue`.

    Returns
    -------
    dict
        ``covariance``, ``sd_log``, ``df_eff``, ``rel_half_width`` (arrays over parameters).
    """
    Js = [np.asarray(J, float) for J in jacobians]
    if len(Js) != len(n_repeats):
        raise ParameterError("predict_protocol: one repeat count per condition is needed")
    p = Js[0].shape[1]
    Hs = [J.T @ J for J in Js]
    A_inv = np.linalg.pinv(sum(Hs))
    S = np.asarray(scatter, float)
    B = np.zeros((p, p))
    parts, df = [], 0
    for H, n in zip(Hs, n_repeats):
        n = int(n)
        if n < 1:
            raise ParameterError(f"predict_protocol: repeats must be >= 1, got {n}")
        Bc = H @ S @ H / n
        B += Bc
        if n >= 2:
            parts.append((np.diag(A_inv @ Bc @ A_inv), n - 1))
            df += n - 1
    V = A_inv @ B @ A_inv * max(float(lack_of_fit), 1.0)
    if force_sensitivity is not None:
        for J, s in zip(Js, force_sensitivity):
            if s is not None:
                g = A_inv @ (J.T @ (force_rel_sd * np.asarray(s, float)))
                V = V + np.outer(g, g)
    if extra_covariance is not None:
        V = V + np.asarray(extra_covariance, float)
    df_eff = satterthwaite_dof(parts, df) if parts and df > 0 else np.ones(p)
    sd = np.sqrt(np.clip(np.diag(V), 0.0, None))
    return dict(covariance=V, sd_log=sd, df_eff=df_eff, rel_half_width=rel_half_width(sd, df_eff, level))


def _min_repeats(Js, base_n, scatter, sens, lof, extra, target, max_repeats) -> tuple[int | None, dict]:
    """Smallest common number of repeats (>= the current ones) that reaches ``target`` in every parameter."""
    last = None
    for n in range(2, max_repeats + 1):
        reps = [max(n, b) for b in base_n]
        last = predict_protocol(Js, reps, scatter, force_sensitivity=sens, lack_of_fit=lof, extra_covariance=extra)
        if np.all(last["rel_half_width"] <= target):
            return n, last
    return None, last


def _new_condition_terms(problem: DeflectionProblem, vals: list[float], template, depth_m: NDArray,
                         velocity_m_s: float, with_force: bool, h: float = 0.02):
    """Jacobian (log parameters) and force sensitivity of an untested condition at the fitted values."""
    from ..model.forces import cutting_force_N

    model = problem.model
    name = f"design-v{1e3 * velocity_m_s:g}"
    cond = replace(template, name=name, velocity_m_s=velocity_m_s, cutting_force_N=None,
                   depth_m=max(float(template.depth_m), float(depth_m[-1])))
    J = finite_jacobian(lambda x: model.simulate(list(np.exp(x)), cond, depth_m), np.log(vals), h)
    sens = None
    if with_force:
        tissue = replace(model.tissue, **dict(zip(model.free, vals)))
        f = float(cutting_force_N(velocity_m_s, tissue, model.needle))
        sens = condition_force_sensitivity(model, replace(cond, cutting_force_N=f), vals, depth_m, h)
    return J, sens


def tissue_design(fit: Any, problem: DeflectionProblem, *, target: float = TARGET_REL_HALF_WIDTH,
                  candidate_velocities_mm_s: Sequence[float] = CANDIDATE_VELOCITIES_MM_S,
                  max_velocity_m_s: float | None = None, max_repeats: int = MAX_REPEATS,
                  protocols: Sequence[dict[str, Any]] = (), slowest_m_s: Sequence[float] = ()) -> dict[str, Any]:
    """How well the calibration insertions determine the free tissue parameters, and what would reach ``target``.

    Parameters
    ----------
    fit : TissueFit
        The final fit (its ``sandwich_parts``).
    problem : DeflectionProblem
        The problem it fitted (its model simulates the candidate velocities).
    target : float
        Relative 95 % half-width to reach in every free parameter.
    candidate_velocities_mm_s : sequence of float
        Extra calibration velocities to evaluate (only untested ones below ``max_velocity_m_s``).
    max_velocity_m_s : float, optional
        Fastest velocity to propose (e.g. the fastest cutting velocity tested; always
        below 0.8 x the fitted V_l).
    slowest_m_s : sequence of float
        Velocities of every recorded insertion (held-out ones too): no candidate slower
        than the slowest of them (default: the calibration velocities).
    protocols : sequence of dict
        Given protocols to predict as they are (``label``, ``velocities_mm_s``, ``repeats``
        per velocity or one number): the calibration velocities tested and any others
        (simulated at the fitted values); returned under ``predicted``.

    Returns
    -------
    dict
        ``parameters`` (symbols), ``target``, ``current`` (the fit's own and the
        scatter model's half-widths, repeats), ``trial_sd`` (per-trial sd of each
        log parameter the repeats show), ``trial_corr``, ``options`` (label,
        velocities_mm_s, repeats, n_insertions, rel_half_width, reaches_target) and
        ``recommended`` (index into options of the fewest insertions reaching the
        target, or None).
    """
    parts = fit.sandwich_parts
    if not parts:
        raise ParameterError("tissue_design: the fit has no sandwich (a point estimate only)")
    if not 0 < target < 1:
        raise ParameterError(f"tissue_design: target = {target!r} must lie in (0, 1)")
    names = list(fit.names)
    vals = [fit.values[n] for n in names]
    Js = [np.asarray(J, float) for J in parts["jacobians"]]
    devs, sens, reps = parts["deviations"], list(parts["force_sensitivity"]), list(parts["n_repeats"])
    lof, extra = parts["lack_of_fit"], parts["cutting_covariance"]
    scatter = trial_scatter(Js, devs)
    sd_trial = np.sqrt(np.diag(scatter))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = scatter / np.outer(sd_trial, sd_trial)
    fit_hw = []
    for n in names:
        ci = fit.intervals.get(n)
        fit_hw.append(None if not ci else float((ci[1] - ci[0]) / 2 / fit.values[n]))
    model_now = predict_protocol(Js, reps, scatter, force_sensitivity=sens, lack_of_fit=lof, extra_covariance=extra)
    meas = problem.measurements
    tested = [m.condition.velocity_m_s for m in meas]
    vl = float(problem.model.tissue.limiting_crack_speed_m_s)
    vmax = min(max_velocity_m_s if max_velocity_m_s else max(tested), 0.8 * vl)
    # not slower than any insertion recorded: each condition's cutting force is measured from its
    # own base force, and how well that works at a slower velocity is not known (on the rig at
    # 2 mm/s the trials' forces scattered 0.5-2.0 N, at 5 mm/s 0.99-1.05 N: family-06)
    vmin = min([float(v) for v in slowest_m_s] if slowest_m_s else tested)
    with_force = any(s is not None for s in sens)
    # the template of a new condition: the calibration condition with the most points (no rotation)
    tpl = max(meas, key=lambda m: m.depth_m.size)
    new: dict[float, tuple[NDArray, NDArray | None]] = {}
    for v_mm in candidate_velocities_mm_s:
        v = 1e-3 * float(v_mm)
        if v > vmax * (1 + 1e-9) or v < vmin * (1 - 1e-9) or any(abs(v - t) < 1e-6 for t in tested):
            continue
        try:
            new[v] = _new_condition_terms(problem, vals, tpl.condition, tpl.depth_m, v, with_force)
        except (ParameterError, ValueError, FloatingPointError):   # the simulator refuses the velocity
            continue
    n_typ = int(np.median(reps))
    options: list[dict[str, Any]] = []

    def add(label: str, J_list, sens_list, base_n, vel_mm, depth_mm: float | None = None):
        n, pred = _min_repeats(J_list, base_n, scatter, sens_list, lof, extra, target, max_repeats)
        n_used = [max(n, b) for b in base_n] if n else [max(max_repeats, b) for b in base_n]
        floor = predict_protocol(J_list, [10**6] * len(J_list), scatter, force_sensitivity=sens_list,
                                 lack_of_fit=lof, extra_covariance=extra)["rel_half_width"]
        options.append(dict(label=label, velocities_mm_s=vel_mm, repeats=n_used, n_insertions=int(sum(n_used)),
                            rel_half_width=[float(x) for x in pred["rel_half_width"]],
                            df_eff=[float(x) for x in pred["df_eff"]], reaches_target=n is not None,
                            floor_rel_half_width=[float(x) for x in floor], depth_mm=depth_mm))
    cur_v = [1e3 * m.condition.velocity_m_s for m in meas]
    add("more repeats of the calibration conditions", Js, sens, reps, cur_v)
    # deeper calibration insertions (same velocities): DEPTH_FACTOR x, within 0.9 x the needle's free length
    d_now = max(float(m.depth_m[-1]) for m in meas)
    d_new = min(DEPTH_FACTOR * d_now, 0.9 * float(problem.model.needle.length_m))
    deep = None
    if d_new > 1.1 * d_now:
        try:
            deep = []
            for m in meas:
                step = float(np.median(np.diff(m.depth_m)))
                grid = np.arange(float(m.depth_m[0]), d_new + 1e-12, step)
                deep.append(_new_condition_terms(problem, vals, replace(m.condition, depth_m=d_new), grid,
                                                 m.condition.velocity_m_s, with_force))
        except (ParameterError, ValueError, FloatingPointError):     # the simulator refuses the depth
            deep = None
    if deep:
        add(f"the calibration insertions to {1e3 * d_new:.3g} mm (were {1e3 * d_now:.3g} mm; if the phantom "
            "allows)", [J for J, _ in deep], [sv for _, sv in deep], reps, cur_v, depth_mm=1e3 * d_new)
    singles = []
    for v, (J, s) in new.items():
        one = predict_protocol(Js + [J], reps + [n_typ], scatter, force_sensitivity=sens + [s], lack_of_fit=lof,
                               extra_covariance=extra)
        singles.append((float(np.max(one["rel_half_width"] / target)), v))
        add(f"add {1e3 * v:.3g} mm/s", Js + [J], sens + [s], reps + [n_typ], cur_v + [1e3 * v])
    singles.sort()
    if len(singles) >= 2:
        (_, v1), (_, v2) = singles[:2]
        add(f"add {1e3 * v1:.3g} and {1e3 * v2:.3g} mm/s", Js + [new[v1][0], new[v2][0]],
            sens + [new[v1][1], new[v2][1]], reps + [n_typ, n_typ], cur_v + [1e3 * v1, 1e3 * v2])
    if len(new) > 2:
        vs = sorted(new)
        add(f"add {', '.join(f'{1e3 * v:.3g}' for v in vs)} mm/s", Js + [new[v][0] for v in vs],
            sens + [new[v][1] for v in vs], reps + [n_typ] * len(vs), cur_v + [1e3 * v for v in vs])
    predicted = []
    for spec in protocols:
        pv = [float(v) for v in spec["velocities_mm_s"]]
        pr = spec["repeats"]
        pr = [int(pr)] * len(pv) if np.isscalar(pr) else [int(x) for x in pr]
        J_l, s_l, r_l = [], [], []
        for v_mm, n in zip(pv, pr):
            v = 1e-3 * v_mm
            k = next((i for i, t in enumerate(tested) if abs(t - v) < 1e-6), None)
            if k is not None:
                J, s = Js[k], sens[k]
            else:
                J, s = new[v] if v in new else _new_condition_terms(problem, vals, tpl.condition, tpl.depth_m, v,
                                                                   with_force)
            J_l.append(J), s_l.append(s), r_l.append(n)
        q = predict_protocol(J_l, r_l, scatter, force_sensitivity=s_l, lack_of_fit=lof, extra_covariance=extra)
        predicted.append(dict(label=spec.get("label", ""), velocities_mm_s=pv, repeats=r_l,
                              rel_half_width=[float(x) for x in q["rel_half_width"]],
                              df_eff=[float(x) for x in q["df_eff"]]))
    ok = [i for i, o in enumerate(options) if o["reaches_target"]]
    rec = min(ok, key=lambda i: (options[i]["n_insertions"], len(options[i]["velocities_mm_s"]))) if ok else None
    return dict(parameters=[FITTABLE_PARAMETERS[n][0] for n in names], target=float(target),
                current=dict(velocities_mm_s=cur_v, repeats=reps, fit_rel_half_width=fit_hw,
                             model_rel_half_width=[float(x) for x in model_now["rel_half_width"]],
                             df_eff=[float(x) for x in model_now["df_eff"]]),
                trial_sd=[float(x) for x in sd_trial], trial_corr=float(corr[0, 1]) if len(names) > 1 else None,
                options=options, recommended=rec, max_velocity_mm_s=1e3 * vmax, min_velocity_mm_s=1e3 * vmin,
                predicted=predicted)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.3g} %"


def tissue_design_lines(d: dict[str, Any]) -> list[str]:
    """Human-readable advice from :func:`tissue_design`."""
    syms, cur, tgt = d["parameters"], d["current"], d["target"]
    desc = ", ".join(f"{v:.3g} mm/s x {n}" for v, n in zip(cur["velocities_mm_s"], cur["repeats"]))
    hw = ", ".join(f"{s} +-{_pct(h)}" for s, h in zip(syms, cur["fit_rel_half_width"]))
    met = all(h is not None and h <= tgt for h in cur["fit_rel_half_width"])
    lines = [f"Calibration insertions ({desc}): 95 % interval half-width {hw} of the value "
             f"(target {_pct(tgt)}: {'met' if met else 'not met'}); the per-trial scatter the repeats show: "
             + ", ".join(f"{s} {_pct(x)}" for s, x in zip(syms, d["trial_sd"]))
             + (f" (corr {d['trial_corr']:.2f})" if d.get("trial_corr") is not None else "")
             + "; that scatter model predicts "
             + ", ".join(f"{s} +-{_pct(h)}" for s, h in zip(syms, cur["model_rel_half_width"]))
             + " for this protocol."]
    if met:
        return lines
    for i, o in enumerate(d["options"]):
        star = " (fewest insertions: recommended)" if i == d["recommended"] else ""
        reps = sorted(set(o["repeats"]))
        lines.append(f"{o['label']}: {'/'.join(str(r) for r in reps)} repeats per condition "
                     f"({o['n_insertions']} calibration insertions) -> "
                     + ", ".join(f"{s} +-{_pct(h)}" for s, h in zip(syms, o["rel_half_width"]))
                     + ("" if o["reaches_target"] else f" (target not reached with {max(o['repeats'])} repeats)")
                     + "; however many repeats: "
                     + ", ".join(f"{s} +-{_pct(h)}" for s, h in zip(syms, o["floor_rel_half_width"]))
                     + " (the measured forces' systematic error per condition and the cutting uncertainty)" + star)
    if d["recommended"] is not None:
        o = d["options"][d["recommended"]]
        new = [v for v in o["velocities_mm_s"] if v not in cur["velocities_mm_s"]]
        if o.get("depth_mm"):
            lines.append(f"To add it: record the calibration insertions to {o['depth_mm']:.3g} mm (manifest "
                         "`settings.depth_mm` of each insertion; on the virtual rig `insertion_depth_mm` of "
                         "`[protocol]` in the truth file), with the repeats above.")
            return lines
        lines.append("To add it: record the insertions (manifest `kind = \"insertion\"`, `velocity_mm_s`, one "
                     "experiment per repeat) and list every calibration velocity in `[calibration] velocities_mm_s` "
                     "of the pipeline file" + (f" (add {', '.join(f'{v:.3g}' for v in new)})" if new else "")
                     + "; on the virtual rig add `[[protocol.insertions]]` tables with `velocity_mm_s` and "
                     "`repeats` to the truth file (`needle-id dataset synth --truth`).")
    return lines
