"""Significance of a nested candidate against the repeat-to-repeat noise in its own direction.

The likelihood-ratio statistic of the joint score (:mod:`needle_id.diagnose.joint`) takes
each stream's noise as white with a known variance (the pooled repeat spread) and AR(1)
``n_eff`` independent residuals.  The noise of a mean over repeats is not white along
depth: the per-insertion scatter of the tissue (and of the friction) bends a whole curve
smoothly, and a smooth candidate's change of the predictions lies exactly in that smooth
subspace.  There the lag-1 AR(1) ``n_eff`` (set by the white tracking and sensor noise)
over-counts the independent information many times, and the variance is estimated from a
few repeats, not known (docs/diagnosis.md, section 3, "Replicate test").

This test needs neither: with ``r0`` the reference model's calibration residuals and
``u = r0 - r1`` the change of the predictions by the nested candidate (refitted), the gain
``S = sum w r0 . u`` (``= Delta D`` at the least-squares optimum) is compared with its
noise estimated from the repeats themselves, condition by condition: each repeat's
deviation from its condition's mean, ``d_i``, projected on ``u`` (all streams of one
insertion together, they share the insertion's tissue), gives
``V = sum_c sum_i (sum w u . d_i)^2 / (m_c (m_c - 1))`` with ``nu = sum_c (m_c - 1)``
degrees of freedom.  ``T^2 = S^2 / V``; its p-value is Hotelling's:
``T^2 (nu - q + 1) / (nu q) ~ F(q, nu - q + 1)`` for ``q`` added parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from ..errors import ParameterError

__all__ = ["Block", "ReplicateTest", "HeldoutTest", "replicate_test", "heldout_test", "combined_p",
           "candidate_blocks"]


@dataclass(frozen=True, eq=False)
class Block:
    """One stream of one calibration condition.

    Attributes
    ----------
    weight : float
        Weight of a squared residual in the deviance (``(n_eff,s / n_s) / sigma_s^2``).
    r0 : ndarray
        Residuals of the reference model (mean over repeats minus prediction), shape (n,).
    u : ndarray
        Change of the prediction by the candidate, ``r0 - r1``, shape (n,).
    deviations : ndarray
        Every repeat minus the mean over repeats, shape (m, n), rows in the insertion order of the condition.
    jacobian : ndarray or None
        The reference's sensitivity of this prediction to its free parameters, shape (n, p) (the
        same parameters, in the same order, in every block); None: not known.  Used by
        :func:`heldout_test` for the reference's own prediction error.
    """

    weight: float
    r0: ArrayLike
    u: ArrayLike
    deviations: ArrayLike
    jacobian: ArrayLike | None = None


@dataclass(frozen=True)
class ReplicateTest:
    """Result of :func:`replicate_test`: gain ``S``, its repeat variance ``V``, ``T^2``, dof and p-value."""

    gain: float
    variance: float
    t2: float
    dof: float
    df: int
    p: float


def replicate_test(conditions: Sequence[Sequence[Block]], df: int) -> ReplicateTest | None:
    """Hotelling test of the gain of a nested candidate against the repeats' own noise.

    Parameters
    ----------
    conditions : sequence of sequence of Block
        Per calibration condition, its streams (the same repeats in the same order).
    df : int
        Number of added parameters ``q``.

    Returns
    -------
    ReplicateTest or None
        None when the repeats give no degrees of freedom (fewer than ``q + 1`` in all), when
        the repeats of a condition disagree in count between streams, or when ``V = 0``.
    """
    if df < 1:
        raise ParameterError(f"replicate test: df must be >= 1, got {df}")
    gain, var, den, nu_sum = 0.0, 0.0, 0.0, 0
    for blocks in conditions:
        g, _, proj = _projections(blocks)
        if proj is None and blocks:
            return None
        gain += g
        if proj is None or proj.size < 2:
            continue
        m = proj.size
        v = float(proj @ proj) / (m * (m - 1))
        var += v
        den += v * v / (m - 1)
        nu_sum += m - 1
    if nu_sum < df + 1 or not var > 0:
        return None
    # V sums per-condition variances of different sizes (the candidate's change differs between
    # conditions): Welch-Satterthwaite degrees of freedom, as in heldout_test; sum(m_c - 1) would
    # over-count them and reject too often (7 % at 5 % on pure noise, 4.6 % with these)
    nu = min(float(nu_sum), var * var / den)
    if nu < df:
        return None
    t2 = gain * gain / var if gain > 0 else 0.0
    f = t2 * (nu - df + 1) / (nu * df)
    p = float(stats.f.sf(f, df, nu - df + 1)) if gain > 0 else 1.0
    return ReplicateTest(gain=gain, variance=var, t2=t2, dof=nu, df=df, p=p if math.isfinite(p) else 1.0)


@dataclass(frozen=True)
class HeldoutTest:
    """Result of :func:`heldout_test`: held-out deviance gain ``D``, its repeat variance, ``t``, dof, p.

    ``reference_variance``: the part of ``variance`` from the reference's own prediction error
    (the calibration repeats carried through the reference refit's Jacobian); None when the
    Jacobian was not available and the test took the reference's prediction as exact (liberal).
    """

    gain: float
    variance: float
    t: float
    dof: float
    p: float
    reference_variance: float | None = None


def _projections(blocks: Sequence[Block]) -> tuple[float, float, np.ndarray | None]:
    """``(sum w r0.u, sum w u.u, per-repeat sum w u.d_i)`` of one condition's streams (None: counts differ)."""
    g, uu, proj = 0.0, 0.0, None
    for b in blocks:
        r0, u = np.asarray(b.r0, float), np.asarray(b.u, float)
        d = np.atleast_2d(np.asarray(b.deviations, float))
        if r0.shape != u.shape or d.shape[-1] != u.size:
            raise ParameterError(f"replicate test: residuals {r0.shape}, change {u.shape} and repeats "
                                 f"{d.shape} differ in length")
        g += b.weight * float(r0 @ u)
        uu += b.weight * float(u @ u)
        p_ = b.weight * (d @ u)
        if proj is not None and proj.shape != p_.shape:
            return g, uu, None
        proj = p_ if proj is None else proj + p_
    return g, uu, proj


def _reference_parts(conditions: Sequence[Sequence[Block]], calibration: Sequence[Sequence[Block]]
                     ) -> tuple[list[float], list[int]] | None:
    """Per calibration condition ``4 sum_i (g' A^-1 sum w J' d_i)^2 / (m (m - 1))`` and ``m - 1``.

    None when a block has no Jacobian."""
    blocks_h = [b for bl in conditions for b in bl]
    blocks_c = [b for bl in calibration for b in bl]
    if not blocks_h or not blocks_c or any(b.jacobian is None for b in blocks_h + blocks_c):
        return None
    jac = {id(b): np.atleast_2d(np.asarray(b.jacobian, float)) for b in blocks_h + blocks_c}
    npar = {j.shape[1] for j in jac.values()}
    if len(npar) != 1:
        raise ParameterError(f"held-out test: the reference's Jacobians differ in their parameters {sorted(npar)}")
    for b in blocks_h + blocks_c:
        if jac[id(b)].shape[0] != np.asarray(b.u).size:
            raise ParameterError(f"held-out test: Jacobian {jac[id(b)].shape} and change {np.shape(b.u)} differ "
                                 f"in length")
    # the reference refit's linearised response to its calibration noise: delta = A^-1 sum w J' e_cal, with
    # A = sum w J'J over the calibration blocks; the held-out gain moves by -2 g'delta, g = sum w J_ho' u
    a = sum(b.weight * jac[id(b)].T @ jac[id(b)] for b in blocks_c)
    g = sum(b.weight * jac[id(b)].T @ np.asarray(b.u, float) for b in blocks_h)
    # a flat direction of the reference (a parameter its data do not move) carries no noise: pseudo-inverse
    v = np.linalg.pinv(a, rcond=1e-10) @ g
    parts, dofs = [], []
    for bl in calibration:
        proj = None
        for b in bl:
            d = np.atleast_2d(np.asarray(b.deviations, float))
            p_ = b.weight * (d @ (jac[id(b)] @ v))
            if proj is not None and proj.shape != p_.shape:
                return None
            proj = p_ if proj is None else proj + p_
        if proj is None or proj.size < 2:
            continue
        m = proj.size
        parts.append(4.0 * float(proj @ proj) / (m * (m - 1)))
        dofs.append(m - 1)
    return parts, dofs


def heldout_test(conditions: Sequence[Sequence[Block]],
                 calibration: Sequence[Sequence[Block]] | None = None) -> HeldoutTest | None:
    """One-sided test that a candidate predicts the held-out conditions better than its reference.

    The held-out deviance gain ``D = sum w (|r0|^2 - |r1|^2) = sum w (2 r0.u - u.u)`` (``u = r0 - r1``,
    the candidate's change of the held-out prediction, a function of the calibration insertions
    only) has two noises.  The held-out means' own, ``2 sum w u.e``: its variance is estimated
    from the held-out repeats as in :func:`replicate_test`,
    ``4 sum_c sum_i (sum w u.d_i)^2 / (m_c (m_c - 1))``.  And the reference's prediction error:
    its held-out prediction carries the calibration noise through its own refit of its free
    parameters (K_s, C_s; a pair's reference, the best single, its effect parameters too),
    ``r0 = e - J_ho delta`` with ``delta = A^-1 sum_cal w J_cal' e_cal``, ``A = sum_cal w J_cal' J_cal``,
    so ``D`` moves by ``-2 g' delta``, ``g = sum_ho w J_ho' u``, with the variance
    ``4 g' Cov(delta) g``, ``Cov(delta)`` from the calibration repeats' deviations as in
    :func:`replicate_test`: ``4 sum_c sum_i (g' A^-1 sum w J_c' d_i)^2 / (m_c (m_c - 1))``.  Without it
    a candidate whose refit happens to correct the reference's calibration error "predicts better"
    under the null: the test was liberal, the more the more repeat dof it has (2.3 / 3.0 / 3.4 %
    at 1 % on the pure-noise model of tests/test_diagnose_replicate.py at 3 / 4 / 5 repeats;
    docs/diagnosis.md, section 3).  Degrees of freedom: Satterthwaite's over all parts.  Null
    hypothesis: the candidate does not predict better (``E[D] <= 0``); ``t = D / sqrt(Var D)``
    against Student's t.

    Parameters
    ----------
    conditions : sequence of sequence of Block
        Per held-out condition its streams, weighted as the held-out score.
    calibration : sequence of sequence of Block, optional
        Per calibration condition its streams, weighted as the reference refit (only the weights,
        ``deviations`` and ``jacobian`` are used).  The reference-error part needs a ``jacobian`` in
        every block of both; without (``calibration`` None, or a Jacobian missing) the reference's
        held-out prediction is taken as exact, ``reference_variance`` is None and the test is liberal.

    Returns None when no held-out condition has two repeats or the variance is 0.
    """
    gain, parts, dofs = 0.0, [], []
    for blocks in conditions:
        g, uu, proj = _projections(blocks)
        if proj is None and blocks:
            return None
        if proj is None or proj.size < 2:
            continue
        m = proj.size
        gain += 2.0 * g - uu
        parts.append(4.0 * float(proj @ proj) / (m * (m - 1)))
        dofs.append(m - 1)
    if not parts:
        return None
    ref = _reference_parts(conditions, calibration) if calibration is not None else None
    ref_var = None
    if ref is not None:
        ref_var = float(sum(ref[0]))
        parts, dofs = parts + ref[0], dofs + ref[1]
    var = float(sum(parts))
    if not var > 0:
        return None
    nu = var * var / sum(v * v / d for v, d in zip(parts, dofs) if v > 0)
    t = gain / math.sqrt(var)
    p = float(stats.t.sf(t, nu))
    return HeldoutTest(gain=gain, variance=var, t=t, dof=nu, p=p if math.isfinite(p) else 1.0,
                       reference_variance=ref_var)


def combined_p(*ps: float | None) -> float | None:
    """Fisher's combination of independent p-values (``None`` entries skipped; None if none is left).

    ``-2 sum log p ~ chi^2(2 k)`` under the joint null: the calibration replicate test and the
    held-out test are independent given the null (the held-out noise is independent of the
    calibration insertions that set the candidate's direction).
    """
    ok = [min(max(float(p), 1e-300), 1.0) for p in ps if p is not None and math.isfinite(p)]
    if not ok:
        return None
    return float(stats.chi2.sf(-2.0 * sum(math.log(p) for p in ok), 2 * len(ok)))


def candidate_blocks(c: Any, ref: Any, measurements: Sequence[Any], roles: Mapping[str, str],
                     streams: Sequence[Any] = (), n_eff: float = 1.0, joint: Any = None,
                     role: str = "calibration", weights: Mapping[str, float] | None = None) -> list[list[Block]]:
    """The :class:`Block` s of candidate ``c`` against ``ref`` over the conditions of ``role``
    (``"calibration"``, or ``"validation"`` for :func:`heldout_test`).  ``weights``: stream ->
    weight of a squared residual (``"deflection"`` included; a stream not named is left out);
    default the calibration likelihood's, ``(n_eff,s / n_s) / sigma_s^2``.

    ``measurements``: the deflection (``DeflectionMeasurement``, with ``repeats_m``); ``streams``:
    the other streams (``StreamSeries``) scored jointly, with their weights from ``joint``
    (:class:`~needle_id.diagnose.joint._Joint`: ``(n_eff,s / n_s) / sigma_s^2``, as the likelihood).
    A condition with fewer than two repeats is left out.
    """
    out: list[list[Block]] = []
    for m in measurements:
        nm = m.condition.name
        if roles.get(nm) != role or m.n_repeats < 2:
            continue
        r0 = m.deflection_m - ref.predictions[nm]
        if weights is not None:
            w = weights.get("deflection", 0.0)
        else:
            w = n_eff / ref.n_points / joint.sigma["deflection"] ** 2 if joint is not None else 1.0
        blocks = [Block(w, r0, r0 - (m.deflection_m - c.predictions[nm]), m.repeats_m - m.deflection_m,
                        getattr(ref, "jacobian", {}).get(nm))]
        for x in streams:
            key = (x.stream, nm)
            if (x.condition.name != nm or joint is None or x.stream not in joint.neff
                    or key not in ref.stream_residuals or key not in c.stream_residuals
                    or (weights is not None and x.stream not in weights)):
                continue
            r0s = ref.stream_residuals[key]
            ws = (weights[x.stream] if weights is not None
                  else joint.neff[x.stream] / ref.stream_n[x.stream] / joint.sigma[x.stream] ** 2)
            blocks.append(Block(ws, r0s, r0s - c.stream_residuals[key], x.repeats - x.mean,
                                getattr(ref, "stream_jacobian", {}).get(key)))
        out.append(blocks)
    return out
