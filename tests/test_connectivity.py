"""Connectivity terms: decentralized IV.3 (closed form), centralized IV.2, Section III, β2.

The decentralized law and β2 are checked on their numpy reference (tests/reference_law.py),
which the compiled tick equals (tests/test_kernels.py); IV.2 and Section III are the core's.

The closed-form gradient g_k = Σ_j ℓ_kj (ψ'/ψ)(d_kj)(x_k − x_j)/d_kj is checked against brute
force: central finite differences of log det(Pᵀ L_k P) built from scratch here, for three
different P (docs/maths.md §3.3, acceptance check U2/U3).
"""

from __future__ import annotations

import numpy as np
import pytest
from fiedler.agent.core.connectivity import det_gain, global_logdet_gradient
from fiedler.agent.core.graph import (
    bump,
    bump_derivative,
    bump_log_derivative,
    lambda2_of_positions,
    orthonormal_complement,
)
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tests.reference_law import connectivity_gain, connectivity_gradient

RHO1, RHO2 = 0.7, 2.3


# ---------------------------------------------------------------------------------------------
# brute-force references


def null_space_basis(n: int) -> np.ndarray:
    _, _, vt = np.linalg.svd(np.ones((1, n)))
    return vt[1:].T


def rotated(p: np.ndarray, seed: int = 3) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(p.shape[1], p.shape[1])))
    return p @ q


def three_bases(n: int) -> dict[str, np.ndarray]:
    p_null = null_space_basis(n)
    return {"helmert": orthonormal_complement(n), "svd": p_null, "rotated": rotated(p_null)}


def local_laplacian(nodes: np.ndarray, variant: str) -> np.ndarray:
    """L_k of G_k from scratch; nodes[0] is k. 'star' keeps only the k–j edges."""
    n = nodes.shape[0]
    w = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i != j and (variant == "induced" or i == 0 or j == 0):
                w[i, j] = float(bump(np.linalg.norm(nodes[i] - nodes[j]), RHO1, RHO2))
    return np.diag(w.sum(axis=1)) - w


def logdet_m(nodes: np.ndarray, p: np.ndarray, variant: str) -> float:
    sign, val = np.linalg.slogdet(p.T @ local_laplacian(nodes, variant) @ p)
    assert sign > 0
    return val


def fd_gradient(nodes: np.ndarray, p: np.ndarray, variant: str, h: float = 1e-6) -> np.ndarray:
    """Central FD of log det(Pᵀ L_k P) with respect to x_k = nodes[0] (neighbour set fixed)."""
    g = np.zeros(2)
    for a in range(2):
        up, dn = nodes.copy(), nodes.copy()
        up[0, a] += h
        dn[0, a] -= h
        g[a] = (logdet_m(up, p, variant) - logdet_m(dn, p, variant)) / (2 * h)
    return g


def trace_form(nodes: np.ndarray, p: np.ndarray, variant: str) -> np.ndarray:
    """The paper's literal tr(M_k⁻¹ Pᵀ ∂L_k/∂x_k P), ∂L_k assembled entry by entry (IV.8)."""
    m_inv = np.linalg.inv(p.T @ local_laplacian(nodes, variant) @ p)
    n = nodes.shape[0]
    g = np.zeros(2)
    for a in range(2):
        dl = np.zeros((n, n))
        for j in range(1, n):
            rel = nodes[0] - nodes[j]
            d = np.linalg.norm(rel)
            dw = float(bump_derivative(d, RHO1, RHO2)) * rel[a] / d
            dl[0, j] = dl[j, 0] = -dw
            dl[0, 0] += dw
            dl[j, j] += dw
        g[a] = np.trace(m_inv @ p.T @ dl @ p)
    return g


def gradient_of(x_k, nb_xy, variant="induced", mask=None):
    nb_xy = np.asarray(nb_xy, float)
    mask = np.ones(len(nb_xy), bool) if mask is None else np.asarray(mask)
    g, lev = connectivity_gradient(
        np.asarray(x_k, float)[None], nb_xy[None], mask[None], RHO1, RHO2, local_graph=variant
    )
    return g[0], lev[0]


