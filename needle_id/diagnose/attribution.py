"""Which effect: refit every candidate on the calibration insertions, predict the held-out ones.

For each candidate (and the base model, refitted the same way for a fair
comparison) :func:`~needle_id.diagnose.model_adapter.refit` fits K_s, C_s and
the candidate's continuous parameters; discrete switches are enumerated.
Candidates are ranked by the reduction of the held-out RMSE.  Whether one
explains the gap is decided by :func:`~needle_id.diagnose.decision.compare`:
calibration and held-out evidence, each against the repeats' own noise in the
candidate's direction (:mod:`~needle_id.diagnose.replicate`).  The Gaussian
likelihood with the *effective* number of independent residuals ``n_eff``
(AR(1) of the base calibration residuals) and its likelihood-ratio test are
reported beside it.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import itertools
import math
import time
import traceback
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..identify.problem import DeflectionMeasurement
from .effects import Effect
from .localise import rms
from .decision import UpstreamCheck, compare
from .design import (_SIMULATION_FAILURES, SeparatingDesign, anchor_matrix, design_menu, noise_model,
                     separating_design)
from .joint import _Joint, _stream_gap, heldout_gap, joint_gap, joint_score
from .model_adapter import ExtendedModel, ModelSpec, prediction_jacobian, refit
from .replicate import candidate_blocks, combined_p, heldout_test, replicate_test
from .upstream import transverse_share_N, upstream_rel_sd

__all__ = ["CandidateResult", "Attribution", "fit_candidate", "attribute", "heldout_gap", "held_at_bounds",
           "joint_gap", "joint_score", "IDENTIFY_HINTS"]

#: the experiment that would identify an effect the insertions cannot pin down
IDENTIFY_HINTS = {
    "camera_scale": "image a ruler or the checkerboard in the needle plane",
    "camera_rotation": "image a straight rod along the insertion axis",
    "clock_offset": "record one event seen by camera and robot (LED flash or tap)",
    "insertion_friction": "fit the insertions' base force Fx (friction is nearly invisible in deflection)",
    "mode_count": "a convergence run (needle-id simulate with more modes)",
    "follower_tip_force": "insertions at large deflection, where the two tip-load forms differ most",
    "material_damping": "insertions over a wide velocity range with rotations",
}


@dataclass(frozen=True, eq=False)
class CandidateResult:
    """One fitted candidate (or the base model, ``effects == ()``).

    Attributes
    ----------
    name : str
        ``"base"`` or effect names joined by ``+``.
    status : {"ok", "failed"}
    message : str
    values, stderr : dict
        Fitted tissue fields and effect parameters (SI).
    intervals : dict
        95 % Wald intervals of the effect parameters, inflated by ``sqrt(n / n_eff)``.
    identifiability : dict
        parameter -> note, for effect parameters the insertions cannot pin down.
    at_bounds : tuple of str
    k : int
        Number of fitted parameters (switches count 1).
    rss_m2, rmse_cal_m : float
        Calibration fit.
    per_condition : dict
        condition -> dict(role, rmse_m, final_error_m).
    heldout_rmse_m, heldout_final_m : float
        Pooled over held-out points; RMS of the held-out final-tip errors.
    predictions : dict
        condition -> predicted deflection [m] on the measurement grid.
    n_calls : int
    seconds : float
    stream_rss, stream_n : dict
        Other streams (:mod:`~needle_id.diagnose.evidence`): calibration residual sum of squares
        (SI unit squared) and points, per stream.
    stream_rmse : dict
        stream -> condition -> RMSE of that stream (every condition).
    stream_residuals : dict
        (stream, condition) -> residuals of that stream (every condition; the depth stream after
        the calibration offset).
    jacobian, stream_jacobian : dict
        condition -> (n, p) and (stream, condition) -> (n, p): sensitivities of the predictions to the
        fitted free parameters (:func:`~needle_id.diagnose.model_adapter.prediction_jacobian`); only for a
        reference of the decision rule (the base, the best single), else empty.
    """

    name: str
    effects: tuple[str, ...]
    status: str
    message: str = ""
    values: dict[str, float] = field(default_factory=dict)
    stderr: dict[str, float | None] = field(default_factory=dict)
    intervals: dict[str, tuple[float, float] | None] = field(default_factory=dict)
    at_bounds: tuple[str, ...] = ()
    k: int = 0
    n_points: int = 0
    rss_m2: float = float("nan")
    rmse_cal_m: float = float("nan")
    per_condition: dict[str, dict] = field(default_factory=dict)
    heldout_rmse_m: float = float("nan")
    heldout_final_m: float = float("nan")
    predictions: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    identifiability: dict[str, str] = field(default_factory=dict)
    n_calls: int = 0
    seconds: float = 0.0
    stream_rss: dict[str, float] = field(default_factory=dict)
    stream_n: dict[str, int] = field(default_factory=dict)
    stream_rmse: dict[str, dict[str, float]] = field(default_factory=dict)
    stream_residuals: dict[tuple[str, str], np.ndarray] = field(default_factory=dict, repr=False)
    jacobian: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    stream_jacobian: dict[tuple[str, str], np.ndarray] = field(default_factory=dict, repr=False)


def _choices(effects: Sequence[Effect]) -> list[dict[str, float]]:
    disc = [p for e in effects for p in e.parameters if p.discrete]
    if not disc:
        return [{}]
    return [dict(zip([p.name for p in disc], combo)) for combo in itertools.product(*[p.choices for p in disc])]


def fit_candidate(spec: ModelSpec, effects: Sequence[Effect], measurements: Sequence[DeflectionMeasurement],
                  roles: Mapping[str, str], start: Mapping[str, float],
                  bounds: Mapping[str, tuple[float, float]], max_nfev: int = 60, streams: Sequence[Any] = (),
                  weights: Mapping[str, float] | None = None) -> CandidateResult:
    """Refit one candidate on the calibration conditions and predict every condition.

    ``streams`` (StreamSeries of every condition) are fitted jointly on the calibration
    conditions with ``weights`` (see :func:`~needle_id.diagnose.model_adapter.refit`) and
    predicted on all.  Never raises: a failing fit returns ``status="failed"`` with the reason.
    """
    t0 = time.perf_counter()
    name = "+".join(e.name for e in effects) or "base"
    names = tuple(e.name for e in effects)
    try:
        cal = [m for m in measurements if roles[m.condition.name] == "calibration"]
        weights = dict(weights or {})
        streams = [x for x in streams if weights.get(x.stream, 0.0) > 0]
        cal_s = [x for x in streams if roles.get(x.condition.name) == "calibration"]
        best = None
        for fixed in _choices(effects):
            jf, model = refit(spec, effects, cal, start, bounds, fixed=fixed, max_nfev=max_nfev, streams=cal_s,
                              weights=weights)
            if best is None or jf.rss_m2 < best[0].rss_m2:
                best = (jf, model)
        jf, model = best
        vals = [jf.values[f] for f in spec.free]
        per, preds = {}, {}
        for m in measurements:
            p = model.predict(vals, jf.values, m.condition, m.depth_m)
            preds[m.condition.name] = p
            per[m.condition.name] = dict(role=roles[m.condition.name], rmse_m=rms(m.deflection_m - p),
                                         final_error_m=float(m.deflection_m[-1] - p[-1]))
        val = [m for m in measurements if roles[m.condition.name] == "validation"]
        hr = rms(np.concatenate([m.deflection_m - preds[m.condition.name] for m in val])) if val else float("nan")
        hf = rms(np.array([per[m.condition.name]["final_error_m"] for m in val])) if val else float("nan")
        srmse: dict[str, dict[str, float]] = {}
        sres: dict[tuple[str, str], np.ndarray] = {}
        for x in streams:
            r_ = x.mean - model.predict_stream(vals, jf.values, x.condition, x.stream, x.grid_m)
            if x.stream == "depth_error_m":
                r_ = r_ + jf.depth_offset_m     # the nuisance offset fitted on the calibration insertions
            srmse.setdefault(x.stream, {})[x.condition.name] = rms(r_)
            sres[(x.stream, x.condition.name)] = r_
        k = len(spec.free) + sum(len(e.parameters) for e in effects)
        msg = jf.message if not jf.success else ""
        if jf.at_bounds:
            msg = (msg + "; " if msg else "") + f"parameter(s) {', '.join(jf.at_bounds)} at a bound"
        return CandidateResult(name=name, effects=names, status="ok", message=msg, values=jf.values,
                               stderr=jf.stderr, at_bounds=jf.at_bounds, k=k, n_points=jf.n_points,
                               rss_m2=jf.rss_m2, rmse_cal_m=math.sqrt(jf.rss_m2 / jf.n_points),
                               per_condition=per, heldout_rmse_m=hr, heldout_final_m=hf, predictions=preds,
                               n_calls=model.n_calls, seconds=time.perf_counter() - t0,
                               stream_rss=dict(jf.stream_rss), stream_n=dict(jf.stream_n), stream_rmse=srmse,
                               stream_residuals=sres)
    except Exception as exc:  # a failing candidate must not stop the others
        return CandidateResult(name=name, effects=names, status="failed",
                               message=f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=2)}",
                               seconds=time.perf_counter() - t0)


@dataclass(frozen=True, eq=False)
class Attribution:
    """Ranking of candidates against the base and the forward selection.

    Attributes
    ----------
    base : CandidateResult
    singles : tuple of CandidateResult
        Ranked by held-out RMSE reduction (failed ones last).
    pairs : tuple of CandidateResult
        Second-step candidates (best single + another effect).
    stats : dict
        name -> dict(p, replicate_p, heldout_p, delta_aic, delta_bic, lr_stat, lr_df, lr_p, reference,
        heldout_reduction_m, gap_closed, significant, reason, ...) (:func:`~needle_id.diagnose.decision.compare`).
    best_single, best_pair : str or None
        Accepted effects (``None``: nothing significant).
    n_eff : float
        Effective number of independent calibration residuals.
    noise_floor_m, heldout_gap_m : float
        Held-out RMS repeat spread (pooled) and the base's held-out gap beyond the
        noise, condition by condition (:func:`heldout_gap`), of the tip deflection.
    messages : list of str
    streams : tuple of str
        Other streams scored jointly (empty: deflection only).
    tied : tuple of str
        Significant candidates the data cannot tell apart from ``best_single`` (held-out equivalent,
        and ``best_single`` neither fits nor predicts them significantly better; ``stats[name]["apart_p"]``):
        the answer is then all of them, not ``best_single`` alone.  For every held-out-equivalent other
        ``name``: ``stats[name]["apart_from"]`` is ``best_single``, ``stats[name]["apart_p"]`` the doubled
        one-sided p that ``best_single`` fits and predicts better than it, ``stats[name]["apart_p_reverse"]``
        the doubled p of the reverse ordering (it against ``best_single``); both orderings below alpha is a
        contradiction of the two halves (said in a message, and the pair stays tied).
    designs : tuple of SeparatingDesign
        Per tied candidate, the experiment that would tell it from ``best_single``: the menu condition
        (:func:`~needle_id.diagnose.design.design_menu`) whose insertions separate the two fits best, the
        predicted difference and the insertions the apart test needs (:mod:`~needle_id.diagnose.design`).
    stream_floors, stream_gaps, stream_neff : dict
        Per stream (``"deflection"`` included when streams are used): pooled held-out
        repeat spread (SI), the base's held-out gap beyond the noise in units of that
        spread, and the effective number of independent calibration residuals.
    n_calls : int
        Every simulator call of the attribution: the refits of the base and the candidates (also the
        preliminary base refit with streams, which is not kept), the reference Jacobians of the held-out
        and apart tests (:func:`~needle_id.diagnose.model_adapter.prediction_jacobian`) and the separating
        designs.
    jacobian_calls : int
        The reference Jacobians' part of ``n_calls`` (with any base simulation the upstream check's
        transverse cutting share needed beyond them: :func:`~needle_id.diagnose.upstream.transverse_share_N`).
    heldout_weights : dict
        stream -> the weight of one squared held-out residual in the held-out and apart tests and the ranking
        score (``1 / (n_s phi_s^2)``, ``phi_s`` the stream's pooled held-out repeat spread), which the
        separating designs score against too.
    """

    base: CandidateResult
    singles: tuple[CandidateResult, ...]
    pairs: tuple[CandidateResult, ...]
    stats: dict[str, dict]
    best_single: str | None
    best_pair: str | None
    n_eff: float
    noise_floor_m: float
    heldout_gap_m: float
    messages: list[str]
    streams: tuple[str, ...] = ()
    stream_floors: dict[str, float] = field(default_factory=dict)
    stream_gaps: dict[str, float] = field(default_factory=dict)
    stream_neff: dict[str, float] = field(default_factory=dict)
    tied: tuple[str, ...] = ()
    designs: tuple[SeparatingDesign, ...] = ()
    n_calls: int = 0
    jacobian_calls: int = 0
    heldout_weights: dict[str, float] = field(default_factory=dict)

    def get(self, name: str | None) -> CandidateResult | None:
        """The candidate called ``name``."""
        for c in (self.base, *self.singles, *self.pairs):
            if c.name == name:
                return c
        return None


def held_at_bounds(c: CandidateResult, effects: Mapping[str, Effect]) -> tuple[str, ...]:
    """The parameters of ``c`` at a bound *other than* their null value.

    An effect parameter resting at a bound that is its null value (a torsion delay of 0
    while the span is fitted) is the nested, reduced form of the effect: the data need
    no more of it, and the likelihood-ratio test against the base stays valid.  Only a
    parameter held at a non-null bound (the data want more than the range allows, or
    the effect stands in for another one), or a tissue field at its bound, disqualifies.
    """
    pars = {p.name: p for en in c.effects if en in effects for p in effects[en].parameters}
    out = []
    for n in c.at_bounds:
        p = pars.get(n)
        if p is not None and abs(c.values.get(n, math.inf) - p.null) <= 0.01 * (p.bounds[1] - p.bounds[0]):
            continue
        out.append(n)
    return tuple(out)


def _intervals(c: CandidateResult, effects: Mapping[str, Effect], inflate: float) -> CandidateResult:
    iv, notes = {}, {}
    for en in c.effects:
        for p in effects[en].parameters:
            se = c.stderr.get(p.name)
            if p.discrete:
                iv[p.name] = None
                continue
            if se is None or not np.isfinite(se):
                iv[p.name] = None
                notes[p.name] = "not identifiable (singular Jacobian)"
                continue
            v = c.values[p.name]
            iv[p.name] = (v - 1.96 * inflate * se, v + 1.96 * inflate * se)
            if 2 * 1.96 * inflate * se > p.bounds[1] - p.bounds[0]:
                notes[p.name] = (f"not identifiable from these insertions (95 % interval wider than the search "
                                 f"range); {IDENTIFY_HINTS.get(en, 'another experiment is needed')}")
    return replace(c, intervals=iv, identifiability=notes)


def attribute(spec: ModelSpec, effects: Sequence[Effect], measurements: Sequence[DeflectionMeasurement],
              roles: Mapping[str, str], start: Mapping[str, float], bounds: Mapping[str, tuple[float, float]],
              *, workers: int | cf.Executor = 2, alpha: float = 0.01, min_gap_fraction: float = 0.2, n_second: int = 3,
              max_nfev: int = 60, equivalent_gap: float = 0.1, streams: Sequence[Any] = (),
              upstream: Mapping[str, Any] | None = None, design_ties: bool = True,
              progress: Callable[[str], None] | None = None) -> Attribution:
    """Refit the base and every candidate, rank them, then forward-select a second effect.

    Parameters
    ----------
    spec, measurements, roles, start, bounds
        Base model, all measured conditions and their roles, start/bounds of the tissue fields.
    effects : sequence of Effect
        Implemented candidates.
    workers : int or concurrent.futures.Executor
        Worker processes (1: in this process), or an executor to submit the candidate
        fits to (e.g. the Dask cluster of ``needle-id batch``; it is not shut down).
    alpha : float
        Level of the decision test (:mod:`~needle_id.diagnose.decision`).
    min_gap_fraction : float
        Smallest fraction of the held-out gap (beyond the noise floor) an accepted effect must close.
    n_second : int
        How many of the best other singles are tried as the second effect.
    equivalent_gap : float
        Significant candidates closing at least the first-ranked one's fraction of the held-out gap minus
        this are held-out equivalent to it; among them the one the pairwise tie tests put best (the smallest
        largest one-sided p of "it fits and predicts better than the other"; exact ties by the BIC) is the best
        single (was: the best BIC), and the others it is not told apart from are ``tied``.
    streams : sequence of StreamSeries, optional
        Other evidence of the same conditions (:mod:`~needle_id.diagnose.evidence`: the depth stream,
        base forces).  Then every candidate is refitted on all streams jointly (each weighted by its
        own pooled repeat spread), the likelihood is the sum of the streams' likelihoods, and the
        held-out gap and the ranking are taken over all streams in units of their own noise floors
        (docs/diagnosis.md, section 3).  A stream without a repeat spread is left out.
    upstream : mapping, optional
        stage name -> its uncertainty (e.g. ``{"friction": FrictionLevel}``, :mod:`~needle_id.diagnose.upstream`),
        for the candidates that rescale that stage's value (``Effect.upstream``): such a candidate explains
        only when its scale differs from the stage's value beyond the combined uncertainty.  A stage
        without an entry is taken as exact (as before), with a caveat when such a candidate is accepted.
    design_ties : bool
        For every tie, score the separating experiment (:mod:`~needle_id.diagnose.design`: one
        simulation per menu condition and tied candidate, a few dozen) into ``Attribution.designs``
        and the tie's message.
    """
    msgs: list[str] = []
    by_name = {e.name: e for e in effects}
    val = [m for m in measurements if roles[m.condition.name] == "validation"]
    floor = rms(np.concatenate([m.std_m for m in val])) if val else float("nan")
    floors = {m.condition.name: (rms(m.std_m), int(m.depth_m.size)) for m in val}
    from .evidence import by_stream, pooled_floor

    cal_names = {n for n, r in roles.items() if r == "calibration"}
    val_names = {n for n, r in roles.items() if r == "validation"}
    sig_w = rms(np.concatenate([m.std_m for m in measurements if m.condition.name in cal_names]))
    weights: dict[str, float] = {}
    grouped = by_stream([x for x in streams if x.condition.name in roles])
    for sname, xs in grouped.items():
        sc, sv = pooled_floor(xs, cal_names), pooled_floor(xs, val_names)
        if sc > 0 and sv > 0 and sig_w > 0:
            weights[sname] = sig_w / sc
        else:
            msgs.append(f"stream {sname!r} left out of the joint score: no repeat spread to weigh it by")
    use = [x for x in streams if x.stream in weights and x.condition.name in roles]

    def run_all(groups: list[tuple[Effect, ...]], starts: list[Mapping[str, float]] | None = None
                ) -> list[CandidateResult]:
        starts = starts or [start] * len(groups)
        args = [(spec, g, measurements, roles, st, bounds, max_nfev, use, weights) for g, st in zip(groups, starts)]
        if not isinstance(workers, cf.Executor) and workers <= 1:
            out = []
            for a in args:
                out.append(fit_candidate(*a))
                if progress:
                    progress(out[-1].name)
            return out
        own = not isinstance(workers, cf.Executor)
        with (cf.ProcessPoolExecutor(max_workers=workers) if own else contextlib.nullcontext(workers)) as ex:
            futs = {ex.submit(fit_candidate, *a): i for i, a in enumerate(args)}
            res: list[Any] = [None] * len(args)
            for f in cf.as_completed(futs):
                i = futs[f]
                try:
                    res[i] = f.result()
                except Exception as exc:  # worker died
                    res[i] = CandidateResult("+".join(e.name for e in groups[i]), tuple(e.name for e in groups[i]),
                                             "failed", f"worker failed: {exc}")
                if progress:
                    progress(res[i].name)
            return res

    ne: dict[str, float] = {}
    # the base is refitted first: refit's flat-null shortcut only evaluates a candidate at its null (it is
    # then the base model) and relies on the start being the base's optimum; from any other start (e.g. the
    # fitted values of `needle-id fit`) such a candidate kept an unrefitted start whenever its second start
    # fitted worse.  So a candidate with a flat null always starts from the base optimum.  (Without streams
    # the others keep the given start: in a degenerate valley the refit stops by its tolerance, and from the
    # base optimum a camera scale stopped at 0.029 for 0.036 from the given start, a 6 % higher RSS.)
    base0 = run_all([()])[0]
    pre_calls = 0       # the preliminary base refit's calls when it is not the one kept (streams)
    if base0.status != "ok":
        raise RuntimeError(f"the base model refit failed: {base0.message}")
    given = dict(start)
    start = {**given, **{f: base0.values[f] for f in spec.free}}
    n_eff0 = _neff_of(base0, measurements, roles)
    if weights:
        # the refit must maximise the likelihood it is scored by (each stream's residuals counted
        # n_eff,s / n_s times, over its known variance): the preliminary base refit gives every stream's
        # effective sample size, the weights are scaled by sqrt of its share, and every candidate (and
        # the base again) is refitted with them.  With equal weights per point instead, a candidate that
        # decouples the streams (a base angle moves Fy and Mz without the deflection) gained likelihood
        # the base had lost only to the refit's other weighting: an inflated likelihood-ratio statistic.
        from .structure import effective_sample_size

        ne = {s_: max(sum(effective_sample_size(r_) for (st, cn), r_ in base0.stream_residuals.items()
                          if st == s_ and cn in cal_names), 3.0) for s_ in weights}
        for s_ in weights:
            share = (ne[s_] / max(base0.stream_n.get(s_, 1), 1)) / (n_eff0 / base0.n_points)
            weights[s_] *= math.sqrt(share)
        first = run_all([()] + [(e,) for e in effects])
        base, singles = first[0], first[1:]
        pre_calls = base0.n_calls
    else:
        flat = [any(p.second_start is not None for p in e.parameters) for e in effects]
        base, singles = base0, run_all([(e,) for e in effects], [start if f else given for f in flat])
    if base.status != "ok":
        raise RuntimeError(f"the base model refit failed: {base.message}")
    n_eff = n_eff0 if weights else _neff_of(base, measurements, roles)
    inflate = math.sqrt(base.n_points / n_eff)
    joint = None
    if weights:
        jf = {s_: {x.condition.name: (rms(x.std), int(x.grid_m.size)) for x in grouped[s_]
                   if x.condition.name in val_names} for s_ in weights}
        phi = {s_: pooled_floor(grouped[s_], val_names) for s_ in weights}
        phi["deflection"] = floor
        sig = {s_: pooled_floor(grouped[s_], cal_names) for s_ in weights}
        sig["deflection"] = sig_w
        joint = _Joint(jf, phi, ne, sig)
    stats_: dict[str, dict] = {}

    def rep(c: CandidateResult, ref: CandidateResult, df: int) -> Any:
        return replicate_test(candidate_blocks(c, ref, measurements, roles, use, n_eff, joint), df)

    # the held-out test weighs each stream as the ranking score does (its squared held-out RMSE in units of
    # its pooled held-out repeat spread): it tests whether the candidate's reduction of that score is more
    # than the held-out repeats' noise in its direction.  (With the likelihood's n_eff,s / n_s weights the
    # smooth deflection counted ~50x less than the forces, n_eff 7 of 400 points against ~300 of 570.)
    hw: dict[str, float] = {}
    if val:
        nd = sum(m.depth_m.size for m in val)
        hw["deflection"] = 1.0 / (nd * floor ** 2) if joint is not None and floor > 0 else 1.0
    if joint is not None:
        for s_ in joint.streams:
            ns = sum(x.grid_m.size for x in grouped[s_] if x.condition.name in val_names)
            if ns and joint.phi[s_] > 0:
                hw[s_] = 1.0 / (ns * joint.phi[s_] ** 2)

    jac_calls = [0]     # the reference Jacobians' simulations (counted also when one fails)

    def with_jacobian(ref: CandidateResult, model: ExtendedModel | None = None) -> CandidateResult:
        # the reference's sensitivities on every condition, for the held-out test's reference-error part
        # (docs/diagnosis.md, section 3): 1 + (free parameters) simulations per condition
        effs = [by_name[n] for n in ref.effects]
        model = model if model is not None else ExtendedModel(spec, effs)
        try:
            jd, js = prediction_jacobian(spec, effs, ref.values, measurements, use, depth_offset=True, model=model)
        except _DESIGN_FAILURES as exc:   # a failed simulation: the test falls back, and says so
            msgs.append(f"the held-out tests against {ref.name!r} take its prediction as exact (the decision rule's is "
                        f"then liberal; a tie test's p is doubled for the selection on every path): its Jacobian "
                        f"failed ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})")
            return ref
        finally:
            jac_calls[0] += model.n_calls
        return replace(ref, jacobian=jd, stream_jacobian=js)

    def hold(c: CandidateResult, ref: CandidateResult) -> Any:
        # the held-out blocks weighted as the score, the calibration ones as the reference refit (its likelihood)
        return heldout_test(candidate_blocks(c, ref, measurements, roles, use, n_eff, joint, role="validation",
                                             weights=hw),
                            candidate_blocks(c, ref, measurements, roles, use, n_eff, joint))

    n_units = sum(m.n_repeats for m in measurements if m.condition.name in cal_names)
    cal_v = [m.condition.velocity_m_s for m in measurements if m.condition.name in cal_names]
    cal_law = [m.condition.cutting_force_N is None for m in measurements if m.condition.name in cal_names]

    base_model = ExtendedModel(spec)      # the base's Jacobian model: its simulations give the transverse share
    shares: dict[str, list[float] | None] = {}

    def transverse(stage: str) -> list[float] | None:
        # the transverse cutting force's share of each calibration insertion's Fx (upstream.transverse_share_N),
        # from the base's simulations at its fit (those of its Jacobian, so no new simulation; any is counted)
        if stage not in shares:
            win = getattr((upstream or {}).get(stage), "fx_window_m", None)
            shares[stage] = None
            if win is not None:
                n0 = base_model.n_calls
                vals = [base.values[f] for f in spec.free]
                try:
                    sh = [transverse_share_N(base_model.simulate(vals, {}, m.condition), win)
                          for m in measurements if m.condition.name in cal_names]
                    if not all(math.isfinite(x) for x in sh):
                        raise ValueError("a transverse share is not finite (the base's tip slope or force)")
                    shares[stage] = sh
                except _DESIGN_FAILURES as exc:
                    msgs.append(f"the {stage} stage's upstream sd leaves out the transverse cutting force's share "
                                f"of Fx (reads it low): the base's simulation failed ({type(exc).__name__}: {exc})")
                jac_calls[0] += base_model.n_calls - n0
        return shares[stage]

    def up_checks(c: CandidateResult, ref: CandidateResult) -> tuple[UpstreamCheck, ...]:
        # the rescales of an upstream stage's value that c adds to ref: the scale is relative (null 1, or a
        # relative error with null 0), so its upstream sd is the stage's relative sd at the calibration velocities
        out = []
        for en in c.effects:
            e = by_name.get(en)
            if e is None or not e.upstream or en in ref.effects:
                continue
            p = next(q for q in e.parameters if not q.discrete)
            se = c.stderr.get(p.name)
            # the cutting law's error reaches the scale only through Fx, and only where the law sets the force
            fx = "Fx_N" in weights
            sd_u, src = upstream_rel_sd(upstream, e.upstream, cal_v, cal_law if fx else False,
                                        transverse(e.upstream) if fx else None)
            out.append(UpstreamCheck(p.name, e.upstream, float(c.values[p.name]), p.null,
                                     inflate * se if se is not None and math.isfinite(se) else None, sd_u, src))
        return tuple(out)

    def _apart_p(x: CandidateResult, y: CandidateResult) -> float | None:
        # one-sided, before any selection: x fits (calibration, deviance of the likelihood's weights) and predicts
        # (held out) better than y; y comes with its Jacobian, so the held-out half counts y's own prediction error.
        # The calibration half takes both in-sample fits as exact (right to first order: at the least-squares
        # optimum the deviance does not move with the fitted parameters).  The chosen candidate is picked by these
        # p-values themselves (_choose_among), so the reported p is doubled (_selected_p; its level measured by
        # benchmarks/tie_level.py, docs/diagnosis.md section 3, "Level of the tie test")
        ct = heldout_test(candidate_blocks(x, y, measurements, roles, use, n_eff, joint))
        ht = hold(x, y)
        return combined_p(ct.p if ct is not None else None, ht.p if ht is not None else None)

    tied: list[str] = []
    designs: list[SeparatingDesign] = []
    design_calls = [0]
    base = with_jacobian(base, base_model)

    for c in singles:
        if c.status != "ok":
            msgs.append(f"candidate {c.name!r} failed: {c.message.splitlines()[0]}")
            continue
        stats_[c.name] = compare(c, base, n_eff, floors, min_gap_fraction, alpha, held_at_bounds(c, by_name), joint,
                                 rep, hold, n_units, up_checks(c, base))
        if c.at_bounds:
            pars = {p.name: p for p in by_name[c.name].parameters} if c.name in by_name else {}
            at_null = [n for n in c.at_bounds if n in pars
                       and abs(c.values[n] - pars[n].null) <= 0.01 * (pars[n].bounds[1] - pars[n].bounds[0])]
            held = [n for n in c.at_bounds if n not in at_null]
            if at_null:
                msgs.append(f"candidate {c.name!r}: {', '.join(at_null)} stay(s) at the null value (no effect): "
                            f"the data give no sign of it")
            if held:
                msgs.append(f"candidate {c.name!r}: {', '.join(held)} hit the bounds "
                            f"({', '.join(f'{n} = {c.values[n]:.4g}' for n in held)}): the refit is held there, so "
                            f"the data do not support the effect within its bounds, or it stands in for another effect")
    singles = [_intervals(c, by_name, inflate) if c.status == "ok" else c for c in singles]
    s0 = joint_score(base, floors, joint)
    ranked = sorted(singles, key=lambda c: (c.status != "ok", -(s0 - joint_score(c, floors, joint))
                                            if c.status == "ok" else 0))
    sig = [c for c in ranked if c.status == "ok" and stats_[c.name]["significant"]]
    if sig:
        # held-out equivalent explanations (gap closed at least that of the first-ranked minus `equivalent_gap`):
        # the held-out closure saturates once the rest is inside the noise, so the calibration evidence decides
        top = stats_[sig[0].name]["gap_closed"]
        near = [c for c in sig if stats_[c.name]["gap_closed"] >= top - equivalent_gap]
        jac: dict[str, CandidateResult] = {}
        chosen, p_one = _choose_among(near, stats_, _apart_p, jac, with_jacobian)
        if len(near) > 1:
            by_bic = min(near, key=lambda c: stats_[c.name]["delta_bic"])
            worst = _worst_p(chosen, near, p_one)
            why = (f"{chosen.name!r} is taken as the one the pairwise tests put best (the one-sided p that it fits "
                   f"and predicts better than each other one, at most {_fmt_p(worst)} one-sided; the tie test doubles it)")
            if by_bic is not chosen:
                why += (f"; the BIC on the calibration insertions would take {by_bic.name!r} "
                        f"({stats_[by_bic.name]['delta_bic']:.1f} vs {stats_[chosen.name]['delta_bic']:.1f}), but "
                        f"it measures each against the base, in the repeats' noise along its own direction, not one "
                        f"against the other")
            else:
                why += f", as the BIC on the calibration insertions ({stats_[chosen.name]['delta_bic']:.1f})"
            closed = ", ".join(f"{100 * stats_[c.name]['gap_closed']:.0f} %" for c in near)
            msgs.append(f"{' and '.join(repr(c.name) for c in near)} close the held-out gap about equally "
                        f"({closed}); " + why)
        sig = [chosen] + [c for c in sig if c is not chosen]
        # whether the data tell the chosen one apart from each held-out-equivalent other is its own test, of the
        # chosen one's predictions against the other's (non-nested, same repeat noise as the decision rule: a
        # calibration deviance test a la Vuong and the held-out test, Fisher combined), doubled for the choice
        # (_selected_p).  Not told apart at alpha: the answer is a tie, every tied candidate is named
        for c in near:
            if c is chosen:
                continue
            pa = _selected_p(p_one[(chosen.name, c.name)])
            stats_[c.name]["apart_from"] = chosen.name
            stats_[c.name]["apart_p"] = pa
            rev = _selected_p(p_one[(c.name, chosen.name)])
            stats_[c.name]["apart_p_reverse"] = rev
            apart = pa is not None and pa < alpha
            if apart and rev is not None and rev < alpha:
                # each ordering "told apart": the calibration and held-out halves (or the pairs of three) point
                # opposite ways, a sign that neither form is the truth: no pick is backed
                msgs.append(f"the apart tests of {chosen.name!r} and {c.name!r} contradict each other (p = "
                            f"{_fmt_p(pa)} for {chosen.name!r}, {_fmt_p(rev)} for {c.name!r}: their calibration "
                            f"and held-out halves, or their pairs with a third candidate, point opposite ways; "
                            f"perhaps neither form is the truth): they are kept tied")
                apart = False
            if not apart:
                tied.append(c.name)
        if tied:
            msgs.append(f"the data cannot tell {' and '.join(repr(n) for n in (chosen.name, *tied))} apart: each is "
                        f"significant and closes about the same part of the held-out gap, and {chosen.name!r} "
                        f"predicts no better than "
                        + ", ".join(f"{n!r} (p = {_fmt_p(stats_[n]['apart_p'])})" for n in tied)
                        + f" against the repeats' noise (alpha {alpha})")
            if design_ties:
                designs = _tie_designs(spec, by_name, base, chosen, [c for c in near if c.name in tied], measurements,
                                       roles, use, hw, n_eff / base.n_points,
                                       {s_: ne[s_] / max(base0.stream_n.get(s_, 1), 1) for s_ in ne}, alpha, msgs,
                                       design_calls)
    best_single = sig[0].name if sig else None
    pairs: list[CandidateResult] = []
    best_pair = None
    if sig:
        b = jac[sig[0].name] if sig[0].name in jac else with_jacobian(sig[0])
        others = [c for c in ranked if c.status == "ok" and c.name != b.name][:n_second]
        groups = [(by_name[b.name], by_name[o.name]) for o in others]
        # warm start from the best single's refit: its tissue fields and effect parameters (the second effect
        # starts at its null, or from its second start); the pair nests the single, so it can only improve
        warm = {n: v for n, v in b.values.items() if n in start or n in {p.name for p in by_name[b.name].parameters
                                                                         if not p.discrete}}
        fitted = run_all(groups, [warm] * len(groups)) if groups else []
        pairs = [_intervals(c, by_name, inflate) if c.status == "ok" else c for c in fitted]
        for c in pairs:
            if c.status != "ok":
                msgs.append(f"candidate {c.name!r} failed: {c.message.splitlines()[0]}")
                continue
            stats_[c.name] = compare(c, b, n_eff, floors, min_gap_fraction, alpha, held_at_bounds(c, by_name),
                                     joint, rep, hold, n_units, up_checks(c, b))
        pairs.sort(key=lambda c: (c.status != "ok", joint_score(c, floors, joint) if c.status == "ok" else 0))
        ok = [c for c in pairs if c.status == "ok" and stats_[c.name]["significant"]]
        best_pair = ok[0].name if ok else None
    for n_ in (best_single, best_pair):
        if n_ and stats_[n_].get("caveat"):
            msgs.append(stats_[n_]["caveat"])
    gap = heldout_gap(base, floors) if val else float("nan")
    sg: dict[str, float] = {}
    if joint:
        sg["deflection"] = gap / floor if floor > 0 else float("nan")
        sg.update({s_: _stream_gap(base, s_, joint.floors[s_]) / joint.phi[s_] for s_ in joint.streams})
    n_calls = (pre_calls + sum(c.n_calls for c in (base, *ranked, *pairs)) + jac_calls[0]
               + design_calls[0])
    return Attribution(base=base, singles=tuple(ranked), pairs=tuple(pairs), stats=stats_,
                       n_calls=n_calls, jacobian_calls=jac_calls[0], heldout_weights=dict(hw),
                       best_single=best_single, best_pair=best_pair, n_eff=n_eff, noise_floor_m=floor,
                       tied=tuple(tied), designs=tuple(designs),
                       heldout_gap_m=gap, messages=msgs, streams=joint.streams if joint else (),
                       stream_floors=dict(joint.phi) if joint else {}, stream_gaps=sg,
                       stream_neff=dict(joint.neff) if joint else {})


#: the failures a tie's separating design (and a reference's Jacobian, whose fallback is said in a message) can
#: really meet, reported in its message while the tie stands: a
#: simulation that fails on a menu condition (needle-id's ParameterError / ProfileError, both ValueError), a
#: singular or non-finite noise projection (numpy's LinAlgError, a ValueError; FloatingPointError, overflow),
#: needle-id's own errors.  Anything else (TypeError, AttributeError, KeyError: a programming error) propagates.
#: The design module's own tuple, which it catches per menu condition.
_DESIGN_FAILURES: tuple[type[BaseException], ...] = _SIMULATION_FAILURES


def _tie_designs(spec: ModelSpec, by_name: Mapping[str, Effect], base: CandidateResult, chosen: CandidateResult,
                 tied: Sequence[CandidateResult], measurements: Sequence[DeflectionMeasurement],
                 roles: Mapping[str, str], streams: Sequence[Any], weights: Mapping[str, float],
                 defl_ratio: float, stream_ratio: Mapping[str, float], alpha: float,
                 msgs: list[str], calls: list[int] | None = None) -> list[SeparatingDesign]:
    """The separating experiment of each tied candidate against ``chosen`` (its sentence into ``msgs``).

    The noise is the diagnosis': the pooled repeat spreads and the repeats' deviations of every recorded
    condition, each stream weighted as the held-out test weighs it (``weights``), the effective sample-size
    ratios of the likelihood for the white fallback; the calibration insertions anchor the wrong fit's refit
    of its tissue fields on the new ones through the base's sensitivities (``base.jacobian``).  ``alpha``: the
    tie test's level; the designs are for the one-sided ``alpha / 2`` its doubled p implies.  ``calls``:
    a one-element accumulator that gets every simulation the designs ran, a failed design's too."""
    try:
        w = dict(weights) if weights else {"deflection": 1.0}
        noise = noise_model(measurements, streams, w, {"deflection": defl_ratio, **stream_ratio})
        grids = {("deflection", m.condition.name): np.asarray(m.depth_m, float) for m in measurements}
        grids.update({(x.stream, x.condition.name): np.asarray(x.grid_m, float) for x in streams})
        menu = design_menu([m.condition for m in measurements], roles, template=spec.template is not None)
    except _DESIGN_FAILURES as exc:  # the tie stands; only its design is missing (a programming error propagates)
        msgs.append(f"no separating experiment for the tie: its noise model or menu failed: "
                    f"{type(exc).__name__}: {exc}")
        return []
    nt = len(spec.free)
    anchor = None
    if base.jacobian:
        # the calibration insertions' hold on a refit of K_s, C_s: the base's sensitivities (effects held)
        js = [(m.n_repeats, {"deflection": base.jacobian[m.condition.name][:, :nt],
                             **{s_: j[:, :nt] for (s_, cn), j in base.stream_jacobian.items()
                                if cn == m.condition.name}})
              for m in measurements if roles[m.condition.name] == "calibration" and m.condition.name in base.jacobian]
        try:
            anchor = anchor_matrix(noise, js)
        except ValueError:
            anchor = None
    out: list[SeparatingDesign] = []
    models: dict[str, ExtendedModel] = {}
    try:
        for c in tied:
            try:
                # the tie test doubles its one-sided p for the selection (_selected_p): it tells the pair apart
                # at alpha when the one-sided p is below alpha / 2, so the design is for that level
                d = separating_design(spec, by_name, chosen, c, noise, menu, alpha=alpha / 2, grids=grids,
                                      models=models, anchor=anchor)
            except _DESIGN_FAILURES as exc:  # a failing simulation of a menu condition, a singular noise projection
                msgs.append(f"no separating experiment for {chosen.name!r} ~ {c.name!r}: {type(exc).__name__}: "
                            f"{exc}")
                continue
            out.append(d)
            msgs.append(d.sentence())
    finally:
        if calls is not None:       # every design's simulations (they share the models), a failed one's too
            calls[0] += sum(m.n_calls for m in models.values())
    return out


def _choose_among(near: Sequence[CandidateResult], stats_: Mapping[str, Mapping[str, Any]],
                  apart: Callable[[CandidateResult, CandidateResult], float | None],
                  jac: dict[str, CandidateResult], with_jacobian: Callable[[CandidateResult], CandidateResult]
                  ) -> tuple[CandidateResult, dict[tuple[str, str], float | None]]:
    """The held-out-equivalent candidate the pairwise tests put best, and every ordered pair's one-sided p.

    For each ordered pair ``(x, y)`` of ``near``, ``p[(x, y)] = apart(x, y)``, the one-sided p that ``x``
    fits and predicts better than ``y`` (``y`` with its Jacobian, computed once per candidate into ``jac``).
    The chosen one minimises ``max_y p[(x, y)]`` (a p that cannot be computed counts 1: no evidence); exact
    ties of that, and a single candidate, by the smaller ``delta_bic``.  The BIC (``dk log N - T^2``) measures
    each candidate against the base, in the repeats' noise along that candidate's own direction, not one
    candidate against the other; where the noise is not the same along the two (a whole curve bending with its
    insertion's scatter more along one shape) its pick can contradict the pairwise test's direction (the
    ``step`` pair of ``benchmarks/tie_level.py``), so the choice follows the test.  The doubled p
    (:func:`_selected_p`) is a Bonferroni bound over the two orderings' one-sided tests (two different tests,
    each a Fisher combination with the other candidate's Jacobian, not complements of one another): for every
    pair of ``near`` it holds the level whatever picked the chosen one, provided each one-sided test holds its
    level at a fixed order (the ``step`` pair's does not quite: docs/diagnosis.md, section 3).
    """
    p: dict[tuple[str, str], float | None] = {}
    if len(near) < 2:
        return near[0], p
    for c in near:
        if c.name not in jac:
            jac[c.name] = with_jacobian(c)
    for x in near:
        for y in near:
            if x is not y:
                p[(x.name, y.name)] = apart(x, jac[y.name])

    def crit(x: CandidateResult) -> tuple[float, float]:
        return _worst_p(x, near, p), float(stats_[x.name]["delta_bic"])

    chosen = min(near, key=crit)
    return chosen, p


def _worst_p(x: CandidateResult, near: Sequence[CandidateResult], p: Mapping[tuple[str, str], float | None]) -> float:
    """``max_y p[(x, y)]`` over the others of ``near`` (a missing p counts 1)."""
    vals = [p.get((x.name, y.name)) for y in near if y is not x]
    return max((1.0 if v is None or not math.isfinite(v) else float(v)) for v in vals) if vals else 0.0


def _selected_p(p: float | None) -> float | None:
    """The tie test's p once the order of the pair was picked by the data: ``min(1, 2 p)`` (None stays None).

    ``p`` is the one-sided p of "the chosen candidate fits and predicts better than the other", and the
    chosen one was picked by these tests themselves (:func:`_choose_among`: with two candidates, the order
    with the smaller one-sided p; was: by the BIC).  Under the null that both are equally good, the smaller
    of the two orderings' one-sided p-values is below ``a`` with probability up to ``2 a`` when each holds its
    level; doubling is the Bonferroni bound over the two orderings (two different one-sided tests, not the
    complements of one test), valid whatever picked the order.  Applied
    to every tie test (benchmarks/tie_level.py; docs/diagnosis.md, section 3).
    """
    return None if p is None else min(1.0, 2.0 * float(p))


def _fmt_p(p: float | None) -> str:
    return "n/a" if p is None else f"{p:.2g}"


def _neff_of(base: CandidateResult, measurements: Sequence[DeflectionMeasurement],
             roles: Mapping[str, str]) -> float:
    from .structure import effective_sample_size

    tot = 0.0
    for m in measurements:
        if roles[m.condition.name] == "calibration":
            tot += effective_sample_size(m.deflection_m - base.predictions[m.condition.name])
    return max(tot, 3.0)
