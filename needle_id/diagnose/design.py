"""The separating experiment of a tie: which extra insertions would tell two candidates apart.

When the attribution cannot tell the chosen candidate from another one
(:attr:`~needle_id.diagnose.attribution.Attribution.tied`), both fits explain the
recorded conditions about equally.  They still differ elsewhere: this module
predicts a menu of insertion conditions a rig can run (:func:`design_menu`: the
dataset's own conditions and variants of velocity, rotation depth and template)
with both fitted candidates, and scores how well one insertion of each would
separate them against the repeat-to-repeat noise the diagnosis measures.

Score of one condition (docs/diagnosis.md, "The separating experiment").  With
``Delta_s`` the difference of the two fits' predictions of stream ``s`` on the
condition's grid and ``w_s`` the weight of a squared residual of that stream (the
held-out test's), the apart test's held-out deviance gain over ``N`` insertions of
the condition, when one of the two candidates is the truth, has the mean
``S = sum_s w_s |Delta_s|^2`` and the standard deviation ``2 sqrt(V1 / N)``, with
``V1`` the variance of ``sum_s w_s Delta_s . d`` for one insertion's deviation ``d``
from the condition's mean (:func:`~needle_id.diagnose.replicate.heldout_test`).  The
noncentrality per insertion is ``delta1 = S / (2 sqrt(V1))``, and ``N`` insertions
reach level ``alpha`` with power ``1 - beta`` when
``sqrt(N) delta1 >= z_{1-alpha} + z_{1-beta}`` (normal approximation, one-sided):
``N = ceil(((z_{1-alpha} + z_{1-beta}) / delta1)^2)``, at least 2 (the test
estimates its variance from the repeats).

The noise ``V1``: the repeats of the smooth, depth-correlated scatter (a whole
curve bends with its insertion's tissue) are not white, so ``V1`` is not
``sigma^2 |Delta|^2``.  It is estimated as the replicate test does
(:mod:`~needle_id.diagnose.replicate`): every recorded insertion's deviation from
its condition's mean (all streams of one insertion together), interpolated onto
the design condition's grid and projected on ``w Delta``, pooled
``sum_c sum_i p_ci^2 / sum_c (m_c - 1)`` over the dataset's conditions of the same
kind (with or without template, with or without rotations; all conditions when
none is of that kind).  That is the assumption: a new condition's repeat noise
is that of the recorded conditions of its kind.  Without repeats (or when their
projection vanishes) the white AR(1) model of the likelihood stands in:
``V1 = sum_s w_s^2 sigma_s^2 |Delta_s|^2 n_s / n_eff,s`` with the pooled repeat
spread ``sigma_s`` and the diagnosis' effective sample-size ratio
(:func:`~needle_id.diagnose.structure.effective_sample_size`); it is reported
beside the first in every case (``white_noncentrality``).

The wrong fit answers: given the calibration insertions' hold on a refit
(``anchor``, :func:`anchor_matrix`), the wrong candidate's free tissue fields
refit on the ``N`` new insertions, linearised,
``(A_cal + N J'W J) dtheta = N J'W Delta`` (``J`` the chosen fit's sensitivities
on the condition, ``W`` the likelihood's point weights), and only
``Delta - J dtheta`` counts: ``N`` is the smallest count with
``sqrt(N) delta1(N) >= z_{1-alpha} + z_{1-beta}`` (``repeats_held``: both fits
held at their values).  Further assumptions: the refit moves the tissue fields
only (the effects' parameters are held) and its new misfit of the calibration
insertions is not counted; the new insertions are scored alone (the recorded
evidence of the tie, ``apart_p``, only adds); the depth stream's difference is
taken up to a constant (its tracker offset, a nuisance of every fit).  Cost:
one simulation per menu condition and candidate, and one per free tissue field
and condition for the sensitivities (shared by the chosen fit's pairs).

Measured over many draws on the withheld-effects harness's ties (``benchmarks/design_power.py``;
docs/diagnosis.md, "Checking the separating experiment's count"): the count's z holds where one fit is the
truth, its sd over the draws is 1.9-4.3 (not 1; 2.4-2.7 where one fit is the truth) at a velocity no recorded
condition of its kind has, and the
ties rarely resolve to the right effect at the suggested count (a third form, the held parameters of the chosen
fit, the refit the held-out insertions do not make, the recorded evidence pooled in).  Since then (the ninth
session): the count is the larger of the held and the refit counts (the new insertions may be held out, which
refit nothing, or fitted); a condition whose velocity lies outside the recorded velocities of its kind (with
or without template, with or without rotations) is ``extrapolated``: its noise is not the recorded one there,
so it ranks after every condition inside (``best`` is the best inside when any separates), and its sentence
asks for a pilot of a few insertions to measure the noise before the count is trusted; every sentence says
the count assumes one of the two fits is the truth and points at the measured shortfall.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from ..errors import NeedleIdError
from ..identify.problem import DeflectionMeasurement, InsertionCondition
from .effects import Effect
from .evidence import pooled_floor
from .model_adapter import ExtendedModel, ModelSpec

if TYPE_CHECKING:  # attribution imports this module
    from .attribution import CandidateResult

__all__ = ["NoiseModel", "DesignCondition", "SeparatingDesign", "noise_model", "design_menu",
           "repeats_needed", "anchor_matrix", "separating_design", "is_extrapolated"]

DEFLECTION = "deflection"
#: what a simulation of a menu condition can really raise (the simulator's ParameterError / ProfileError are
#: ValueErrors; overflow, a singular solve): the condition is then left out; anything else propagates
_SIMULATION_FAILURES: tuple[type[BaseException], ...] = (ValueError, ArithmeticError, NeedleIdError)


@dataclass(frozen=True, eq=False)
class _Recorded:
    """One recorded condition's repeat deviations: stream -> (grid, (m, n) deviations); its deflection mean."""

    condition: InsertionCondition
    streams: dict[str, tuple[NDArray, NDArray]]
    deflection_m: NDArray | None = None

    @property
    def n_repeats(self) -> int:
        return int(next(iter(self.streams.values()))[1].shape[0]) if self.streams else 0


