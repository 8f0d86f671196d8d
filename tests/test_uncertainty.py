"""Intervals that respect repeat-to-repeat scatter: an analytic toy problem with known coverage."""

from __future__ import annotations

import numpy as np
import pytest

from needle_id.identify.uncertainty import finite_jacobian, propagate, t_interval, trial_sandwich


def _toy(rng, truth, gains=(0.5, 1.0, 2.0), repeats=3, sd_trial=(0.05, 0.1), noise=0.01):
    """Linear model y = g (a + b x) with per-trial random (a, b): residuals correlated along x."""
    x = np.linspace(0.0, 1.0, 60)
    J, D, M = [], [], []
    for g in gains:
        X = np.column_stack([g * np.ones_like(x), g * x])
        reps = np.array([X @ (truth + rng.normal(0, sd_trial)) + noise * rng.normal(size=x.size)
                         for _ in range(repeats)])
        J.append(X)
        D.append(reps - reps.mean(0))
        M.append(reps.mean(0))
    est = np.linalg.lstsq(np.vstack(J), np.concatenate(M), rcond=None)[0]
    return J, D, [Jc @ est - m for Jc, m in zip(J, M)], est


def test_sandwich_t_interval_has_nominal_coverage_where_the_naive_one_fails():
    rng = np.random.default_rng(0)
    truth = np.array([1.0, 2.0])
    n = 1500
    cov, naive = np.zeros(2), np.zeros(2)
    for _ in range(n):
        J, D, R, est = _toy(rng, truth)
        s = trial_sandwich(J, D, R)
        for i in range(2):
            lo, hi = t_interval(est[i], np.sqrt(s.covariance[i, i]), s.df_eff[i])
            cov[i] += lo <= truth[i] <= hi
            lo, hi = t_interval(est[i], np.sqrt(s.naive_covariance[i, i]), 10**6)
            naive[i] += lo <= truth[i] <= hi
    cov, naive = cov / n, naive / n
    # binomial sd of a 95 % coverage over 1500 draws is 0.56 %
    assert np.all(np.abs(cov - 0.95) < 0.025), cov
    assert np.all(naive < 0.5), naive          # independent-points intervals are far too narrow
    assert s.df == 6 and np.all(s.df_eff <= 6) and np.all(s.df_eff >= 1)


def test_sandwich_lack_of_fit_never_shrinks_and_flags_model_error():
    rng = np.random.default_rng(1)
    J, D, R, _ = _toy(rng, np.array([1.0, 2.0]))
    assert trial_sandwich(J, D, R).lack_of_fit >= 1.0
    R_bad = [r + 0.5 * np.sin(6 * np.linspace(0, 1, r.size)) for r in R]   # structure the model misses
    s_bad = trial_sandwich(J, D, R_bad)
    assert s_bad.lack_of_fit > 5
    assert np.all(np.diag(s_bad.covariance) > np.diag(trial_sandwich(J, D, R).covariance))


def test_single_repeats_fall_back_to_the_naive_covariance():
    rng = np.random.default_rng(2)
    J, D, R, _ = _toy(rng, np.array([1.0, 2.0]), repeats=1)
    s = trial_sandwich(J, D, R)
    assert s.df == 0 and np.allclose(s.covariance, s.naive_covariance)


def test_propagation_matches_the_exact_linear_answer():
    """y = A theta + B phi with phi ~ N(phi0, S): theta_hat(phi) moves by -(A^T A)^-1 A^T B d phi."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(40, 2))
    B = rng.normal(size=(40, 3))
    S = np.diag([0.1, 0.2, 0.05])
    V = propagate([A[:20], A[20:]], [B[:20], B[20:]], S)
    G = -np.linalg.solve(A.T @ A, A.T @ B)
    assert np.allclose(V, G @ S @ G.T)
    # Monte Carlo: refit with phi drawn from S
    draws = [np.linalg.lstsq(A, -B @ rng.multivariate_normal(np.zeros(3), S), rcond=None)[0] for _ in range(4000)]
    assert np.allclose(np.cov(np.array(draws).T), V, rtol=0.1, atol=1e-4)


def test_finite_jacobian_and_t_interval():
    J = finite_jacobian(lambda x: np.array([x[0] ** 2, x[0] * x[1]]), np.array([2.0, 3.0]), 1e-4)
    assert np.allclose(J, [[4.0, 0.0], [3.0, 2.0]], atol=1e-6)
    lo, hi = t_interval(0.0, 1.0, 2)
    assert hi == pytest.approx(4.303, rel=1e-3) and lo == -hi
    assert t_interval(0.0, 1.0, 0)[1] == pytest.approx(1.96, rel=1e-3)
