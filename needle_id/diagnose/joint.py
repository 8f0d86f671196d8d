"""Scores of a candidate over the held-out conditions and the joint likelihood over streams.

Used by :mod:`needle_id.diagnose.attribution`: the held-out gap beyond the noise
(deflection, or every stream in units of its own repeat spread), the ranking score
and the log-likelihood of the calibration residuals (docs/diagnosis.md, section 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping

if TYPE_CHECKING:
    from .attribution import CandidateResult

__all__ = ["heldout_gap", "joint_gap", "joint_score"]


def _loglik(rss: float, n: int, n_eff: float) -> float:
    return -0.5 * n_eff * (math.log(2 * math.pi * rss / n) + 1.0)


def heldout_gap(c: CandidateResult, floors: Mapping[str, tuple[float, int]]) -> float:
    """Held-out gap beyond the noise, condition by condition [m].

    ``sqrt(sum_c n_c max(RMSE_c^2 - floor_c^2, 0) / sum_c n_c)`` over the held-out
    conditions ``floors`` (name -> (noise floor, points)): a condition inside its own
    repeat spread contributes nothing, however large the spread elsewhere.
    """
    num = sum(n * max(c.per_condition[k]["rmse_m"] ** 2 - f * f, 0.0) for k, (f, n) in floors.items())
    den = sum(n for _, n in floors.values())
    return math.sqrt(num / den) if den else float("nan")


@dataclass(frozen=True)
class _Joint:
    """The other streams' noise model: held-out floors per condition, pooled floors, n_eff."""

    floors: dict[str, dict[str, tuple[float, int]]]     # stream -> held-out condition -> (floor, points)
    phi: dict[str, float]                               # stream -> pooled held-out floor (deflection included)
    neff: dict[str, float]                              # stream -> effective calibration residuals
    sigma: dict[str, float]                             # stream -> pooled calibration repeat spread (deflection too)

    @property
    def streams(self) -> tuple[str, ...]:
        return tuple(self.floors)


def _stream_gap(c: CandidateResult, stream: str, floors: Mapping[str, tuple[float, int]]) -> float:
    r = c.stream_rmse.get(stream, {})
    num = sum(n * max(r[k] ** 2 - f * f, 0.0) for k, (f, n) in floors.items() if k in r)
    den = sum(n for k, (_, n) in floors.items() if k in r)
    return math.sqrt(num / den) if den else 0.0


def _stream_rmse(c: CandidateResult, stream: str, floors: Mapping[str, tuple[float, int]]) -> float:
    r = c.stream_rmse.get(stream, {})
    num = sum(n * r[k] ** 2 for k, (_, n) in floors.items() if k in r)
    den = sum(n for k, (_, n) in floors.items() if k in r)
    return math.sqrt(num / den) if den else 0.0


def joint_gap(c: CandidateResult, floors: Mapping[str, tuple[float, int]], joint: _Joint | None) -> float:
    """Held-out gap beyond the noise: of the deflection [m], or over all streams in noise units.

    With other streams, ``Z = sqrt(sum_s (G_s / phi_s)^2)``: each stream's condition-by-condition
    gap (:func:`heldout_gap`) in units of its own pooled held-out repeat spread ``phi_s``.
    """
    g = heldout_gap(c, floors)
    if not joint or not joint.floors:
        return g
    z2 = (g / joint.phi["deflection"]) ** 2
    for s_ in joint.streams:
        z2 += (_stream_gap(c, s_, joint.floors[s_]) / joint.phi[s_]) ** 2
    return math.sqrt(z2)


def joint_score(c: CandidateResult, floors: Mapping[str, tuple[float, int]], joint: _Joint | None) -> float:
    """Ranking score: held-out RMSE of the deflection [m], or over all streams in noise units."""
    if not joint or not joint.floors:
        return c.heldout_rmse_m
    z2 = (c.heldout_rmse_m / joint.phi["deflection"]) ** 2
    for s_ in joint.streams:
        z2 += (_stream_rmse(c, s_, joint.floors[s_]) / joint.phi[s_]) ** 2
    return math.sqrt(z2)


def _joint_loglik(c: CandidateResult, n_eff: float, joint: _Joint | None) -> float:
    """Log-likelihood of the calibration residuals.

    Deflection only: Gaussian with the variance profiled out (``_loglik``).  Over streams:
    Gaussian with each stream's variance *known* from its repeats (the pooled calibration
    repeat spread ``sigma_s``), each point counted ``n_eff,s / n_s`` times:
    ``-1/2 sum_s (n_eff,s / n_s) RSS_s / sigma_s^2`` (constants dropped).  Profiling each
    stream's variance instead would weigh a stream by its own misfit: a large base misfit in
    Fx would count little against a few per cent more RSS in a stream fitted at its noise.
    """
    if not joint or not joint.floors:
        return _loglik(c.rss_m2, c.n_points, n_eff)
    ll = -0.5 * n_eff / c.n_points * c.rss_m2 / joint.sigma["deflection"] ** 2
    for s_ in joint.streams:
        if c.stream_n.get(s_):
            ll -= 0.5 * joint.neff[s_] / c.stream_n[s_] * c.stream_rss[s_] / joint.sigma[s_] ** 2
    return ll