@dataclass(frozen=True, eq=False)
class NoiseModel:
    """The repeat noise the separating design is scored against.

    Attributes
    ----------
    sigma : dict
        stream -> pooled repeat spread (SI; ``"deflection"`` in metres).
    neff_ratio : dict
        stream -> effective number of independent residuals per point, ``n_eff,s / n_s``
        (the white AR(1) fallback).
    weights : dict
        stream -> weight of one squared residual point (only ratios between streams matter).
    recorded : tuple
        Per recorded condition with >= 2 repeats, the repeats' deviations from their mean per stream.
    grids : dict
        stream -> depth grid [m] of the deepest recorded condition (the grid of a menu variant).
    """

    sigma: dict[str, float]
    neff_ratio: dict[str, float]
    weights: dict[str, float]
    recorded: tuple[_Recorded, ...] = field(default=(), repr=False)
    grids: dict[str, NDArray] = field(default_factory=dict, repr=False)

    @property
    def streams(self) -> tuple[str, ...]:
        """The scored streams (``"deflection"`` first)."""
        return tuple(s for s in self.weights if self.weights[s] > 0)


def noise_model(measurements: Sequence[DeflectionMeasurement], streams: Sequence[Any] = (),
                weights: Mapping[str, float] | None = None, neff_ratio: Mapping[str, float] | None = None
                ) -> NoiseModel:
    """The repeat noise of a dataset: pooled spreads, per-insertion deviations, grids.

    Parameters
    ----------
    measurements : sequence of DeflectionMeasurement
        Every recorded condition (calibration and held out).
    streams : sequence of StreamSeries, optional
        The other streams scored jointly (only those named in ``weights`` are kept).
    weights : mapping, optional
        stream -> weight of one squared residual point (``"deflection"`` included); default
        deflection only, weight 1.
    neff_ratio : mapping, optional
        stream -> ``n_eff,s / n_s`` (default 1: white).

    Returns
    -------
    NoiseModel
        Pooled spreads, weights and the recorded insertions' deviations per stream.
    """
    weights = {DEFLECTION: 1.0} if weights is None else {k: float(v) for k, v in weights.items() if v > 0}
    neff_ratio = dict(neff_ratio or {})
    sig: dict[str, float] = {}
    stds = [m.std_m for m in measurements if m.n_repeats >= 2]
    sig[DEFLECTION] = float(np.sqrt(np.mean(np.concatenate(stds) ** 2))) if stds else 0.0
    use = [x for x in streams if x.stream in weights and x.stream != DEFLECTION]
    for s_ in {x.stream for x in use}:
        sig[s_] = pooled_floor([x for x in use if x.stream == s_ and x.n_repeats >= 2])
    weights = {k: v for k, v in weights.items() if k == DEFLECTION or k in sig}
    rec = []
    for m in measurements:
        if m.n_repeats < 2:
            continue
        d: dict[str, tuple[NDArray, NDArray]] = {
            DEFLECTION: (np.asarray(m.depth_m, float), np.atleast_2d(m.repeats_m - m.deflection_m))}
        for x in use:
            dev = np.atleast_2d(np.asarray(x.repeats, float) - x.mean) if np.size(x.repeats) else None
            # the streams of one insertion are projected together: only with the deflection's repeats, in order
            if x.condition.name == m.condition.name and dev is not None and dev.shape[0] == m.n_repeats:
                d[x.stream] = (np.asarray(x.grid_m, float), dev)
        rec.append(_Recorded(m.condition, d, np.asarray(m.deflection_m, float)))
    deep = max(measurements, key=lambda m: m.condition.depth_m) if measurements else None
    grids: dict[str, NDArray] = {}
    if deep is not None:
        grids[DEFLECTION] = np.asarray(deep.depth_m, float)
        for x in use:
            if x.condition.name == deep.condition.name:
                grids[x.stream] = np.asarray(x.grid_m, float)
        for s_ in sorted({x.stream for x in use} - set(grids)):  # a stream the deepest lacks: the deepest with it
            grids[s_] = np.asarray(max((x for x in use if x.stream == s_), key=lambda x: x.condition.depth_m).grid_m,
                                   float)
    return NoiseModel(sigma=sig, neff_ratio={s_: float(neff_ratio.get(s_, 1.0)) for s_ in weights},
                      weights=weights, recorded=tuple(rec), grids=grids)


