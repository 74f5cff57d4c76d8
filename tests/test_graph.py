"""Bump weight ψ (II.1), Laplacian, λ2 and the reduced Laplacian M = PᵀLP (II.2).

Reference figures: docs/maths.md §2 (values table, log-derivative near ρ2) and §3.1 (P-invariance).
"""

from __future__ import annotations

import numpy as np
import pytest
from fiedler.agent.core.graph import (
    algebraic_connectivity,
    bump,
    bump_derivative,
    bump_log_derivative,
    det_reduced_laplacian,
    fiedler_vector,
    lambda2_of_positions,
    laplacian,
    orthonormal_complement,
    reduced_laplacian,
    weight_matrix,
)
from hypothesis import given, settings
from hypothesis import strategies as st

RHO1, RHO2 = 0.7, 2.3  # Table V.1


# ---------------------------------------------------------------------------------------------
# complement bases P used throughout (three genuinely different ones)


def null_space_basis(n: int) -> np.ndarray:
    """Orthonormal basis of 1⊥ from a numpy SVD of 1ᵀ (no scipy)."""
    _, _, vt = np.linalg.svd(np.ones((1, n)))
    return vt[1:].T


def random_rotation(n: int, seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(n, n)))
    return q * np.sign(np.diag(r))


def three_bases(n: int) -> list[np.ndarray]:
    p_null = null_space_basis(n)
    return [orthonormal_complement(n), p_null, p_null @ random_rotation(n - 1, 7)]


# ---------------------------------------------------------------------------------------------
# ψ at and next to the knots


def test_bump_is_exactly_one_at_rho1_and_exactly_zero_at_rho2():
    assert bump(RHO1, RHO1, RHO2) == 1.0
    assert bump(RHO2, RHO1, RHO2) == 0.0
    # the printed closed-interval formula would give 0 at ρ1 (1/(ρ1−x) = inf); we must not.
    assert bump(np.array([0.0, 0.3, RHO1]), RHO1, RHO2).tolist() == [1.0, 1.0, 1.0]
    assert bump(np.array([RHO2, 3.0, 10.0]), RHO1, RHO2).tolist() == [0.0, 0.0, 0.0]


def test_bump_and_derivatives_are_finite_everywhere_including_knots():
    d = np.concatenate(
        [
            np.linspace(0.0, 10.0, 20001),
            RHO1 + np.array([-1e-12, 0.0, 1e-12]),
            RHO2 + np.array([-1e-12, 0.0, 1e-12]),
        ]
    )
    with np.errstate(over="raise", invalid="raise", divide="raise"):  # underflow to 0 is fine
        psi = bump(d, RHO1, RHO2)
        dpsi = bump_derivative(d, RHO1, RHO2)
    assert np.all(np.isfinite(psi)) and np.all(np.isfinite(dpsi))
    assert np.all((psi >= 0.0) & (psi <= 1.0))
    assert np.all(dpsi <= 0.0)
    # ψ'/ψ is finite strictly below ρ2 (the barrier) and −inf at/after ρ2 ("no edge")
    ls = bump_log_derivative(d, RHO1, RHO2)
    assert np.all(np.isfinite(ls[d < RHO2]))
    assert np.all(ls[d >= RHO2] == -np.inf)
    assert not np.any(np.isnan(ls))


def test_bump_is_monotone_non_increasing():
    d = np.linspace(0.0, 3.0, 30001)
    assert np.all(np.diff(bump(d, RHO1, RHO2)) <= 0.0)


@settings(derandomize=True)
@given(st.floats(min_value=0.0, max_value=10.0))
def test_bump_is_antisymmetric_about_the_midpoint(d):
    # ψ(ρ1 + ρ2 − d) = 1 − ψ(d)   (docs/maths.md §2: to 4e-16)
    lhs = float(bump(RHO1 + RHO2 - d, RHO1, RHO2))
    rhs = 1.0 - float(bump(d, RHO1, RHO2))
    assert abs(lhs - rhs) <= 1e-15


@pytest.mark.parametrize(
    ("d", "psi", "dpsi"),
    [
        (0.8, 0.99991, -0.0089),
        (1.0, 0.9285, -0.777),
        (1.2, 0.7486, -0.908),
        (1.5, 0.5, -0.781),
        (1.8, 0.2514, -0.908),
        (2.0, 0.0715, -0.777),
        (2.2, 8.8e-5, -0.0089),
    ],
)
def test_bump_matches_the_reference_values_table(d, psi, dpsi):
    # docs/maths.md §2 "Values" (printed with 2–5 significant digits)
    assert float(bump(d, RHO1, RHO2)) == pytest.approx(psi, rel=1e-3, abs=5e-5)
    assert float(bump_derivative(d, RHO1, RHO2)) == pytest.approx(dpsi, rel=2e-3, abs=5e-4)


def test_bump_matches_the_printed_formula_inside_the_interval():
    d = np.linspace(RHO1 + 1e-3, RHO2 - 1e-3, 2001)
    num = np.exp(-1.0 / (RHO2 - d))
    printed = num / (num + np.exp(1.0 / (RHO1 - d)))
    assert np.max(np.abs(bump(d, RHO1, RHO2) - printed)) <= 1e-15


