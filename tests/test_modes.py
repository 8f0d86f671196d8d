"""Mode shapes and Galerkin matrices against analytic beam results."""

from __future__ import annotations

import numpy as np
import pytest

from needle_id.model.modes import beta_roots, mode_set
from needle_id.model.tables import galerkin_tables, hermite_eval, mass_stiffness


def test_beta_roots_solve_frequency_equation():
    b = np.array(beta_roots(8))
    assert np.allclose(1 + np.cos(b) * np.cosh(b), 0, atol=1e-6 * np.cosh(b))
    assert b[0] == pytest.approx(1.8751041, abs=1e-6)  # the paper prints 1.857
    assert np.allclose(b[4:], (2 * np.arange(5, 9) - 1) * np.pi / 2, atol=1e-4)


@pytest.mark.parametrize("n", [1, 4, 8])
def test_boundary_conditions_and_normalisation(n):
    m = mode_set(n, 0.2)
    assert np.allclose(m.W(0.0), 0, atol=1e-12)
    assert np.allclose(m.dW(0.0), 0, atol=1e-9)
    assert np.allclose(m.W(0.2), 1.0, atol=1e-12)      # kappa normalisation: W_i(l) = 1
    scale = m.wavenumber_1_m
    assert np.allclose(m.d2W(0.2) / scale**2, 0, atol=1e-9)
    assert np.allclose(m.d3W(0.2) / scale**3, 0, atol=1e-9)


def test_matrices_match_independent_quadrature(needle):
    """M and K from the closed forms equal brute-force quadrature of (19) (K via int EI W_i'' W_j'')."""
    n = 8
    m = mode_set(n, needle.length_m)
    x = np.linspace(0, needle.length_m, 400001)
    W, d2 = m.W(x), m.d2W(x)
    M_q = needle.mass_per_length_kg_m * np.trapezoid(W[:, :, None] * W[:, None, :], x, axis=0)
    K_q = needle.bending_stiffness_Nm2 * np.trapezoid(d2[:, :, None] * d2[:, None, :], x, axis=0)
    M, K = mass_stiffness(needle.mass_per_length_kg_m, needle.bending_stiffness_Nm2, m)
    assert np.allclose(M_q, M, rtol=1e-6, atol=1e-9 * M.max())
    assert np.allclose(K_q, K, rtol=1e-5, atol=1e-8 * K.max())


def test_free_needle_frequencies_match_analytic(needle):
    """omega_i = beta_i^2 sqrt(EI / (rho A)) / l^2 within 0.5 % (generalised eigenproblem)."""
    m = mode_set(8, needle.length_m)
    M, K = mass_stiffness(needle.mass_per_length_kg_m, needle.bending_stiffness_Nm2, m)
    from scipy.linalg import eigh

    omega = np.sqrt(eigh(K, M, eigvals_only=True))
    analytic = np.array(beta_roots(8)) ** 2 * np.sqrt(
        needle.bending_stiffness_Nm2 / needle.mass_per_length_kg_m) / needle.length_m**2
    assert np.allclose(np.sort(omega), analytic, rtol=5e-3)
    assert omega.min() / (2 * np.pi) == pytest.approx(28.0, rel=0.02)   # about 28 Hz for 18G, 200 mm


def test_hermite_tables_match_direct_integrals():
    tabs = galerkin_tables(4, 0.2)
    m = mode_set(4, 0.2)
    for X in (0.0031, 0.0777, 0.1399):
        x = np.linspace(0.2 - X, 0.2, 200001)
        W = m.W(x)
        A = np.trapezoid(W[:, :, None] * W[:, None, :], x, axis=0)
        assert np.allclose(hermite_eval(tabs.A, tabs.dA, tabs.step_m, X), A, atol=1e-10)