def _kind(c: InsertionCondition) -> tuple[bool, bool]:
    return bool(c.template), bool(c.rotation_depths_m)


def is_extrapolated(condition: InsertionCondition, recorded: Sequence[InsertionCondition]) -> bool:
    """Whether the repeat noise of ``condition`` is an extrapolation of the recorded one.

    It is when no recorded condition with repeats is of its kind (with or without template, with or
    without rotations: the noise model pools by kind), or its velocity lies outside their velocity range.
    On the withheld-effects harness the design's z had an sd of 1.9-4.3 over the draws (2.4-2.7 where one
    fit is the truth), not 1, at 50 mm/s with rotations recorded only at 5-20 mm/s, and 1.0-1.2 at a
    recorded velocity (``benchmarks/design_power.py``); likely the per-insertion scatter moves a fast
    insertion more (not checked further).

    Parameters
    ----------
    condition : InsertionCondition
        The menu condition.
    recorded : sequence of InsertionCondition
        The recorded conditions whose repeats the noise model pools.

    Returns
    -------
    bool
        True when the noise of ``condition`` is not backed by recorded repeats of its kind and velocity.
    """
    v = [r.velocity_m_s for r in recorded if _kind(r) == _kind(condition)]
    if not v:
        return True
    tol = 1e-9 + 1e-6 * max(v)
    return not (min(v) - tol <= condition.velocity_m_s <= max(v) + tol)


def _signature(c: InsertionCondition) -> tuple:
    return (round(c.velocity_m_s, 6), round(c.depth_m, 6), tuple(round(r, 6) for r in c.rotation_depths_m),
            bool(c.template))


def design_menu(conditions: Sequence[InsertionCondition], roles: Mapping[str, str] | None = None, *,
                velocities_mm_s: Sequence[float] = (5.0, 10.0, 20.0, 30.0, 50.0),
                rotation_velocities_mm_s: Sequence[float] = (5.0, 50.0),
                rotation_fractions: Sequence[float] = (0.3, 0.5, 0.7),
                template_velocities_mm_s: Sequence[float] = (5.0, 20.0, 50.0),
                template: bool = True) -> list[tuple[InsertionCondition, str]]:
    """Insertion conditions a rig can run, to score a separating experiment on.

    The dataset's own ``conditions`` (origin: their role), then variants at the deepest
    recorded depth (never deeper): straight insertions at ``velocities_mm_s``; one 180-degree
    rotation at ``rotation_fractions`` of the depth (rounded to 1 mm) at
    ``rotation_velocities_mm_s``; with the template (when ``template``) at
    ``template_velocities_mm_s``.  Variants take the recorded conditions' stage acceleration
    (the most common one) and, where a recorded condition has the same velocity, its measured
    cutting force.  Duplicates of a recorded condition are left out.

    Parameters
    ----------
    conditions : sequence of InsertionCondition
        The recorded conditions (calibration and held out).
    roles : mapping, optional
        condition name -> ``"calibration"`` or ``"validation"`` (default: ``"recorded"``).
    velocities_mm_s, rotation_velocities_mm_s, template_velocities_mm_s : sequence of float
        Insertion velocities [mm/s] of the straight, rotation and template variants.
    rotation_fractions : sequence of float
        Depths of the one rotation, as fractions of the recorded depth.
    template : bool
        Whether the rig has a template (the template variants).

    Returns
    -------
    list of (InsertionCondition, str)
        Condition and origin (``"calibration"``, ``"validation"`` or ``"variant"``).
    """
    roles = roles or {}
    out = [(c, roles.get(c.name, "recorded")) for c in conditions]
    if not conditions:
        return out
    seen = {_signature(c) for c in conditions}
    depth = max(c.depth_m for c in conditions)
    accs = [c.acceleration_m_s2 for c in conditions]
    acc = max(set(accs), key=accs.count)
    force = {round(c.velocity_m_s, 6): c.cutting_force_N for c in conditions if c.cutting_force_N is not None}

    def add(v_mm: float, rot_mm: tuple[float, ...] = (), tpl: bool = False) -> None:
        v = 1e-3 * v_mm
        name = (f"v{v_mm:02g}" + ("-rot" + "-".join(f"{r:g}" for r in rot_mm) if rot_mm else "")
                + ("-tpl" if tpl else ""))
        c = InsertionCondition(name, v, depth, tuple(1e-3 * r for r in rot_mm), tpl, acceleration_m_s2=acc,
                               cutting_force_N=force.get(round(v, 6)))
        if _signature(c) not in seen:
            seen.add(_signature(c))
            out.append((c, "variant"))

    for v in velocities_mm_s:
        add(v)
    for v in rotation_velocities_mm_s:
        for f in rotation_fractions:
            add(v, (float(round(1e3 * f * depth)),))
    if template:
        for v in template_velocities_mm_s:
            add(v, (), True)
    return out