# A fixed configuration: k = (0, 0) with four neighbours at 1.2–1.4 m (several in the bump's
# slope), some neighbour–neighbour edges, and a candidate beyond ρ2 that must be ignored.
K_POS = np.array([0.0, 0.0])
NEIGHBOURS = np.array([[1.2, 0.3], [0.5, 1.3], [1.6, -0.8], [-0.9, -0.6]])
FAR_PEER = np.array([[2.6, 1.5]])


@pytest.mark.parametrize("variant", ["induced", "star"])
@pytest.mark.parametrize("basis", ["helmert", "svd", "rotated"])
def test_connectivity_gradient_matches_finite_differences_of_logdet_for_each_p(variant, basis):
    nodes = np.vstack([K_POS, NEIGHBOURS])
    p = three_bases(len(nodes))[basis]
    g, _ = gradient_of(K_POS, np.vstack([NEIGHBOURS, FAR_PEER]), variant)
    fd = fd_gradient(nodes, p, variant)
    assert np.max(np.abs(g - fd)) <= 1e-6, (g, fd)
    assert np.max(np.abs(g - trace_form(nodes, p, variant))) <= 1e-9
    assert np.linalg.norm(g) > 0.05  # non-trivial case


def test_connectivity_gradient_is_independent_of_p_and_of_neighbour_order():
    nodes = np.vstack([K_POS, NEIGHBOURS])
    fds = [fd_gradient(nodes, p, "induced") for p in three_bases(len(nodes)).values()]
    for fd in fds[1:]:
        assert np.max(np.abs(fd - fds[0])) <= 1e-8
    g, lev = gradient_of(K_POS, NEIGHBOURS)
    perm = [2, 0, 3, 1]
    g2, lev2 = gradient_of(K_POS, NEIGHBOURS[perm])
    np.testing.assert_allclose(g2, g, atol=1e-12)
    np.testing.assert_allclose(lev2, lev[perm], atol=1e-12)


def test_induced_and_star_local_graphs_differ_when_neighbours_are_linked():
    # the choice control.local_graph matters: neighbour–neighbour edges lower the leverages
    g_i, lev_i = gradient_of(K_POS, NEIGHBOURS, "induced")
    g_s, lev_s = gradient_of(K_POS, NEIGHBOURS, "star")
    np.testing.assert_array_equal(lev_s, 1.0)
    assert np.all(lev_i[:3] < 0.6)  # linked neighbours share the load ...
    assert lev_i[3] == pytest.approx(1.0, abs=1e-12)  # ... the lone one is a bridge of G_k
    assert np.linalg.norm(g_i - g_s) > 0.01


def test_non_neighbours_and_masked_peers_do_not_contribute():
    g, lev = gradient_of(K_POS, np.vstack([NEIGHBOURS, FAR_PEER]))
    assert lev[-1] == 0.0
    g_ref, _ = gradient_of(K_POS, NEIGHBOURS)
    np.testing.assert_allclose(g, g_ref, atol=1e-15)
    # a masked (invalid) neighbour is dropped even though it is within ρ2
    mask = np.array([True, True, True, False])
    g_m, lev_m = gradient_of(K_POS, NEIGHBOURS, mask=mask)
    assert lev_m[3] == 0.0
    g_drop, _ = gradient_of(K_POS, NEIGHBOURS[:3])
    np.testing.assert_allclose(g_m, g_drop, atol=1e-12)


def test_no_neighbours_gives_zero_gradient():
    g, lev = gradient_of(K_POS, FAR_PEER)
    np.testing.assert_array_equal(g, 0.0)
    np.testing.assert_array_equal(lev, 0.0)


# ---------------------------------------------------------------------------------------------
# Proposition IV.2 over random connected graphs


