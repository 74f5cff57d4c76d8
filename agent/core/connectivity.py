"""Connectivity control: the decentralized law IV.3, the centralized law IV.2, Section III.

Poonawala, Satici, Eckert, Spong, Section IV-A/B. The direction of every law is a gradient of
log det M = log det(PᵀLP). By (IV.8) its closed form needs no P (docs/maths.md §3.2):

    g_k = tr(M_k⁻¹ ∂M_k/∂x_k) = Σ_{j∈N_k} R_kj ψ'(d_kj) (x_k − x_j)/d_kj,

with R_kj = 2γ_kj the effective resistance between k and j in G_k. Near ρ2 a plain inverse of M
silently loses the barrier (cond(M) ≈ 1e17; it even flips its sign), so we evaluate each term as
[w_kj R_kj] · (ψ'/ψ)(d_kj) · (x_k − x_j)/d_kj: the edge leverage w·R ∈ (0, 1] comes from the
Laplacian grounded at k with the k–j weights clipped at `weight_floor`, and ψ'/ψ is finite and
exact up to ρ2 (docs/maths.md §3.4).

Arrays carry a leading batch axis B (one row per agent) so the simulator evaluates a whole fleet
in one call; the agent process calls the same functions with B = 1.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt
from fiedler.agent.core.graph import bump, bump_log_derivative, bump_terms

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def grounded_leverage(w_k: FloatArray, w_nn: FloatArray) -> FloatArray:
    """Leverage ℓ_j = w_kj R_kj of every k–j edge of G_k, from L grounded at k (IV.8–IV.9).

    w_k: (B, m) k–j weights (already clipped > 0); w_nn: (B, m, m) neighbour–neighbour weights
    with zero diagonal. Removing node k's row and column from L_k leaves
    L_g = diag(w_k + w_nn·1) − w_nn, positive definite when G_k is connected, and
    R_kj = (L_g⁻¹)_jj. A bridge edge gets ℓ → 1, an edge with a strong parallel path ℓ → 0.
    """
    l_g = -w_nn
    diag = np.einsum("...ii->...i", l_g)  # a writable view of the diagonal
    diag += w_k + w_nn.sum(-1)
    return w_k * np.einsum("...ii->...i", np.linalg.inv(l_g))


def local_leverage(
    psi_kj: FloatArray,
    psi_nn: FloatArray,
    nb_mask: BoolArray,
    *,
    local_graph: Literal["induced", "star"] = "induced",
    weight_floor: float = 1e-12,
) -> FloatArray:
    """Edge leverages of G_k (IV.7) from bump weights; 0 for non-neighbours.

    psi_kj (B, m) = ψ(d_kj); psi_nn (B, m, m) = ψ(d_ij) among the candidates (diagonal ignored);
    nb_mask (B, m) marks N_k. "induced" G_k has every edge among {k} ∪ N_k; "star" only the
    k–j edges, where R_kj = 1/w_kj and every leverage is 1. A non-neighbour is kept as an
    isolated node tied to ground with weight 1, so L_g stays invertible; its leverage is dropped.
    """
    mask = nb_mask.astype(float)
    if local_graph == "star" or nb_mask.shape[-1] == 0:
        return mask
    w_nn = psi_nn * (mask[..., :, None] * mask[..., None, :])
    np.einsum("...ii->...i", w_nn)[...] = 0.0
    w_k = np.where(nb_mask, np.maximum(psi_kj, weight_floor), 1.0)
    return grounded_leverage(w_k, w_nn) * mask


def gradient_coefficients(leverage: FloatArray, log_slope: FloatArray, d: FloatArray) -> FloatArray:
    """Per-edge weights c_kj of g_k = Σ_j c_kj (x_k − x_j): c = ℓ_kj (ψ'/ψ)(d_kj) / d_kj (IV.8)."""
    return leverage * np.where(leverage > 0.0, log_slope, 0.0) / np.maximum(d, 1e-12)


def connectivity_gradient(
    x_k: FloatArray,
    nb_xy: FloatArray,
    nb_mask: BoolArray,
    rho1: float,
    rho2: float,
    *,
    local_graph: Literal["induced", "star"] = "induced",
    weight_floor: float = 1e-12,
) -> tuple[FloatArray, FloatArray]:
    """g_k = ∇_{x_k} log det M_k of the local graph G_k (IV.3a, IV.8), and the leverages.

    x_k: (B, 2); nb_xy: (B, m, 2) candidate neighbours; nb_mask: (B, m) True where j ∈ N_k
    (d_kj < ρ2 and data valid). Returns (g (B, 2) [1/m], leverage (B, m)). g points towards
    the neighbours (ψ' ≤ 0): gradient *ascent* on log det M_k.
    """
    nodes = np.concatenate([x_k[:, None, :], nb_xy], axis=1)
    diff = nodes[:, :, None, :] - nodes[:, None, :, :]
    dist = np.sqrt(np.sum(diff * diff, axis=-1))
    with np.errstate(over="ignore"):
        psi, log_slope = bump_terms(dist, rho1, rho2)
    nb_mask = nb_mask & (dist[:, 0, 1:] < rho2)
    lev = local_leverage(
        psi[:, 0, 1:], psi[:, 1:, 1:], nb_mask, local_graph=local_graph, weight_floor=weight_floor
    )
    coef = gradient_coefficients(lev, log_slope[:, 0, 1:], dist[:, 0, 1:])
    return np.sum(coef[..., None] * diff[:, 0, 1:, :], axis=-2), lev


def connectivity_gain(
    lambda2_hat: npt.ArrayLike, alpha_bar: float, lambda_floor: float
) -> FloatArray:
    """β2 = min{1 − ᾱ²/λ̂2², 0} (IV.3b), with λ̂2 floored so that |β2| ≤ ᾱ²/floor² − 1.

    ᾱ here is a threshold on λ2 (IV.3b), not the det M threshold of IV.2 (docs/decisions.md).
    """
    lam = np.maximum(np.asarray(lambda2_hat, dtype=float), lambda_floor)
    return np.minimum(1.0 - (alpha_bar * alpha_bar) / (lam * lam), 0.0)


def det_gain(det_m: float, alpha_bar: float, alpha_lower: float) -> float:
    """β(x) of IV.2: 4D²(ᾱ² − α²)(D² − ᾱ²)/(D² − α²)³ on (α, ᾱ), else 0 (thresholds on det M)."""
    if not alpha_lower < det_m < alpha_bar:
        return 0.0
    d2, a2, l2 = det_m * det_m, alpha_bar * alpha_bar, alpha_lower * alpha_lower
    return 4.0 * d2 * (a2 - l2) * (d2 - a2) / (d2 - l2) ** 3


def global_logdet_gradient(
    x_k: FloatArray, others_xy: FloatArray, rho1: float, rho2: float, *, weight_floor: float = 1e-12
) -> tuple[FloatArray, float]:
    """∇_{x_k} log det M of the whole graph and det M (Section III, IV.2); centralized.

    x_k: (2,), others_xy: (n, 2) every other robot. Returns (g (2,), det M). The global graph
    must be connected; when it is not, det M = 0 and the gradient is returned as zeros.
    """
    others_xy = np.asarray(others_xy, dtype=float).reshape(-1, 2)
    n = others_xy.shape[0]
    if n == 0:
        return np.zeros(2), 0.0
    rel = x_k[None, :] - others_xy
    d = np.sqrt(np.sum(rel * rel, axis=-1))
    near = (d < rho2) & (d > 0.0)
    d_safe = np.where(d > 0.0, d, 1.0)
    w_k = np.where(near, np.maximum(bump(d_safe, rho1, rho2), weight_floor), 0.0)
    diff = others_xy[:, None, :] - others_xy[None, :, :]
    w_nn = bump(np.sqrt(np.sum(diff * diff, axis=-1)), rho1, rho2)
    w_nn[np.arange(n), np.arange(n)] = 0.0
    l_g = -w_nn
    l_g[np.arange(n), np.arange(n)] = w_k + np.sum(w_nn, axis=-1)
    sign, logdet = np.linalg.slogdet(l_g)
    if sign <= 0 or not np.isfinite(logdet):
        return np.zeros(2), 0.0
    try:
        inv = np.linalg.inv(l_g)
    except np.linalg.LinAlgError:
        return np.zeros(2), 0.0
    lev = w_k * np.diag(inv)
    log_slope = np.where(near, bump_log_derivative(d_safe, rho1, rho2), 0.0)
    coef = np.where(near, lev * log_slope / d_safe, 0.0)
    det_m = float((n + 1) * np.exp(logdet))
    return np.sum(coef[:, None] * rel, axis=0), det_m