def repeats_needed(noncentrality: float, alpha: float, power: float = 0.8) -> int | None:
    """Insertions for a one-sided test of level ``alpha`` to reach ``power`` (normal approximation).

    ``N = ceil(((z_{1-alpha} + z_power) / delta1)^2)``, at least 2; ``None`` when ``delta1 <= 0``
    (no number of insertions separates).
    """
    if not (noncentrality > 0) or not math.isfinite(noncentrality):
        return None
    z = stats.norm.isf(alpha) + stats.norm.ppf(power)
    return max(2, math.ceil((z / noncentrality) ** 2 - 1e-9))


@dataclass(frozen=True)
class DesignCondition:
    """One menu condition scored for a tied pair.

    Attributes
    ----------
    condition : InsertionCondition
    origin : str
        ``"calibration"``, ``"validation"`` (recorded) or ``"variant"``.
    max_difference_m, rms_difference_m : float
        Largest and RMS difference of the two fits' predicted tip deflection over depth [m].
    difference_noise_units : float
        ``rms_difference_m`` over the pooled repeat spread of the deflection.
    noncentrality : float
        Per insertion, all scored streams (``delta1``, module docstring).
    white_noncentrality : float
        The same with the white AR(1) ``n_eff`` noise model instead of the repeats' projection.
    noise : str
        What ``noncentrality`` is measured against: ``"repeats"`` or ``"white n_eff"`` (no repeats).
    stream : str
        The stream carrying most of the difference (largest share of ``S``).
    repeats : int or None
        Insertions of this condition for the apart test to reach alpha with the power asked
        (``None``: the fits do not differ there, or not within ``max_repeats``): the larger of
        ``repeats_held`` and, when an anchor is given (:func:`separating_design`), ``repeats_refit``, so
        that it holds whether the new insertions are held out or fitted.
    repeats_held : int or None
        The count with both fits held at their values (from ``noncentrality``): held-out insertions.
    refit_noncentrality : float or None
        ``delta1`` of the difference left after the other fit's tissue refit, at ``repeats_refit``
        insertions (``None``: no anchor).
    repeats_refit : int or None
        The count with the other fit's tissue fields refitted on the new insertions (fitted ones;
        ``None``: no anchor, or not within ``max_repeats``).
    extrapolated : bool
        Its noise is extrapolated (:func:`is_extrapolated`): the count is not backed by recorded repeats.
    recorded_z, expected_z : float or None
        A recorded condition only: the held-out deviance gain of its recorded mean, the chosen
        candidate against the other (> 0 favours the chosen one), over the design's noise of its ``m``
        insertions, ``2 sqrt(V1 / m)``; and the ``+-sqrt(m) delta1`` it has when one of the two fits is the
        truth.  A calibration condition was fitted by both (its gain is not independent of the fits);
        on a held-out one, ``|recorded_z|`` far below ``expected_z`` says neither fit predicts it as
        the design assumes (the truth is a third form): the design is then optimistic.
    """

    condition: InsertionCondition
    origin: str
    max_difference_m: float
    rms_difference_m: float
    difference_noise_units: float
    noncentrality: float
    white_noncentrality: float
    noise: str
    stream: str
    repeats: int | None
    recorded_z: float | None = None
    expected_z: float | None = None
    repeats_held: int | None = None
    refit_noncentrality: float | None = None
    repeats_refit: int | None = None
    extrapolated: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (SI)."""
        c = self.condition
        return dict(condition=c.name, label=c.label, origin=self.origin, velocity_m_s=c.velocity_m_s,
                    depth_m=c.depth_m, rotation_depths_m=list(c.rotation_depths_m), template=c.template,
                    max_difference_m=self.max_difference_m, rms_difference_m=self.rms_difference_m,
                    difference_noise_units=self.difference_noise_units, noncentrality=self.noncentrality,
                    white_noncentrality=self.white_noncentrality, noise=self.noise, stream=self.stream,
                    repeats=self.repeats, recorded_z=self.recorded_z, expected_z=self.expected_z,
                    repeats_held=self.repeats_held, refit_noncentrality=self.refit_noncentrality,
                    repeats_refit=self.repeats_refit, extrapolated=self.extrapolated)


@dataclass(frozen=True)
class SeparatingDesign:
    """The experiment that would tell a tied pair apart.

    Attributes
    ----------
    chosen, other : str
        The chosen candidate and the one tied with it.
    alpha, power : float
        Level of the apart test and the power asked for.
    best : DesignCondition or None
        The menu condition needing the fewest insertions among those whose noise the recorded repeats
        back, else among the extrapolated ones (``None``: no condition of the menu separates the two fits).
    scored : tuple of DesignCondition
        Every menu condition, best first (those not extrapolated first).
    n_calls : int
        Simulations run.
    message : str
        Conditions that failed to simulate, or why there is no design.
    max_repeats : int
        More insertions than this are not a design (``best`` is then ``None``).
    """

    chosen: str
    other: str
    alpha: float
    power: float
    best: DesignCondition | None
    scored: tuple[DesignCondition, ...] = ()
    n_calls: int = 0
    message: str = ""
    max_repeats: int = 200

    def sentence(self) -> str:
        """One line for the report: the condition, the predicted difference and the repeats."""
        b = self.best
        if b is None:
            return (f"no condition of the menu ({len(self.scored)} tried: velocities, rotation depths, template) "
                    f"tells {self.chosen!r} from {self.other!r} within {self.max_repeats} insertions: their fits "
                    f"differ by less than the repeats' noise resolves there (or the noise is not known)"
                    + (f" ({self.message})" if self.message else ""))
        where = {"variant": "a new condition", "validation": "a held-out condition"}.get(b.origin,
                                                                                    f"a {b.origin} condition")
        if b.refit_noncentrality is not None:
            per = (f"{b.noncentrality:.2g} noise units per insertion in the apart test's direction held out "
                   f"({b.repeats_held if b.repeats_held is not None else 'no number of'} insertions), "
                   f"{b.refit_noncentrality:.2g} once the other fit's tissue fields refit on them when they are "
                   f"fitted ({b.repeats_refit if b.repeats_refit is not None else 'no number of'} insertions)")
        else:
            per = (f"{b.noncentrality:.2g} noise units per insertion in the apart test's direction (both fits held "
                   f"at their values)")
        return (f"to tell {self.chosen!r} from {self.other!r}: {b.repeats} insertions of {b.condition.label} "
                f"({where}): the fits differ there by up to {1e3 * b.max_difference_m:.3f} mm in the deflection "
                f"({b.difference_noise_units:.2g}x the repeat spread RMS), {per}; noise: {b.noise}, most in "
                f"{b.stream}; one-sided alpha {self.alpha:g}, {100 * self.power:.0f} % power if one of the two fits "
                f"is the truth (linearised, normal approximation, the effect parameters held at their estimates, "
                f"the chosen fit not refitted; a truth of a third form is not covered); optimistic: on the "
                f"withheld-effects harness such counts rarely resolved a tie (docs/diagnosis.md), plan for more"
                + (f"; the noise there is extrapolated (no recorded condition of its kind at this velocity): run a "
                   f"pilot of 2-3 insertions to measure it before trusting the count" if b.extrapolated else "")
                + (f"; its {b.origin} insertions show z = {b.recorded_z:.2g} where either fit as the truth gives "
                   f"+-{b.expected_z:.2g}" + (": neither fit predicts it as assumed, the design is optimistic"
                                              if b.origin == "validation" and abs(b.recorded_z) < 0.5 * b.expected_z
                                              else "")
                   if b.recorded_z is not None and b.expected_z else ""))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (SI)."""
        return dict(chosen=self.chosen, other=self.other, alpha=self.alpha, power=self.power,
                    best=self.best.to_dict() if self.best else None, sentence=self.sentence(),
                    scored=[d.to_dict() for d in self.scored], n_calls=self.n_calls, message=self.message,
                    max_repeats=self.max_repeats)