def effective_resistance_leverage(nodes: np.ndarray) -> np.ndarray:
    """w_kj·R_kj from the pseudo-inverse (fine when no weight is tiny)."""
    lap = local_laplacian(nodes, "induced")
    lp = np.linalg.pinv(lap)
    out = []
    for j in range(1, nodes.shape[0]):
        r = lp[0, 0] + lp[j, j] - 2 * lp[0, j]
        out.append(float(bump(np.linalg.norm(nodes[0] - nodes[j]), RHO1, RHO2)) * r)
    return np.array(out)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    n=st.integers(min_value=3, max_value=9),
    seed=st.integers(min_value=0, max_value=2**31),
    box=st.floats(min_value=1.0, max_value=4.0),
)
def test_gradient_is_a_nonnegative_combination_of_vectors_to_neighbours(n, seed, box):
    xy = np.random.default_rng(seed).uniform(0.0, box, size=(n, 2))
    assume(lambda2_of_positions(xy, RHO1, RHO2) > 1e-6)  # connected
    for k in range(n):
        others = np.delete(xy, k, axis=0)
        g, lev = gradient_of(xy[k], others)
        d = np.linalg.norm(others - xy[k], axis=1)
        nb = d < RHO2
        assert np.all((lev >= 0.0) & (lev <= 1.0 + 1e-12))
        assert np.all(lev[~nb] == 0.0)
        # g = Σ_j c_j (x_j − x_k) with c_j ≥ 0 (Proposition IV.2)
        c = np.where(nb, lev * -bump_log_derivative(np.where(nb, d, 1.0), RHO1, RHO2) / d, 0.0)
        assert np.all(c >= 0.0)
        np.testing.assert_allclose(g, np.sum(c[:, None] * (others - xy[k]), axis=0), atol=1e-9)
        # and the leverages are the effective-resistance ones, where a pinv is trustworthy
        if np.all(d[nb] < RHO2 - 0.15) and np.any(nb):
            ref = effective_resistance_leverage(np.vstack([xy[k], others[nb]]))
            np.testing.assert_allclose(lev[nb], ref, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# the barrier near ρ2


def test_pendant_neighbour_1cm_inside_rho2_gives_a_1e4_barrier_towards_it():
    # k has two close neighbours (inside ρ1, no gradient) and a pendant j at ρ2 − 1 cm
    x_k = np.array([0.0, 0.0])
    nb = np.array([[-0.5, 0.0], [-0.3, 0.4], [RHO2 - 0.01, 0.0]])
    assert np.linalg.norm(nb[2] - nb[0]) > RHO2 and np.linalg.norm(nb[2] - nb[1]) > RHO2
    g, lev = gradient_of(x_k, nb)
    assert lev[2] == pytest.approx(1.0, abs=1e-12)  # a bridge of G_k
    assert np.linalg.norm(g) == pytest.approx(1.0000e4, rel=1e-3)
    unit_to_j = (nb[2] - x_k) / np.linalg.norm(nb[2] - x_k)
    assert g @ unit_to_j == pytest.approx(np.linalg.norm(g), rel=1e-12)  # points at j
    # exact value −(ψ'/ψ)(ρ2 − 1 cm) = (1 − ψ)(1/1.59² + 1/0.01²) = 10000.3956
    assert g[0] == pytest.approx(1.0 / 0.01**2 + 1.0 / 1.59**2, rel=1e-9)


BRIDGE_K = np.array([0.0, 0.0])
BRIDGE_CLUSTER = np.array([[-0.6, 0.2], [-0.4, -0.5], [-0.2, 0.6]])  # k's side, inside ρ1
BRIDGE_J = np.array([RHO2 - 0.02, 0.0])  # only link to k's side is k–j
BRIDGE_J_SIDE = np.array([[RHO2 + 0.5, 0.3], [RHO2 + 0.4, -0.5]])  # j's own neighbours


def bridge_configuration() -> np.ndarray:
    xy = np.vstack([BRIDGE_K, BRIDGE_CLUSTER, BRIDGE_J, BRIDGE_J_SIDE])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    left, j, right = [0, 1, 2, 3], 4, [5, 6]
    assert np.all(d[np.ix_([1, 2, 3], [j])] > RHO2)  # cluster does not see j
    assert np.all(d[np.ix_(left, right)] > RHO2)  # nor j's neighbours
    assert np.all(d[np.ix_([j], right)] < RHO1 + 0.3)  # j is well linked on its side
    return xy


def exact_bridge_value() -> float:
    d = RHO2 - 0.02
    return -float(bump_log_derivative(d, RHO1, RHO2))  # leverage 1 exactly for a bridge: ≈ 2500


def test_bridge_edge_2cm_inside_rho2_keeps_the_barrier_sign_and_size():
    xy = bridge_configuration()
    g, lev = gradient_of(xy[0], xy[1:])  # k is handed every peer; it filters to d < ρ2 itself
    assert lev[3] == pytest.approx(1.0, abs=1e-9)
    assert g[0] == pytest.approx(exact_bridge_value(), rel=1e-6)  # ≈ +2500, towards j
    assert exact_bridge_value() == pytest.approx(2500.0, rel=1e-3)
    # the centralized (global) gradient sees the same bridge: same sign and size
    g_glob, det_m = global_logdet_gradient(xy[0], xy[1:], RHO1, RHO2)
    assert det_m > 0.0
    # (grounded at k, j's block mixes the 1e-12 clipped weight with O(1) ones: ~1e-4 rounding)
    assert g_glob[0] == pytest.approx(exact_bridge_value(), rel=1e-3)


def naive_pinv_gradient(x_k: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """What a straightforward implementation does: R_kj from np.linalg.pinv(L_k), times ψ'."""
    nodes = np.vstack([x_k, nb[np.linalg.norm(nb - x_k, axis=1) < RHO2]])
    lp = np.linalg.pinv(local_laplacian(nodes, "induced"))
    g = np.zeros(2)
    for j in range(1, nodes.shape[0]):
        rel = x_k - nodes[j]
        d = np.linalg.norm(rel)
        r = lp[0, 0] + lp[j, j] - 2 * lp[0, j]
        g += r * float(bump_derivative(d, RHO1, RHO2)) * rel / d
    return g


def test_naive_pinv_form_loses_the_bridge_barrier_so_the_robust_form_is_needed():
    xy = bridge_configuration()
    naive = naive_pinv_gradient(xy[0], xy[1:])
    exact = exact_bridge_value()
    # the plain pseudo-inverse is off by orders of magnitude (or has the wrong sign) here
    assert not (0.5 * exact < naive[0] < 2.0 * exact), naive
    # while both agree far from ρ2 (so the naive version is otherwise a valid reference)
    g_far, _ = gradient_of(K_POS, NEIGHBOURS)
    np.testing.assert_allclose(naive_pinv_gradient(K_POS, NEIGHBOURS), g_far, atol=1e-9)


@pytest.mark.parametrize("eps", [0.10, 0.03, 0.02, 0.01, 0.003, 0.001, 0.0005])
def test_pendant_barrier_grows_like_inverse_square_of_the_gap(eps):
    g, _ = gradient_of(np.zeros(2), np.array([[RHO2 - eps, 0.0]]))
    # below ≈ 1.3 mm ψ underflows to exactly 0: only the 1e-12 weight clip keeps G_k connected
    assert g[0] > 0.0
    assert g[0] == pytest.approx(1.0 / eps**2, rel=0.01)
    assert np.all(np.isfinite(g))


def test_weight_clip_is_what_keeps_an_underflowed_edge_in_the_local_graph():
    eps = 0.0005
    assert float(bump(RHO2 - eps, RHO1, RHO2)) == 0.0  # the weight itself is gone
    g, lev = gradient_of(np.zeros(2), np.array([[-0.3, 0.0], [RHO2 - eps, 0.0]]))
    assert lev[1] == pytest.approx(1.0, abs=1e-12)
    assert g[0] == pytest.approx(1.0 / eps**2, rel=0.01)


# ---------------------------------------------------------------------------------------------
# centralized IV.2 / Section III


def global_logdet(xy: np.ndarray, p: np.ndarray) -> float:
    n = xy.shape[0]
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    w = bump(d, RHO1, RHO2)
    w[np.arange(n), np.arange(n)] = 0.0
    lap = np.diag(w.sum(1)) - w
    return np.linalg.slogdet(p.T @ lap @ p)[1]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_global_logdet_gradient_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    while True:
        xy = rng.uniform(0.0, 2.5, size=(6, 2))
        if lambda2_of_positions(xy, RHO1, RHO2) > 0.05:
            break
    h = 1e-6
    for k in range(6):
        others = np.delete(xy, k, axis=0)
        g, det_m = global_logdet_gradient(xy[k], others, RHO1, RHO2)
        for p in three_bases(6).values():
            fd = np.zeros(2)
            for a in range(2):
                up, dn = xy.copy(), xy.copy()
                up[k, a] += h
                dn[k, a] -= h
                fd[a] = (global_logdet(up, p) - global_logdet(dn, p)) / (2 * h)
            assert np.max(np.abs(g - fd)) <= 1e-6
        ref_det = np.exp(global_logdet(xy, orthonormal_complement(6)))
        assert det_m == pytest.approx(ref_det, rel=1e-9)


def test_global_logdet_gradient_of_a_disconnected_graph_is_zero_with_det_zero():
    g, det_m = global_logdet_gradient(np.zeros(2), np.array([[0.5, 0.0], [6.0, 0.0]]), RHO1, RHO2)
    assert det_m == 0.0
    np.testing.assert_array_equal(g, 0.0)


def v_c(d: float, a_bar: float, a_low: float) -> float:
    return min(0.0, (d * d - a_bar * a_bar) / (d * d - a_low * a_low)) ** 2


@pytest.mark.parametrize("a_low", [0.0, 2.0])
def test_det_gain_is_negative_inside_thresholds_zero_outside_and_equals_d_dvc_dd(a_low):
    a_bar = 20.0
    for d in np.linspace(a_low + 0.5, a_bar - 0.5, 25):
        beta = det_gain(float(d), a_bar, a_low)
        assert beta < 0.0
        h = 1e-6
        d_vc = (v_c(d + h, a_bar, a_low) - v_c(d - h, a_bar, a_low)) / (2 * h)
        assert beta == pytest.approx(d * d_vc, rel=1e-5)  # τ = −β g with g = ∇ log D
    for d in [a_bar, a_bar + 1.0, 1e6, a_low, max(a_low - 0.5, 0.0)]:
        assert det_gain(float(d), a_bar, a_low) == 0.0


def test_det_gain_with_zero_lower_bound_matches_closed_form():
    # docs/maths.md §4: with α_l = 0, β = −4ᾱ²(ᾱ² − D²)/D⁴
    a_bar, d = 20.0, 7.13
    assert det_gain(d, a_bar, 0.0) == pytest.approx(-4 * a_bar**2 * (a_bar**2 - d**2) / d**4)


# ---------------------------------------------------------------------------------------------
# β2 (IV.3b) with the floor


@pytest.mark.parametrize(
    ("lam", "alpha_bar", "expected"),
    [
        (2.0, 1.0, 0.0),  # above threshold: inactive
        (1.0, 1.0, 0.0),  # at threshold
        (0.5, 1.0, 1.0 - 1.0 / 0.25),  # −3
        (0.8, 1.0, 1.0 - 1.0 / 0.64),
        (6.0, 20.0, 1.0 - 400.0 / 36.0),  # column Exp 1: −10.11 whatever λ2 ≤ 6 is
        (0.1, 1.0, -15.0),  # floored at 0.25: 1 − 1/0.0625
        (0.0, 1.0, -15.0),
        (-3.0, 1.0, -15.0),  # a negative estimate (start-up) must not blow up or flip sign
    ],
)
def test_connectivity_gain_values_and_floor(lam, alpha_bar, expected):
    assert float(connectivity_gain(lam, alpha_bar, 0.25)) == pytest.approx(expected, rel=1e-12)


def test_connectivity_gain_is_never_positive_and_is_bounded_by_the_floor():
    lam = np.linspace(-10, 10, 2001)
    beta = connectivity_gain(lam, 1.0, 0.25)
    assert np.all(beta <= 0.0)
    assert np.all(beta >= -15.0)
    assert np.all(np.diff(beta[lam >= 0.25]) >= 0.0)  # monotone in λ̂ above the floor
