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

__all__ = ["Block", "ReplicateTest", "replicate_test", "candidate_blocks"]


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
    """

    weight: float
    r0: ArrayLike
    u: ArrayLike
    deviations: ArrayLike


@dataclass(frozen=True)
class ReplicateTest:
    """Result of :func:`replicate_test`: gain ``S``, its repeat variance ``V``, ``T^2``, dof and p-value."""

    gain: float
    variance: float
    t2: float
    dof: int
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
    gain, var, nu = 0.0, 0.0, 0
    for blocks in conditions:
        proj = None
        for b in blocks:
            r0, u = np.asarray(b.r0, float), np.asarray(b.u, float)
            d = np.atleast_2d(np.asarray(b.deviations, float))
            if r0.shape != u.shape or d.shape[-1] != u.size:
                raise ParameterError(f"replicate test: residuals {r0.shape}, change {u.shape} and repeats "
                                     f"{d.shape} differ in length")
            gain += b.weight * float(r0 @ u)
            p_ = b.weight * (d @ u)
            if proj is None:
                proj = p_
            elif proj.shape != p_.shape:
                return None
            else:
                proj = proj + p_
        if proj is None or proj.size < 2:
            continue
        m = proj.size
        var += float(proj @ proj) / (m * (m - 1))
        nu += m - 1
    if nu < df + 1 or not var > 0:
        return None
    t2 = gain * gain / var if gain > 0 else 0.0
    f = t2 * (nu - df + 1) / (nu * df)
    p = float(stats.f.sf(f, df, nu - df + 1)) if gain > 0 else 1.0
    return ReplicateTest(gain=gain, variance=var, t2=t2, dof=nu, df=df, p=p if math.isfinite(p) else 1.0)


def candidate_blocks(c: Any, ref: Any, measurements: Sequence[Any], roles: Mapping[str, str],
                     streams: Sequence[Any] = (), n_eff: float = 1.0, joint: Any = None) -> list[list[Block]]:
    """The :class:`Block` s of candidate ``c`` against ``ref`` over the calibration conditions.

    ``measurements``: the deflection (``DeflectionMeasurement``, with ``repeats_m``); ``streams``:
    the other streams (``StreamSeries``) scored jointly, with their weights from ``joint``
    (:class:`~needle_id.diagnose.joint._Joint`: ``(n_eff,s / n_s) / sigma_s^2``, as the likelihood).
    A condition with fewer than two repeats is left out.
    """
    out: list[list[Block]] = []
    for m in measurements:
        nm = m.condition.name
        if roles.get(nm) != "calibration" or m.n_repeats < 2:
            continue
        r0 = m.deflection_m - ref.predictions[nm]
        w = n_eff / ref.n_points / joint.sigma["deflection"] ** 2 if joint is not None else 1.0
        blocks = [Block(w, r0, r0 - (m.deflection_m - c.predictions[nm]), m.repeats_m - m.deflection_m)]
        for x in streams:
            key = (x.stream, nm)
            if (x.condition.name != nm or joint is None or x.stream not in joint.neff
                    or key not in ref.stream_residuals or key not in c.stream_residuals):
                continue
            r0s = ref.stream_residuals[key]
            ws = joint.neff[x.stream] / ref.stream_n[x.stream] / joint.sigma[x.stream] ** 2
            blocks.append(Block(ws, r0s, r0s - c.stream_residuals[key], x.repeats - x.mean))
        out.append(blocks)
    return out
