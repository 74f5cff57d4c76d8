"""Weighted proximity graph: bump weights (II.1), Laplacian, λ2 and reduced Laplacian (II.2).

Poonawala, Satici, Eckert, Spong, Section II. Distances in metres. The bump is evaluated in its
overflow-free logistic form (docs/maths.md §2): on (ρ1, ρ2),
ψ(d) = expit(s(d)) with s(d) = 1/(d − ρ1) − 1/(ρ2 − d), and with strict inequalities so that
ψ(ρ1) = 1 and ψ(ρ2) = 0 exactly (the printed closed interval gives ψ(ρ1) = 0 in IEEE arithmetic).
All functions are pure and accept arrays of any shape.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


_TINY = 1e-150  # [m] floor of the knot distances: 1/_TINY² stays finite, exp(∓1/_TINY) is 0/∞


def bump_terms(d: FloatArray, rho1: float, rho2: float) -> tuple[FloatArray, FloatArray]:
    """(ψ(d), ψ'/ψ(d)) of (II.1) in one pass, for the hot path; call under np.errstate(over=...).

    With a = max(d − ρ1, tiny), b = max(ρ2 − d, tiny) and s = 1/a − 1/b:
    ψ = 1/(1 + e^{−s}), 1 − ψ = 1/(1 + e^{s}) (no cancellation) and
    ψ'/ψ = −(1 − ψ)(1/a² + 1/b²). Outside (ρ1, ρ2) this gives ψ = 1 or 0 exactly, ψ'/ψ = 0 for
    d ≤ ρ1 and a huge negative number (−1e300, "no edge") for d ≥ ρ2.
    """
    ia = 1.0 / np.maximum(d - rho1, _TINY)
    ib = 1.0 / np.maximum(rho2 - d, _TINY)
    s = ia - ib
    psi = 1.0 / (1.0 + np.exp(-s))
    one_minus_psi = 1.0 / (1.0 + np.exp(s))
    return psi, -one_minus_psi * (ia * ia + ib * ib)


def bump_value(d: FloatArray, rho1: float, rho2: float) -> FloatArray:
    """ψ(d) alone, in the same arithmetic as bump_terms (hot path; needs np.errstate)."""
    s = 1.0 / np.maximum(d - rho1, _TINY) - 1.0 / np.maximum(rho2 - d, _TINY)
    return 1.0 / (1.0 + np.exp(-s))


def bump(d: npt.ArrayLike, rho1: float, rho2: float) -> FloatArray:
    """ψ(d) of (II.1): 1 for d ≤ ρ1, smooth logistic step on (ρ1, ρ2), 0 for d ≥ ρ2."""
    with np.errstate(over="ignore"):
        return bump_value(np.asarray(d, dtype=float), rho1, rho2)


def bump_derivative(d: npt.ArrayLike, rho1: float, rho2: float) -> FloatArray:
    """ψ'(d) = −ψ(1−ψ)[(d−ρ1)⁻² + (ρ2−d)⁻²] [1/m] (derivative of II.1), 0 outside (ρ1, ρ2)."""
    with np.errstate(over="ignore"):
        psi, log_slope = bump_terms(np.asarray(d, dtype=float), rho1, rho2)
    return psi * log_slope


def bump_log_derivative(d: npt.ArrayLike, rho1: float, rho2: float) -> FloatArray:
    """ψ'/ψ (d) = −(1−ψ)[(d−ρ1)⁻² + (ρ2−d)⁻²] [1/m]: finite for d < ρ2, ≈ −1/(ρ2−d)² near ρ2.

    0 for d ≤ ρ1 and −inf for d ≥ ρ2 (no edge). This is the per-edge log barrier that keeps a
    bridge alive (docs/maths.md §3.4).
    """
    d = np.asarray(d, dtype=float)
    with np.errstate(over="ignore"):
        log_slope = bump_terms(d, rho1, rho2)[1]
    return np.where(d >= rho2, -np.inf, log_slope)


def pairwise_distances(xy: npt.ArrayLike) -> FloatArray:
    """(..., N, 2) positions [m] → (..., N, N) Euclidean distances [m]."""
    xy = np.asarray(xy, dtype=float)
    diff = xy[..., :, None, :] - xy[..., None, :, :]
    return np.sqrt(np.sum(diff * diff, axis=-1))


def weight_matrix(xy: npt.ArrayLike, rho1: float, rho2: float) -> FloatArray:
    """w_ij = ψ(d_ij) for i ≠ j, 0 on the diagonal (II.1)."""
    xy = np.asarray(xy, dtype=float)
    w = bump(pairwise_distances(xy), rho1, rho2)
    n = xy.shape[-2]
    w[..., np.arange(n), np.arange(n)] = 0.0
    return w


def laplacian(w: npt.ArrayLike) -> FloatArray:
    """Weighted graph Laplacian L = diag(W·1) − W (Section II)."""
    w = np.asarray(w, dtype=float)
    return np.sum(w, axis=-1)[..., :, None] * np.eye(w.shape[-1]) - w


def algebraic_connectivity(lap: npt.ArrayLike) -> float:
    """λ2(L), the second-smallest Laplacian eigenvalue; 0 iff the graph is disconnected."""
    return float(np.linalg.eigvalsh(np.asarray(lap, dtype=float))[1])


def fiedler_vector(lap: npt.ArrayLike) -> FloatArray:
    """Unit eigenvector of λ2(L) (sign arbitrary)."""
    _, vecs = np.linalg.eigh(np.asarray(lap, dtype=float))
    return vecs[:, 1]


def lambda2_of_positions(xy: npt.ArrayLike, rho1: float, rho2: float) -> float:
    """λ2 of the bump-weighted graph on the given positions [m]."""
    return algebraic_connectivity(laplacian(weight_matrix(xy, rho1, rho2)))


def orthonormal_complement(n: int) -> FloatArray:
    """A P ∈ R^{n×(n−1)} with Pᵀ1 = 0 and PᵀP = I (Helmert basis), as required by (II.2)."""
    p = np.zeros((n, n - 1))
    for j in range(1, n):
        p[:j, j - 1] = 1.0 / np.sqrt(j * (j + 1))
        p[j, j - 1] = -j / np.sqrt(j * (j + 1))
    return p


def reduced_laplacian(lap: npt.ArrayLike, p: npt.ArrayLike | None = None) -> FloatArray:
    """M = PᵀLP (II.2): its eigenvalues are the N−1 largest eigenvalues of L."""
    lap = np.asarray(lap, dtype=float)
    p = orthonormal_complement(lap.shape[-1]) if p is None else np.asarray(p, dtype=float)
    return p.T @ lap @ p


def det_reduced_laplacian(lap: npt.ArrayLike) -> float:
    """det M = Π_{i≥2} λ_i(L) = N · (any principal (N−1)-minor of L) (matrix-tree theorem)."""
    lap = np.asarray(lap, dtype=float)
    n = lap.shape[-1]
    sign, logdet = np.linalg.slogdet(lap[1:, 1:])
    return float(n * sign * np.exp(logdet)) if sign > 0 else 0.0
