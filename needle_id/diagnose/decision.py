"""When a candidate explains the gap: the acceptance rule of the attribution.

A nested candidate ``c`` is compared with its reference ``ref`` (the base model, or the
best single for a forward-selection pair) by two independent pieces of evidence, each
measured against the repeat-to-repeat noise in the candidate's own direction
(:mod:`~needle_id.diagnose.replicate`; docs/diagnosis.md, section 3, "Decision rule"):

- *calibration*: the Hotelling test of the refit's gain on the calibration insertions
  (:func:`~needle_id.diagnose.replicate.replicate_test`);
- *held out*: the one-sided test that the candidate's predictions of the held-out
  conditions are better than the reference's (:func:`~needle_id.diagnose.replicate.heldout_test`;
  the prediction change is a function of the calibration insertions only; its variance holds
  the held-out repeats' noise and the reference's own prediction error, the calibration
  repeats carried through the reference refit's Jacobian; without that Jacobian the reference
  is taken as exact, the test is liberal and a caveat says so).

Their p-values are combined by Fisher's method; the candidate explains when the combined
``p < alpha``, it closes at least ``min_gap_fraction`` of the held-out gap beyond the noise
(in one stream), the joint held-out misfit does not grow and no parameter is held at a
bound other than its null.  A candidate that rescales an upstream-identified sub-model
(``Effect.upstream``: ``insertion_friction`` scales the friction stage's levels) must also
differ from its null beyond the *combined* uncertainty, its own and the upstream stage's
(:class:`UpstreamCheck`): within it, the candidate measures the upstream stage's error, not
an unmodelled effect.  Every condition is necessary, so the rule stays a test of level
``alpha`` (an intersection-union test).  The known-variance likelihood-ratio test and its
AIC/BIC (white noise with AR(1) ``n_eff`` residuals, the repeat spread taken as known) are still reported
(``lr_p``, ``delta_aic_known_variance``, ``delta_bic_known_variance``) but no longer decide:
on smooth per-insertion scatter they are over-confident by an order of magnitude in a smooth
candidate's direction.  ``delta_aic`` / ``delta_bic`` are taken from the calibration statistic
of the rule, ``T^2`` (the likelihood-ratio statistic with the noise measured by the repeats),
with ``log`` of the number of calibration insertions in BIC.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

from scipy import stats

from .joint import _Joint, _joint_loglik, _stream_gap, heldout_gap, joint_gap, joint_score
from .replicate import combined_p

if TYPE_CHECKING:
    from .attribution import CandidateResult

__all__ = ["compare", "UpstreamCheck"]


@dataclass(frozen=True)
class UpstreamCheck:
    """A fitted rescale of an upstream stage's value against that stage's uncertainty.

    Attributes
    ----------
    parameter : str
        The candidate's scale parameter.
    stage : str
        The upstream stage whose value it rescales.
    value, null : float
        Fitted value and null (the upstream stage's value, in the parameter's units).
    own_sd : float or None
        The candidate's own standard deviation of ``value`` (its interval's, ``None``: not known).
    upstream_sd : float or None
        The upstream stage's standard deviation of the null in the parameter's units
        (``None``: not known; the null is then taken as exact and a caveat says so).
    source : str
        What ``upstream_sd`` contains, or why it is not known.
    """

    parameter: str
    stage: str
    value: float
    null: float
    own_sd: float | None
    upstream_sd: float | None
    source: str = ""

    @property
    def sd(self) -> float | None:
        """Combined sd ``sqrt(own^2 + upstream^2)`` (``None`` without either: an unknown own sd is not 0)."""
        if self.upstream_sd is None or self.own_sd is None or not math.isfinite(self.own_sd):
            return None
        return math.hypot(self.own_sd, self.upstream_sd)

    @property
    def p(self) -> float | None:
        """Two-sided p of ``value == null`` with the combined sd (``None`` without the upstream sd)."""
        sd = self.sd
        if sd is None:
            return None
        if sd <= 0:
            return 0.0 if self.value != self.null else 1.0
        return float(2 * stats.norm.sf(abs(self.value - self.null) / sd))


def _stream_fractions(c: CandidateResult, ref: CandidateResult, floors: Mapping[str, tuple[float, int]],
                      joint: _Joint | None) -> dict[str, tuple[float, float]]:
    """Per stream the held-out gap beyond the noise of ``ref`` and ``c`` in noise units (empty: deflection only)."""
    per_stream: dict[str, tuple[float, float]] = {}
    if joint and joint.floors:
        g0, g1 = heldout_gap(ref, floors), heldout_gap(c, floors)
        per_stream["deflection"] = (g0 / joint.phi["deflection"], g1 / joint.phi["deflection"])
        for s_ in joint.streams:
            per_stream[s_] = (_stream_gap(ref, s_, joint.floors[s_]) / joint.phi[s_],
                              _stream_gap(c, s_, joint.floors[s_]) / joint.phi[s_])
    return per_stream


def compare(c: CandidateResult, ref: CandidateResult, n_eff: float, floors: Mapping[str, tuple[float, int]],
            min_gap_fraction: float, alpha: float, held: tuple[str, ...] | None = None,
            joint: _Joint | None = None,
            replicate: Callable[[CandidateResult, CandidateResult, int], Any] | None = None,
            heldout: Callable[[CandidateResult, CandidateResult], Any] | None = None,
            n_units: int | None = None, upstream: Sequence[UpstreamCheck] = ()) -> dict:
    """Statistics of candidate ``c`` against ``ref`` and whether it explains the gap (``significant``).

    ``replicate(c, ref, q)`` and ``heldout(c, ref)`` give the two repeat-based tests (or None);
    without either, the known-variance likelihood-ratio p stands in for the calibration part.
    ``n_units``: number of calibration insertions (BIC of the repeat-based statistic).
    ``upstream``: the rescales of upstream-identified values that ``c`` adds to ``ref``; each must
    differ from its null beyond the combined uncertainty (:class:`UpstreamCheck`).
    """
    ll, ll0 = _joint_loglik(c, n_eff, joint), _joint_loglik(ref, n_eff, joint)
    n_tot = n_eff + (sum(joint.neff.values()) if joint else 0.0)
    dk = c.k - ref.k
    df = max(dk, 1)
    lr = max(2 * (ll - ll0), 0.0)
    p_known = float(stats.chi2.sf(lr, df))
    rt = replicate(c, ref, df) if replicate is not None else None
    ht = heldout(c, ref) if heldout is not None else None
    p_cal = rt.p if rt is not None else p_known
    p_ho = ht.p if ht is not None else None
    p = combined_p(p_cal, p_ho)
    p = 1.0 if p is None else p
    # the calibration evidence in repeat units: T^2 is the likelihood-ratio statistic with the noise of the
    # candidate's direction measured by the repeats (each insertion one observation of it)
    lr_rep = rt.t2 if rt is not None else lr
    n_bic = n_units if (rt is not None and n_units) else n_tot
    red = ref.heldout_rmse_m - c.heldout_rmse_m
    gap_ref, gap_c = joint_gap(ref, floors, joint), joint_gap(c, floors, joint)
    closed = (gap_ref - gap_c) / gap_ref if gap_ref > 0 else 0.0
    per_stream = _stream_fractions(c, ref, floors, joint)
    reasons = []
    joint_closed, where = closed, ""
    if per_stream:
        # each stream is its own evidence: an effect explains when it closes enough of the gap in the stream(s)
        # it acts on, counted in the streams that carry the gap (at least half the largest stream's): closing
        # 31 % of a 0.8-noise-unit Fy gap beside 3.8 in the deflection and 4.5 in Mz (an out-of-catalogue
        # collet slip) is not an explanation of the gap
        top_gap = max((a for a, _ in per_stream.values()), default=0.0)
        fr = {k: (a - b) / a for k, (a, b) in per_stream.items() if a > 0 and a >= 0.5 * top_gap}
        if fr:
            where = max(fr, key=fr.get)
            closed = fr[where]
        # the held-out misfit over all streams (RMSE in noise units) must not grow; the gap beyond the noise is
        # thresholded condition by condition, so at a fraction of a noise unit it "grows" from 0 by noise alone
        if joint_score(c, floors, joint) > joint_score(ref, floors, joint):
            reasons.append("the joint held-out misfit grows")
    if gap_ref <= 0:
        reasons.append("no held-out gap beyond the noise floor to explain")
    if p >= alpha:
        parts = [f"calibration repeats {p_cal:.2g}" + ("" if rt is not None else " (known variance)")]
        if p_ho is not None:
            parts.append(f"held out {p_ho:.2g}")
        reasons.append(f"p = {p:.2g} >= {alpha} ({', '.join(parts)})")
    if closed < min_gap_fraction:
        reasons.append(f"closes {100 * closed:.0f} % of the held-out gap{' in ' + where if where else ''} "
                       f"(< {100 * min_gap_fraction:.0f} %)")
    held = c.at_bounds if held is None else held
    if held:
        reasons.append(f"{', '.join(held)} at a bound")
    up_notes = []
    for u in upstream:
        if u.upstream_sd is not None and (u.own_sd is None or not math.isfinite(u.own_sd)):
            # a rescale whose own uncertainty is unknown cannot be told from the upstream stage's error
            reasons.append(f"{u.parameter} = {u.value:.3g} has no finite own uncertainty to test against the "
                           f"{u.stage} stage's")
        elif u.p is None:
            up_notes.append(f"{c.name}: {u.parameter} is tested against the {u.stage} stage's value as if it were "
                            f"exact: {u.source}")
        elif u.p >= alpha:
            reasons.append(f"{u.parameter} = {u.value:.3g} is within the {u.stage} stage's uncertainty ({u.null:g} "
                           f"+- {u.upstream_sd:.2g} upstream, +- {u.own_sd or 0.0:.2g} own: p = {u.p:.2g} >= {alpha})")
    caveat = ""
    if not reasons and rt is None:
        caveat = (f"{c.name}: the calibration evidence is the known-variance likelihood-ratio test "
                  f"(p = {p_known:.2g}): too few repeats for the replicate test")
    elif not reasons and rt.p >= alpha:
        caveat = (f"{c.name}: accepted on the held-out evidence (p = {p_ho:.2g}); the calibration "
                  f"repeats alone do not back it (replicate test p = {rt.p:.2g})")
    if not reasons and ht is not None and getattr(ht, "reference_variance", 0.0) is None:
        note = (f"{c.name}: the held-out test takes {ref.name}'s prediction as exact (its Jacobian is not "
                f"available): liberal (docs/diagnosis.md, section 3)")
        caveat = f"{caveat}; {note}" if caveat else note
    if not reasons and up_notes:
        caveat = "; ".join([caveat, *up_notes] if caveat else up_notes)
    return dict(reference=ref.name, delta_aic=2 * dk - lr_rep, delta_bic=dk * math.log(n_bic) - lr_rep,
                delta_aic_known_variance=2 * dk - lr, delta_bic_known_variance=dk * math.log(n_tot) - lr,
                lr_stat=lr, lr_df=df, lr_p=p_known,
                replicate_t2=rt.t2 if rt else None, replicate_dof=rt.dof if rt else None,
                replicate_p=rt.p if rt else None, heldout_t=ht.t if ht else None,
                heldout_dof=ht.dof if ht else None, heldout_p=p_ho, p=p, caveat=caveat,
                heldout_variance=ht.variance if ht else None,
                heldout_reference_variance=getattr(ht, "reference_variance", None) if ht else None,
                heldout_reduction_m=red, gap_closed=closed, significant=not reasons,
                reason="; ".join(reasons) if reasons else "significant", gap_ref=gap_ref, gap=gap_c,
                joint_gap_closed=joint_closed, closed_stream=where,
                score_reduction=joint_score(ref, floors, joint) - joint_score(c, floors, joint),
                stream_gaps=per_stream, upstream_p=max((u.p for u in upstream if u.p is not None), default=None),
                upstream=[dict(parameter=u.parameter, stage=u.stage, value=u.value, null=u.null, own_sd=u.own_sd,
                               upstream_sd=u.upstream_sd, sd=u.sd, p=u.p, source=u.source) for u in upstream])
