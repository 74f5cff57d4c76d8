"""Formation (IV.14) and collision-avoidance (IV.15–IV.16) potentials and gradients.

They are the numpy reference law (tests/reference_law.py); the compiled tick computes the same
terms and tests/test_kernels.py holds it to them."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.reference_law import (
    avoidance_coefficients,
    avoidance_gradient,
    avoidance_potential,
    formation_gradient,
)

R_IN, R_OUT = 0.4, 0.7  # Table V.1 r, R


def grad_k(xy: np.ndarray, k: int, r: float = R_IN, R: float = R_OUT) -> np.ndarray:
    others = np.delete(xy, k, axis=0)
    mask = np.ones((1, len(others)), bool)
    return avoidance_gradient(xy[k][None], others[None], mask, r, R)[0]


def fd_grad_k(xy: np.ndarray, k: int, r: float = R_IN, R: float = R_OUT, h: float = 1e-7):
    g = np.zeros(2)
    for a in range(2):
        up, dn = xy.copy(), xy.copy()
        up[k, a] += h
        dn[k, a] -= h
        g[a] = (avoidance_potential(up, r, R) - avoidance_potential(dn, r, R)) / (2 * h)
    return g


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 6))
def test_avoidance_gradient_matches_finite_differences_of_the_potential(seed, n):
    # V_a = Σ_i Σ_{j≠i} ½ V_aij (N, not the printed N−1): every pair counted once overall
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, 1.2, size=(n, 2))
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(n)
    if np.any(d <= R_IN + 0.02):  # keep r < d (the potential's domain)
        return
    for k in range(n):
        g, fd = grad_k(xy, k), fd_grad_k(xy, k)
        assert np.max(np.abs(g - fd)) <= 1e-5 * max(1.0, np.max(np.abs(fd)))


def test_avoidance_pair_gradient_matches_closed_form_and_fd():
    # one pair at d = 0.5: ∇ = 4(R² − r²)(d² − R²)/(d² − r²)³ (x_k − x_j)
    xy = np.array([[0.0, 0.0], [0.5, 0.0]])
    d2 = 0.25
    coef = 4 * (R_OUT**2 - R_IN**2) * (d2 - R_OUT**2) / (d2 - R_IN**2) ** 3
    np.testing.assert_allclose(grad_k(xy, 0), coef * (xy[0] - xy[1]), rtol=1e-12)
    np.testing.assert_allclose(grad_k(xy, 0), fd_grad_k(xy, 0), rtol=1e-6)
    # V_a of a single pair is V_a12 (two halves), not ½ V_a12 (the N−1 typo would give that)
    v12 = ((d2 - R_OUT**2) / (d2 - R_IN**2)) ** 2
    assert avoidance_potential(xy, R_IN, R_OUT) == pytest.approx(v12, rel=1e-12)


def test_avoidance_is_zero_at_and_beyond_R():
    for d in [R_OUT, R_OUT + 1e-9, 0.9, 2.0, 50.0]:
        xy = np.array([[0.0, 0.0], [d, 0.0]])
        np.testing.assert_array_equal(grad_k(xy, 0), 0.0)
        assert avoidance_potential(xy, R_IN, R_OUT) == 0.0
    # and it fades continuously as d → R from inside
    g = grad_k(np.array([[0.0, 0.0], [R_OUT - 1e-6, 0.0]]), 0)
    assert np.linalg.norm(g) < 1e-4


@pytest.mark.parametrize("d", [0.41, 0.45, 0.5, 0.6, 0.69])
def test_avoidance_is_repulsive_between_r_and_R(d):
    # the control term is −k_a ∇V_a: it must push k away from j
    ang = 0.7
    xj = d * np.array([np.cos(ang), np.sin(ang)])
    push = -grad_k(np.array([[0.0, 0.0], xj]), 0)
    assert push @ (np.zeros(2) - xj) > 0.0
    # along the line of centres
    assert abs(push[0] * xj[1] - push[1] * xj[0]) < 1e-9 * np.linalg.norm(push)


def test_avoidance_grows_without_bound_towards_r():
    mags = [
        np.linalg.norm(grad_k(np.array([[0.0, 0.0], [d, 0.0]]), 0))
        for d in [0.6, 0.5, 0.45, 0.42, 0.41, 0.401]
    ]
    assert np.all(np.diff(mags) > 0.0)
    assert mags[-1] > 1e4


@pytest.mark.parametrize("d", [R_IN, 0.39, 0.3, 0.2, 0.05])
def test_avoidance_stays_finite_and_repulsive_inside_r(d):
    # the raw formula turns attractive for d < r; the clamp d² ≥ 1.0001 r² keeps it repulsive
    xj = np.array([d, 0.0])
    with np.errstate(all="raise"):
        push = -grad_k(np.array([[0.0, 0.0], xj]), 0)
    assert np.all(np.isfinite(push))
    assert push[0] < 0.0  # away from j (which is on +x)
    raw = 4 * (R_OUT**2 - R_IN**2) * (d * d - R_OUT**2) / (d * d - R_IN**2) ** 3 if d != R_IN else 0
    if d < R_IN:
        assert raw > 0.0  # the unclamped coefficient would attract: the clamp is needed


def test_avoidance_coefficients_respect_the_mask():
    d2 = np.array([[0.25, 0.25]])
    coef = avoidance_coefficients(d2, np.array([[True, False]]), R_IN, R_OUT)
    assert coef[0, 0] < 0.0 and coef[0, 1] == 0.0


def test_avoidance_gradient_is_batched_consistently():
    rng = np.random.default_rng(4)
    xk = rng.uniform(0, 1, (5, 2))
    peers = rng.uniform(0, 1, (5, 3, 2))
    mask = rng.random((5, 3)) > 0.3
    g = avoidance_gradient(xk, peers, mask, R_IN, R_OUT)
    for b in range(5):
        gb = avoidance_gradient(xk[b : b + 1], peers[b : b + 1], mask[b : b + 1], R_IN, R_OUT)
        np.testing.assert_allclose(g[b], gb[0], rtol=0, atol=0)


def test_formation_gradient_points_from_goal_to_robot():
    # ∇ ½‖x − x_d‖² = x − x_d, so −k_f ∇ drives towards the goal (IV.14)
    x = np.array([[1.0, 2.0], [0.0, 0.0]])
    goal = np.array([[0.0, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(formation_gradient(x, goal), x - goal)