def _grid_for(noise: NoiseModel, stream: str, condition: InsertionCondition,
              grids: Mapping[tuple[str, str], NDArray]) -> NDArray | None:
    g = grids.get((stream, condition.name))
    if g is not None:
        return g
    g = noise.grids.get(stream)
    return None if g is None else g[g <= condition.depth_m + 1e-12]


def _repeat_matrix(noise: NoiseModel, condition: InsertionCondition, order: Sequence[str],
                   grids: Mapping[str, NDArray]) -> NDArray | None:
    """``D`` with ``|D x|^2 = V1`` for the stacked difference ``x`` (streams in ``order``): the recorded
    repeats' weighted deviations on the design grid (constant beyond their own range), of the conditions
    of the same kind (else all), over ``sqrt(dof)``; None without repeats."""
    w = noise.weights
    same = [r for r in noise.recorded if _kind(r.condition) == _kind(condition)] or list(noise.recorded)
    rows, dof = [], 0
    for r in same:
        if r.n_repeats < 2 or not any(s_ in r.streams for s_ in order):
            continue
        rows.append(np.hstack([w[s_] * np.array([np.interp(grids[s_], r.streams[s_][0], row)
                                                 for row in r.streams[s_][1]])
                               if s_ in r.streams else np.zeros((r.n_repeats, grids[s_].size)) for s_ in order]))
        dof += r.n_repeats - 1
    return np.vstack(rows) / math.sqrt(dof) if dof else None