def test_bump_derivative_matches_central_finite_differences():
    h = 1e-6
    d = np.linspace(0.0, 3.0, 3001)
    fd = (bump(d + h, RHO1, RHO2) - bump(d - h, RHO1, RHO2)) / (2 * h)
    err = np.max(np.abs(bump_derivative(d, RHO1, RHO2) - fd))
    assert err <= 1e-8, err


@pytest.mark.parametrize(("eps", "expected"), [(0.10, -100.0), (0.03, -1.1e3), (0.01, -1.0e4)])
def test_log_derivative_is_a_barrier_near_rho2(eps, expected):
    # docs/maths.md §2: (ψ'/ψ)(ρ2 − ε) = −100, −1.1e3, −1.0e4 at 10, 3, 1 cm (≈ −1/ε²)
    val = float(bump_log_derivative(RHO2 - eps, RHO1, RHO2))
    assert val == pytest.approx(expected, rel=0.02)
    assert val == pytest.approx(-1.0 / eps**2, rel=0.005)


def test_log_derivative_equals_ratio_where_both_are_representable():
    d = np.linspace(RHO1 + 0.05, RHO2 - 0.05, 501)
    ratio = bump_derivative(d, RHO1, RHO2) / bump(d, RHO1, RHO2)
    np.testing.assert_allclose(bump_log_derivative(d, RHO1, RHO2), ratio, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# Laplacian, λ2, reduced Laplacian


def test_lambda2_is_zero_for_a_disconnected_graph_and_positive_for_a_connected_one():
    two_clusters = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [5.0, 0.0], [5.5, 0.0]])
    assert lambda2_of_positions(two_clusters, RHO1, RHO2) == pytest.approx(0.0, abs=1e-12)
    chain = np.array([[0.0, 0.0], [1.5, 0.0], [3.0, 0.0], [4.5, 0.0], [6.0, 0.0]])
    lam = lambda2_of_positions(chain, RHO1, RHO2)
    assert lam > 0.01
    # a chain of equal weights w: λ2 = 2w(1 − cos(π/5))
    assert lam == pytest.approx(2 * 0.5 * (1 - np.cos(np.pi / 5)), rel=1e-12)


def test_complete_graph_of_unit_weights_has_lambda2_equal_to_n():
    xy = np.random.default_rng(0).uniform(0.0, 0.4, size=(6, 2))  # all pairs < ρ1
    assert lambda2_of_positions(xy, RHO1, RHO2) == pytest.approx(6.0, abs=1e-12)


def test_laplacian_rows_sum_to_zero_and_fiedler_vector_is_an_eigenvector():
    xy = np.random.default_rng(1).uniform(0.0, 3.0, size=(7, 2))
    lap = laplacian(weight_matrix(xy, RHO1, RHO2))
    np.testing.assert_allclose(lap.sum(axis=1), 0.0, atol=1e-14)
    np.testing.assert_allclose(lap, lap.T)
    v = fiedler_vector(lap)
    np.testing.assert_allclose(lap @ v, algebraic_connectivity(lap) * v, atol=1e-12)
    assert abs(v.sum()) < 1e-12


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.integers(min_value=3, max_value=8), st.integers(min_value=0, max_value=2**31))
def test_reduced_laplacian_keeps_the_n_minus_1_largest_eigenvalues_for_any_p(n, seed):
    xy = np.random.default_rng(seed).uniform(0.0, 3.0, size=(n, 2))
    lap = laplacian(weight_matrix(xy, RHO1, RHO2))
    eig_l = np.linalg.eigvalsh(lap)
    det_tol = 1e-10 * max(eig_l[-1], 1.0) ** (n - 1)  # det's absolute rounding scale
    for p in three_bases(n):
        np.testing.assert_allclose(p.T @ np.ones(n), 0.0, atol=1e-12)
        np.testing.assert_allclose(p.T @ p, np.eye(n - 1), atol=1e-12)
        m = reduced_laplacian(lap, p)
        np.testing.assert_allclose(np.linalg.eigvalsh(m), eig_l[1:], atol=1e-10)
        assert np.linalg.det(m) == pytest.approx(np.prod(eig_l[1:]), rel=1e-8, abs=det_tol)
    # the matrix-tree shortcut agrees
    assert det_reduced_laplacian(lap) == pytest.approx(np.prod(eig_l[1:]), rel=1e-8, abs=det_tol)


def test_the_three_complement_bases_really_differ():
    # otherwise the P-invariance tests above and in test_connectivity.py prove nothing
    ps = three_bases(6)
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.max(np.abs(ps[i] - ps[j])) > 0.1


def test_det_of_reduced_laplacian_is_zero_when_disconnected():
    xy = np.array([[0.0, 0.0], [0.5, 0.0], [5.0, 0.0], [5.5, 0.0]])
    assert det_reduced_laplacian(laplacian(weight_matrix(xy, RHO1, RHO2))) == 0.0
