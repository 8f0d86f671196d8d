"""The one place where the diagnosis calls needle-id's identification API.

It builds a :class:`~needle_id.identify.problem.TissueModel` for the base model
extended by candidate effects, simulates conditions through it, and refits the
free tissue parameters together with the effects' continuous parameters by
bounded least squares (log-parameters for the tissue fields, as
:func:`~needle_id.identify.final_fit.fit_tissue` does).  ``fit_tissue`` itself
fits tissue fields only, so the joint fit lives here; when the identify API
grows effect parameters, only this module changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from ..identify.problem import DeflectionMeasurement, InsertionCondition, TissueModel
from ..model import SimulationSettings
from ..params import NeedleParams, TemplateParams, TissueParams
from .effects import Effect

__all__ = ["ModelSpec", "ExtendedModel", "JointFit", "refit", "prediction_jacobian"]


@dataclass(frozen=True)
class ModelSpec:
    """Everything that defines the base model of a fit (picklable, sent to workers)."""

    needle: NeedleParams
    tissue: TissueParams
    free: tuple[str, ...]
    settings: SimulationSettings
    template: TemplateParams | None = None


def _key(x: float) -> float:
    return float(f"{x:.12g}")


class ExtendedModel:
    """Base model plus effects; predicts what the camera reports for a condition.

    Simulations are cached on (tissue values, settings-/tissue-effect values,
    condition), so measurement-effect parameters cost no simulator call.
    """

    def __init__(self, spec: ModelSpec, effects: Sequence[Effect] = ()) -> None:
        self.spec, self.effects = spec, tuple(effects)
        self._cache: dict = {}
        self.n_calls = 0

    def _sim_key_values(self, eff_values: Mapping[str, float]) -> tuple:
        # only parameters of effects acting on settings or tissue change the simulation
        out = []
        for e in self.effects:
            if e.changes_simulation:
                out.extend(_key(eff_values[p.name]) for p in e.parameters)
        return tuple(out)

    def simulate(self, values: Sequence[float], eff_values: Mapping[str, float], condition: InsertionCondition):
        """The :class:`~needle_id.model.SimulationResult` of one condition (cached)."""
        # the condition by its repr: a NaN field (``cutting_force_N`` by default) makes two equal conditions
        # unequal, and their hashes differ, once they are distinct objects (after pickling: a worker process,
        # a cache file); the deflection and each stream of a condition then missed each other's simulation
        key = (tuple(_key(v) for v in values), self._sim_key_values(eff_values), repr(condition))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        s, t = self.spec.settings, self.spec.tissue
        for e in self.effects:
            s, t = e.settings(eff_values, s), e.tissue(eff_values, t)
        model = TissueModel(self.spec.needle, t, free=self.spec.free, template=self.spec.template, settings=s)
        res = model.run(list(values), condition)
        self.n_calls += 1
        if len(self._cache) > 256:
            self._cache.clear()
        self._cache[key] = res
        return res

    def predict(self, values: Sequence[float], eff_values: Mapping[str, float], condition: InsertionCondition,
                depth_m: NDArray) -> NDArray:
        """Predicted measured tip deflection [m] at ``depth_m`` (the camera's depth)."""
        res = self.simulate(values, eff_values, condition)
        x = np.maximum.accumulate(res.depth_m)
        keep = np.concatenate([[True], np.diff(x) > 0])
        curve = (x[keep], res.tip_deflection_m[keep])
        for e in self.effects:
            curve = e.observe(eff_values, condition.velocity_m_s, curve)
        d, w = curve
        d = np.maximum.accumulate(d)
        ok = np.concatenate([[True], np.diff(d) > 0])
        return np.interp(np.asarray(depth_m, float), d[ok], w[ok])

    def predict_stream(self, values: Sequence[float], eff_values: Mapping[str, float],
                       condition: InsertionCondition, stream: str, grid_m: NDArray) -> NDArray:
        """Predicted value of another stream (:mod:`~needle_id.diagnose.evidence`) on ``grid_m``.

        ``depth_error_m``: the effects' depth error on the true tip path, placed at the
        tracker's depth (the effects' ``observe`` chain); zero for the base model.
        Forces and torque: the simulation's carrier force against the robot depth
        (measurement effects do not touch the force sensor).
        """
        res = self.simulate(values, eff_values, condition)
        x = np.maximum.accumulate(res.depth_m)
        keep = np.concatenate([[True], np.diff(x) > 0])
        g = np.asarray(grid_m, float)
        if stream == "depth_error_m":
            curve = (x[keep], res.tip_deflection_m[keep])
            err = np.zeros_like(curve[0])
            for e in self.effects:
                err = err + e.depth_error(eff_values, condition.velocity_m_s, curve)
            for e in self.effects:
                curve = e.observe(eff_values, condition.velocity_m_s, curve)
            d = np.maximum.accumulate(curve[0])
            ok = np.concatenate([[True], np.diff(d) > 0])
            return np.interp(g, d[ok], err[ok])
        return np.interp(g, x[keep], np.asarray(getattr(res, stream))[keep])


@dataclass(frozen=True, eq=False)
class JointFit:
    """Result of :func:`refit`.

    Attributes
    ----------
    values : dict
        Tissue fields and effect parameters at the optimum (SI).
    stderr : dict
        Standard errors from the Jacobian (unscaled; see the caller for the
        correlation inflation).  ``None`` where singular.
    rss_m2 : float
        Residual sum of squares over the calibration points.
    n_points : int
    at_bounds : tuple of str
        Parameters (tissue fields or effect parameters) that ended within 1 % of
        their search interval from a bound (log scale for tissue fields).
    n_calls : int
        Simulator runs.
    stream_rss, stream_n : dict
        Other streams: calibration residual sum of squares (SI unit squared) and points.
    depth_offset_m : float
        The depth stream's nuisance offset (model minus measured, profiled out).
    success : bool
    message : str
    """

    values: dict[str, float]
    stderr: dict[str, float | None]
    rss_m2: float
    n_points: int
    at_bounds: tuple[str, ...]
    n_calls: int
    success: bool
    message: str
    residuals_m: NDArray = field(repr=False, default_factory=lambda: np.empty(0))
    stream_rss: dict[str, float] = field(default_factory=dict)
    stream_n: dict[str, int] = field(default_factory=dict)
    depth_offset_m: float = 0.0


def _unpack(x: NDArray, nt: int, cont: Sequence[Any], fixed: Mapping[str, float]
            ) -> tuple[list[float], dict[str, float]]:
    """The refit coordinates ``x`` (log tissue fields, effect parameters in ``typical`` units) as
    (tissue values, effect values over ``fixed``)."""
    ev = dict(fixed)
    ev.update({p.name: float(x[nt + i]) * p.typical for i, p in enumerate(cont)})
    return [math.exp(v) for v in x[:nt]], ev


def refit(spec: ModelSpec, effects: Sequence[Effect], calibration: Sequence[DeflectionMeasurement],
          start: Mapping[str, float], bounds: Mapping[str, tuple[float, float]],
          fixed: Mapping[str, float] | None = None, max_nfev: int = 60, streams: Sequence[Any] = (),
          weights: Mapping[str, float] | None = None, tol: float = 1e-6) -> tuple[JointFit, ExtendedModel]:
    """Fit the free tissue fields and the continuous effect parameters on ``calibration``.

    Parameters
    ----------
    spec : ModelSpec
        Base model.
    effects : sequence of Effect
        Candidate effects (all implemented).
    calibration : sequence of DeflectionMeasurement
        Calibration insertions.
    start, bounds : mapping
        Start and bounds of every free tissue field (natural units).
    fixed : mapping, optional
        Values of the discrete effect parameters (switches), held fixed.
    max_nfev : int
        Function-evaluation budget.
    streams : sequence of StreamSeries, optional
        Calibration series of other streams (:mod:`~needle_id.diagnose.evidence`), fitted jointly.
    weights : mapping, optional
        stream -> factor turning its residual into deflection-equivalent metres
        (``sigma_deflection / sigma_stream``, the ratio of the pooled repeat spreads).
    tol : float
        ``xtol`` and ``ftol`` of the least-squares solver.  1e-6 is far below what the
        statistics resolve (a relative RSS change of 1e-6 moves the likelihood-ratio
        statistic by about ``n_eff`` x 1e-6, under 1e-3 here); tighter only costs
        iterations (1e-10 needed 20-30 % more simulations for the same RSS to 7 digits).

    Effect parameters start at their null value unless ``start`` names them (a warm start,
    used for the forward-selection pairs).  Effects with a ``second_start``
    (:class:`~needle_id.diagnose.effects.EffectParameter`) have a flat null: when every effect
    of the refit has one, the null is evaluated once (it is the base model) instead of refitted
    from, and the refit starts from the second start; otherwise both starts are refitted.  The
    better is kept.
    """
    fixed = dict(fixed or {})
    model = ExtendedModel(spec, effects)
    cont = [p for e in effects for p in e.parameters if not p.discrete]
    for e in effects:
        for p in e.parameters:
            if p.discrete:
                fixed.setdefault(p.name, p.null)
    nt = len(spec.free)
    # effect parameters start at their null value, or where ``start`` names them (a warm start: e.g. a
    # forward-selection pair from the fitted best single)
    x0 = [math.log(start[f]) for f in spec.free] + [start.get(p.name, p.null) / p.typical for p in cont]
    lo = [math.log(bounds[f][0]) for f in spec.free] + [p.bounds[0] / p.typical for p in cont]
    hi = [math.log(bounds[f][1]) for f in spec.free] + [p.bounds[1] / p.typical for p in cont]
    x0 = np.clip(x0, lo, hi)

    def unpack(x: NDArray) -> tuple[list[float], dict[str, float]]:
        return _unpack(x, nt, cont, fixed)

    weights = dict(weights or {})
    n_defl = int(sum(m.depth_m.size for m in calibration))

    is_depth = [s.stream == "depth_error_m" for s in streams]

    def stream_parts(vals: list[float], ev: Mapping[str, float]) -> tuple[list[NDArray], float]:
        # the depth stream is taken up to one constant (the tracker's tip-localisation bias along
        # the needle, a nuisance offset profiled out in closed form: the mean depth residual)
        parts = [model.predict_stream(vals, ev, s.condition, s.stream, s.grid_m) - s.mean for s in streams]
        dp = [p_ for p_, d_ in zip(parts, is_depth) if d_]
        off = float(np.mean(np.concatenate(dp))) if dp else 0.0
        return [p_ - off if d_ else p_ for p_, d_ in zip(parts, is_depth)], off

    def resid(x: NDArray) -> NDArray:
        vals, ev = unpack(x)
        parts = [model.predict(vals, ev, m.condition, m.depth_m) - m.deflection_m for m in calibration]
        if streams:
            sp, _ = stream_parts(vals, ev)
            parts += [weights.get(s.stream, 0.0) * p_ for s, p_ in zip(streams, sp)]
        return np.concatenate(parts)

    def solve(x: NDArray) -> Any:
        return least_squares(resid, x, bounds=(lo, hi), method="trf", diff_step=1e-3, x_scale=1.0,
                             max_nfev=max_nfev, xtol=tol, ftol=tol)

    cold = [p for p in cont if p.name not in start]
    need2 = any(p.second_start is not None for p in cold)
    # effects whose parameters start at the null: each has a flat null when it has a second start
    cold_eff = [e for e in effects if any(p in cold for p in e.parameters)]
    flat = need2 and all(any(p.second_start is not None for p in e.parameters if p in cold) for e in cold_eff)
    if flat:
        # every effect started at its null has a flat null there (SLS at ratio 0, where tau has no gradient and
        # the ratio is degenerate with K_s; a layer at ratio 1): a gradient method started there stays there,
        # so the null start is only evaluated (the base model, or the warm-started effects) and the refit
        # starts off it
        f0 = resid(np.asarray(x0, float))
        res = SimpleNamespace(x=np.asarray(x0, float), fun=f0, cost=0.5 * float(f0 @ f0), jac=None,
                              success=True, message="the null value (the refit from the second start was worse)")
    else:
        res = solve(x0)
    if need2:
        x1 = np.clip(list(res.x[:nt]) + [p.second_start / p.typical if p.second_start is not None and p in cold
                                         else res.x[nt + i] for i, p in enumerate(cont)], lo, hi)
        res1 = solve(x1)
        if res1.cost < res.cost:
            res = res1
    # a parameter started on a bound (its null: no clearance, no stiffening, no lag) cannot leave it with the
    # trust-region-reflective method when the gradient there points out of the box (Coleman-Li scaling
    # x - lb = 0), even where a joint move with K_s would lower the misfit: such a refit also starts one
    # typical step inside, and the better is kept (else "stays at the null" would be the start, not the data)
    # "still there" is closer to the bound than half that typical step: the solver keeps its iterates strictly
    # feasible and may creep off a bound it cannot really leave (the harness's strain stiffening ended at
    # 5e-5 of a typical step with the joint optimum at 38 typical steps; the first test, 1e-6, missed it)
    on_bound = [i for i, p in enumerate(cont) if p in cold and p.second_start is None
                and any(abs(x0[nt + i] - b[nt + i]) < 1e-12 and abs(res.x[nt + i] - b[nt + i]) < 0.5
                        for b in (lo, hi))]
    if on_bound:
        x2 = np.array(res.x, float)
        for i in on_bound:
            j = nt + i
            x2[j] = lo[j] + 1.0 if abs(x0[j] - lo[j]) < 1e-12 else hi[j] - 1.0
        res2 = solve(np.clip(x2, lo, hi))
        if res2.cost < res.cost:
            res = res2
    vals, ev = unpack(res.x)
    offset = stream_parts(vals, ev)[1] if any(is_depth) else 0.0
    values = dict(zip(spec.free, vals))
    values.update(ev)
    r_all = np.asarray(res.fun)
    srss: dict[str, float] = {}
    sn: dict[str, int] = {}
    i0 = n_defl
    for s_ in streams:
        m_ = s_.grid_m.size
        w_ = weights.get(s_.stream, 0.0)
        if w_ > 0:
            srss[s_.stream] = srss.get(s_.stream, 0.0) + float(np.sum((r_all[i0:i0 + m_] / w_) ** 2))
            sn[s_.stream] = sn.get(s_.stream, 0) + m_
        i0 += m_
    r = r_all[:n_defl]
    n, k = r.size, res.x.size
    stderr: dict[str, float | None] = {name: None for name in values}
    try:
        if res.jac is None:
            raise np.linalg.LinAlgError("no Jacobian at the null value")
        jtj_inv = np.linalg.inv(res.jac.T @ res.jac)
        s2 = float(r_all @ r_all) / max(r_all.size - k, 1)
        sd = np.sqrt(np.clip(np.diag(jtj_inv) * s2, 0, None))
        for i, f in enumerate(spec.free):
            stderr[f] = float(values[f] * sd[i])
        for i, p in enumerate(cont):
            stderr[p.name] = float(sd[nt + i] * p.typical)
    except np.linalg.LinAlgError:
        pass
    names = list(spec.free) + [p.name for p in cont]
    # at a bound: within 1 % of the range; at an effect parameter's null bound also within 1 % of its typical
    # step (coordinates in typical steps), so a 0.75 s SLS relaxation time is not "at" the 0 bound of its
    # 0-100 s range ("no effect"); a non-null bound keeps 1 % of the range (held there: disqualifies)
    def _near(i: int, b: float) -> float:
        if i < nt:
            return 0.01 * (hi[i] - lo[i])
        p = cont[i - nt]
        at_null = abs(b - p.null / p.typical) < 1e-12
        return 0.01 * (min(hi[i] - lo[i], 1.0) if at_null else hi[i] - lo[i])

    at = tuple(n for i, n in enumerate(names)
               if res.x[i] - lo[i] < _near(i, lo[i]) or hi[i] - res.x[i] < _near(i, hi[i]))
    return JointFit(values=values, stderr=stderr, rss_m2=float(r @ r), n_points=int(n), at_bounds=at,
                    n_calls=model.n_calls, success=bool(res.success), message=str(res.message),
                    residuals_m=r, stream_rss=srss, stream_n=sn, depth_offset_m=offset), model


def prediction_jacobian(spec: ModelSpec, effects: Sequence[Effect], values: Mapping[str, float],
                        measurements: Sequence[DeflectionMeasurement], streams: Sequence[Any] = (),
                        depth_offset: bool = False, step: float = 1e-3, model: ExtendedModel | None = None
                        ) -> tuple[dict[str, NDArray], dict[tuple[str, str], NDArray]]:
    """Sensitivities of a fitted model's predictions to its free parameters, by forward differences.

    The parameters are those :func:`refit` fits: the free tissue fields (in log) and the
    effects' continuous parameters (in units of their ``typical``; switches stay at ``values``),
    plus, with ``depth_offset``, the depth stream's nuisance offset (a column of -1 on that stream:
    the prediction is taken up to the offset).  The step is ``refit``'s (``step`` relative, at
    least ``step`` absolute in these coordinates): 1 + (parameters) simulations per condition.
    ``model``: the :class:`ExtendedModel` of ``spec`` and ``effects`` to simulate with (its
    ``n_calls`` then counts the simulations, also when one fails, and its cache keeps them);
    default a new one.

    Raises
    ------
    ValueError
        When ``model`` is not of ``spec`` and ``effects``.

    Returns
    -------
    (dict, dict)
        condition name -> (n, p) of the deflection on ``depth_m``; (stream, condition name) -> (n, p)
        of each stream on its grid.
    """
    if model is None:
        model = ExtendedModel(spec, effects)
    elif model.spec != spec or model.effects != tuple(effects):
        raise ValueError("prediction_jacobian: the model given is not of this spec and these effects")
    cont = [p for e in effects for p in e.parameters if not p.discrete]
    nt = len(spec.free)
    x0 = np.array([math.log(values[f]) for f in spec.free] + [values[p.name] / p.typical for p in cont], float)
    ev0 = {p.name: values[p.name] for e in effects for p in e.parameters}

    def unpack(x: NDArray) -> tuple[list[float], dict[str, float]]:
        return _unpack(x, nt, cont, ev0)

    def predict_all(x: NDArray) -> tuple[dict[str, NDArray], dict[tuple[str, str], NDArray]]:
        vals, ev = unpack(x)
        d = {m.condition.name: model.predict(vals, ev, m.condition, m.depth_m) for m in measurements}
        st = {(s.stream, s.condition.name): model.predict_stream(vals, ev, s.condition, s.stream, s.grid_m)
              for s in streams}
        return d, st

    base_d, base_s = predict_all(x0)
    cols_d: dict[str, list[NDArray]] = {k: [] for k in base_d}
    cols_s: dict[tuple[str, str], list[NDArray]] = {k: [] for k in base_s}
    for i in range(x0.size):
        h = step * max(1.0, abs(x0[i]))
        x = x0.copy()
        x[i] += h
        pd_, ps_ = predict_all(x)
        for k in base_d:
            cols_d[k].append((pd_[k] - base_d[k]) / h)
        for k in base_s:
            cols_s[k].append((ps_[k] - base_s[k]) / h)
    extra = bool(depth_offset and any(k[0] == "depth_error_m" for k in base_s))
    jd = {k: np.column_stack(v + ([np.zeros_like(base_d[k])] if extra else [])) for k, v in cols_d.items()}
    js = {k: np.column_stack(v + ([(-1.0 if k[0] == "depth_error_m" else 0.0) * np.ones_like(base_s[k])]
                                  if extra else [])) for k, v in cols_s.items()}
    return jd, js