def _white_sd(noise: NoiseModel, order: Sequence[str], grids: Mapping[str, NDArray]) -> NDArray:
    """Per stacked point, the white model's sd of its weighted residual, ``w sigma / sqrt(n_eff / n)``."""
    w = noise.weights
    return np.concatenate([np.full(grids[s_].size, w[s_] * noise.sigma.get(s_, 0.0)
                                   / math.sqrt(max(noise.neff_ratio.get(s_, 1.0), 1e-12))) for s_ in order])


def _score(noise: NoiseModel, condition: InsertionCondition, diff: Mapping[str, NDArray],
           grids: Mapping[str, NDArray]) -> tuple[tuple[float, float, str, str, float], NDArray]:
    """((delta1, white delta1, noise used, stream of the largest share, V1), D) of one condition's differences:
    the score and the noise matrix ``D`` it used (``|D x|^2 = V1``), which the refit count reuses."""
    w = noise.weights
    order = list(diff)
    parts = {s_: w[s_] * float(diff[s_] @ diff[s_]) for s_ in order}
    s_tot = sum(parts.values())
    top = max(parts, key=parts.get) if parts else DEFLECTION
    sd = _white_sd(noise, order, grids)
    d_rep = _repeat_matrix(noise, condition, order, grids)
    if not s_tot > 0:
        return (0.0, 0.0, "repeats", top, 0.0), (d_rep if d_rep is not None else np.diag(sd))
    x = np.concatenate([diff[s_] for s_ in order])
    v_white = float(np.sum((sd * x) ** 2))
    white = s_tot / (2.0 * math.sqrt(v_white)) if v_white > 0 else math.inf
    if d_rep is not None:
        v1 = float(np.sum((d_rep @ x) ** 2))
        if v1 > 0:
            return (s_tot / (2.0 * math.sqrt(v1)), white, "repeats", top, v1), d_rep
    return (white, white, "white n_eff", top, v_white), np.diag(sd)


def anchor_matrix(noise: NoiseModel, jacobians: Sequence[tuple[int, Mapping[str, NDArray]]]) -> NDArray:
    """The calibration insertions' hold on a refit of the tissue fields, ``sum_c m_c sum_s wL_s J_cs' J_cs``.

    ``jacobians``: per calibration condition its repeats ``m_c`` and stream -> (n, p) sensitivities of the
    prediction to the free tissue fields (log); ``wL_s = (n_eff,s / n_s) / sigma_s^2``, the likelihood's
    weight of a point (the refit's).

    Parameters
    ----------
    noise : NoiseModel
        The dataset's noise (its ``sigma`` and effective sample-size ratios per stream).
    jacobians : sequence of (int, mapping)
        Per calibration condition: its repeats and stream -> (n, p) sensitivity matrix.

    Returns
    -------
    ndarray, shape (p, p)
        The information matrix of the calibration insertions on the tissue fields.

    Raises
    ------
    ValueError
        When no stream of any condition has a known spread.
    """
    out = None
    for m_c, js in jacobians:
        for s_, j in js.items():
            sg = noise.sigma.get(s_, 0.0)
            if s_ not in noise.weights or not sg > 0:
                continue
            j = np.asarray(j, float)
            a = m_c * noise.neff_ratio.get(s_, 1.0) / sg ** 2 * (j.T @ j)
            out = a if out is None else out + a
    if out is None:
        raise ValueError("anchor_matrix: no calibration sensitivities of a scored stream")
    return out


def _refit_repeats(x0: NDArray, jn: NDArray, wl: NDArray, anchor: NDArray, dmat: NDArray, wvec: NDArray,
                   z: float, max_repeats: int) -> tuple[int | None, float]:
    """Smallest ``N`` with ``sqrt(N) delta1(N) >= z`` when the other fit's tissue fields refit on the ``N``
    new insertions (linearised, anchored by the calibration: ``(anchor + N J'WJ) dtheta = N J'W x0``), and
    ``delta1`` of the difference left at that ``N`` (at ``max_repeats`` when none reaches it)."""
    jw = jn.T * wl
    b, g = jw @ jn, jw @ x0
    d1 = 0.0
    for n in range(2, max_repeats + 1):
        dth = np.linalg.lstsq(anchor + n * b, n * g, rcond=None)[0]
        x = x0 - jn @ dth
        v = float(np.sum((dmat @ x) ** 2))
        d1 = float(x @ (wvec * x)) / (2.0 * math.sqrt(v)) if v > 0 else 0.0
        if math.sqrt(n) * d1 >= z:
            return n, d1
    return None, d1


def _recorded_gain(noise: NoiseModel, condition: InsertionCondition, chosen: Any, other: Any
                   ) -> tuple[float | None, int]:
    """The held-out deviance gain ``sum w (|r_other|^2 - |r_chosen|^2)`` of the recorded mean of ``condition``
    (the candidates' stored predictions and residuals) and its number of insertions (``None``, 0: not recorded)."""
    nm = condition.name
    rec = next((r for r in noise.recorded if r.condition.name == nm), None)
    if rec is None or rec.deflection_m is None:
        return None, 0
    pc, po = getattr(chosen, "predictions", {}).get(nm), getattr(other, "predictions", {}).get(nm)
    if pc is None or po is None:
        return None, 0
    gain = noise.weights[DEFLECTION] * float(np.sum((rec.deflection_m - po) ** 2)
                                             - np.sum((rec.deflection_m - pc) ** 2))
    for s_ in noise.streams:
        if s_ == DEFLECTION or s_ not in rec.streams:
            continue
        rc, ro = chosen.stream_residuals.get((s_, nm)), other.stream_residuals.get((s_, nm))
        if rc is None or ro is None:
            return None, 0
        gain += noise.weights[s_] * float(ro @ ro - rc @ rc)
    return gain, rec.n_repeats


def _tissue_jacobian(model: ExtendedModel, c: Any, spec: ModelSpec, cond: InsertionCondition,
                     g: Mapping[str, NDArray], p0: Mapping[str, NDArray]) -> NDArray:
    """Stacked (streams in ``g``'s order) sensitivities of ``c``'s predictions of ``cond`` to its free tissue
    fields in log, forward differences at the refit's step
    (:func:`~needle_id.diagnose.model_adapter.prediction_jacobian`)."""
    x = np.array([math.log(c.values[f]) for f in spec.free])
    cols = []
    for i in range(x.size):
        h = 1e-3 * max(1.0, abs(x[i]))
        xi = x.copy()
        xi[i] += h
        vals = [math.exp(v) for v in xi]
        parts = []
        for s_, gg in g.items():
            p = (model.predict(vals, c.values, cond, gg) if s_ == DEFLECTION
                 else model.predict_stream(vals, c.values, cond, s_, gg))
            col = (p - p0[s_]) / h
            if s_ == "depth_error_m":
                col = col - float(np.mean(col))
            parts.append(col)
        cols.append(np.concatenate(parts))
    return np.column_stack(cols)


def separating_design(spec: ModelSpec, effects: Mapping[str, Effect], chosen: CandidateResult,
                      other: CandidateResult,
                      noise: NoiseModel, menu: Sequence[tuple[InsertionCondition, str]], *, alpha: float = 0.01,
                      power: float = 0.8, grids: Mapping[tuple[str, str], NDArray] | None = None,
                      max_repeats: int = 200, models: dict[str, ExtendedModel] | None = None,
                      anchor: NDArray | None = None) -> SeparatingDesign:
    """Score every menu condition for telling two fitted candidates apart (module docstring).

    Parameters
    ----------
    spec : ModelSpec
        The base model both candidates extend.
    effects : mapping
        Effect name -> Effect, for every effect of ``chosen`` and ``other``.
    chosen, other : CandidateResult
        The two fits (their ``effects`` and fitted ``values``).
    noise : NoiseModel
        The repeat noise (:func:`noise_model`).
    menu : sequence of (InsertionCondition, str)
        Conditions and their origin (:func:`design_menu`).
    alpha, power : float
        Level of the apart test and the power asked for.
    grids : mapping, optional
        (stream, condition name) -> grid of a recorded condition (default: the noise model's grid,
        cut at the condition's depth).
    max_repeats : int
        The best condition needing more insertions than this is no design (``best`` None).
    models : dict, optional
        candidate name -> its ExtendedModel, shared between calls (the chosen candidate's
        simulations of the menu are then reused for its every tied pair); filled in as needed.
    anchor : ndarray, optional
        :func:`anchor_matrix` of the calibration insertions.  Given, ``repeats_refit`` lets the wrong
        fit answer the new insertions: its free tissue fields refit on them (linearised, with the
        chosen fit's sensitivities on the menu condition, one more simulation per field and
        condition; the effects' own parameters are held), anchored by the calibration insertions,
        and only the difference left counts; ``repeats`` is then the larger of it and ``repeats_held``.

    Never raises for a condition that fails to simulate (a ValueError such as needle-id's ParameterError or
    ProfileError, an ArithmeticError, a NeedleIdError): it is left out and named in ``message``; any other
    exception (a programming error) propagates.
    """
    grids = dict(grids or {})
    recorded = [r.condition for r in noise.recorded]     # with >= 2 repeats (none: no count is backed)
    shared = {} if models is None else models
    models_ = [(shared.setdefault(c.name, ExtendedModel(spec, [effects[n] for n in c.effects])), c)
               for c in (chosen, other)]
    calls0 = sum(m.n_calls for m, _ in models_)
    failed: list[str] = []
    scored: list[DesignCondition] = []
    sig_d = noise.sigma.get(DEFLECTION, 0.0)
    for cond, origin in menu:
        g = {s_: _grid_for(noise, s_, cond, grids) for s_ in noise.streams}
        g = {s_: v for s_, v in g.items() if v is not None and v.size >= 2}
        if DEFLECTION not in g:
            continue
        try:
            pred = []
            for model, c in models_:
                vals = [c.values[f] for f in spec.free]
                p = {DEFLECTION: model.predict(vals, c.values, cond, g[DEFLECTION])}
                for s_ in g:
                    if s_ != DEFLECTION:
                        p[s_] = model.predict_stream(vals, c.values, cond, s_, g[s_])
                pred.append(p)
        except _SIMULATION_FAILURES as exc:  # one condition the simulator refuses: the others still count
            failed.append(f"{cond.name}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            continue
        diff = {s_: np.asarray(pred[0][s_] - pred[1][s_], float) for s_ in g}
        if "depth_error_m" in diff:   # the tracker's depth offset is a nuisance of every fit
            diff["depth_error_m"] = diff["depth_error_m"] - float(np.mean(diff["depth_error_m"]))
        jn = None
        if anchor is not None and any(float(v @ v) > 0 for v in diff.values()):
            try:
                jn = _tissue_jacobian(models_[0][0], chosen, spec, cond, g, pred[0])
            except _SIMULATION_FAILURES as exc:  # the held score still stands
                failed.append(f"{cond.name} (sensitivities): {type(exc).__name__}")
        dd = diff[DEFLECTION]
        (d1, white, how, top, v1), dmat = _score(noise, cond, diff, g)
        rms_d = float(np.sqrt(np.mean(dd ** 2)))
        n_held = repeats_needed(d1, alpha, power)
        if n_held is not None and n_held > max_repeats:
            n_held = None                          # not within max_repeats
        n_refit, d1_refit = None, None
        if jn is not None:
            order = list(diff)
            x0 = np.concatenate([diff[s_] for s_ in order])
            wl = np.concatenate([np.full(g[s_].size, noise.neff_ratio.get(s_, 1.0) / noise.sigma[s_] ** 2
                                         if noise.sigma.get(s_, 0.0) > 0 else 0.0) for s_ in order])
            wvec = np.concatenate([np.full(g[s_].size, noise.weights[s_]) for s_ in order])
            z = stats.norm.isf(alpha) + stats.norm.ppf(power)
            n_refit, d1_refit = _refit_repeats(x0, jn, wl, anchor, dmat, wvec, z, max_repeats)
        # the count holds whether the new insertions are held out (nothing refits) or fitted (the refit count)
        n_req = n_held if jn is None else (None if n_refit is None or n_held is None else max(n_held, n_refit))
        g_rec, m_rec = _recorded_gain(noise, cond, chosen, other) if origin != "variant" else (None, 0)
        z_rec = g_rec / (2.0 * math.sqrt(v1 / m_rec)) if g_rec is not None and m_rec and v1 > 0 else None
        scored.append(DesignCondition(condition=cond, origin=origin, max_difference_m=float(np.max(np.abs(dd))),
                                      rms_difference_m=rms_d,
                                      difference_noise_units=rms_d / sig_d if sig_d > 0 else float("nan"),
                                      noncentrality=d1, white_noncentrality=white, noise=how, stream=top,
                                      repeats=n_req, recorded_z=z_rec,
                                      expected_z=math.sqrt(m_rec) * d1 if z_rec is not None else None,
                                      repeats_held=n_held, refit_noncentrality=d1_refit, repeats_refit=n_refit,
                                      extrapolated=is_extrapolated(cond, recorded)))
    # a condition whose noise the recorded repeats back before any extrapolated one (its count is not backed)
    scored.sort(key=lambda d: (d.repeats is None, d.extrapolated, d.repeats or 0, -d.noncentrality))
    best = scored[0] if scored and scored[0].repeats is not None and scored[0].repeats <= max_repeats else None
    msg = ("condition(s) not simulated: " + "; ".join(failed)) if failed else ""
    return SeparatingDesign(chosen=chosen.name, other=other.name, alpha=alpha, power=power, best=best,
                            scored=tuple(scored), n_calls=sum(m.n_calls for m, _ in models_) - calls0, message=msg,
                            max_repeats=max_repeats)
