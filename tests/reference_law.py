"""Reference (numpy) control law: the formulas the compiled tick replaced, for tests only.

Poonawala, Satici, Eckert, Spong. agent.core.kernels.tick_terms computes the same terms element
by element in one compiled loop; tests/reference_tick.py assembles these functions into the
numpy tick that tests/test_kernels.py compares the production tick with, and
tests/test_connectivity.py, test_potentials.py and test_unicycle.py check them against the
paper (finite differences, limits, signs). No production code imports this module.

Decentralized connectivity (IV.3, Section IV-A). The direction is a gradient of
log det M = log det(PᵀLP); by (IV.8) its closed form needs no P (docs/maths.md §3.2):

    g_k = tr(M_k⁻¹ ∂M_k/∂x_k) = Σ_{j∈N_k} R_kj ψ'(d_kj) (x_k − x_j)/d_kj,

with R_kj = 2γ_kj the effective resistance between k and j in G_k. Near ρ2 a plain inverse of
M silently loses the barrier (cond(M) ≈ 1e17; it even flips its sign), so each term is
[w_kj R_kj] · (ψ'/ψ)(d_kj) · (x_k − x_j)/d_kj: the edge leverage w·R ∈ (0, 1] comes from the
Laplacian grounded at k with the k–j weights clipped at `weight_floor`, and ψ'/ψ is finite and
exact up to ρ2 (docs/maths.md §3.4).

Avoidance (IV.15–IV.16, Section IV-D), the potential of the paper's reference [9]:
V_aij = (min{0, (d² − R²)/(d² − r²)})², V_a = Σ_i Σ_{j≠i} ½ V_aij (the printed upper limit
N − 1 is a typo for N). Each pair appears twice with ½, so (docs/maths.md §5)

    ∇_{x_k} V_a = Σ_{j: d_kj < R} 4(R² − r²)(d² − R²)/(d² − r²)³ (x_k − x_j).

Inside d ≤ r the formula turns attractive; d² is clamped at 1.0001 r² so a discrete-time
overshoot keeps repelling.

Unicycle map (IV.18–IV.20), with the sign of IV.20 corrected (docs/maths.md §5,
docs/decisions.md): the printed v = −k_p cos(e_θ)‖τ‖ drives every robot backwards.

Arrays carry a leading batch axis B (one row per agent), as in the tick.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import numpy.typing as npt
from fiedler.agent.core.graph import bump_terms
from fiedler.agent.core.unicycle import wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

R2_CLAMP = 1.0001  # d² ≥ 1.0001 r² (agent.core.kernels.R2_CLAMP)
TAU_EPS = 1e-9  # [m/s] below this ‖τ‖ the heading is undefined: hold still


# -- connectivity (IV.3, IV.7–IV.9) ------------------------------------------------------------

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


# -- formation and avoidance (IV.14–IV.16) ---------------------------------------------------

def formation_gradient(x_k: FloatArray, x_goal: FloatArray) -> FloatArray:
    """∇_{x_k} V_fk = x_k − x_kd for V_fk = ½‖x_k − x_kd‖² (IV.14)."""
    return x_k - x_goal


def avoidance_coefficients(d2: FloatArray, mask: BoolArray, r: float, R: float) -> FloatArray:
    """Per-pair weights a_kj of ∇_{x_k} V_a = Σ_j a_kj (x_k − x_j) (IV.15); d2 = d_kj² [m²].

    a_kj = 4(R² − r²)(d² − R²)/(d² − r²)³ for d < R (negative: repulsive), else 0.
    """
    d2c = np.maximum(d2, R2_CLAMP * r * r)
    coef = 4.0 * (R * R - r * r) * (d2c - R * R) / (d2c - r * r) ** 3
    return np.where(mask & (d2 < R * R), coef, 0.0)


def avoidance_gradient(
    x_k: FloatArray, peer_xy: FloatArray, peer_mask: BoolArray, r: float, R: float
) -> FloatArray:
    """∇_{x_k} V_a (IV.15–IV.16) over valid peers; x_k (B, 2), peer_xy (B, m, 2) → (B, 2).

    The coefficient is negative for r < d < R, so −k_a ∇V_a pushes k away from j.
    """
    rel = x_k[:, None, :] - peer_xy
    coef = avoidance_coefficients(np.sum(rel * rel, axis=-1), peer_mask, r, R)
    return np.sum(coef[..., None] * rel, axis=-2)


def avoidance_potential(xy: FloatArray, r: float, R: float) -> float:
    """V_a(x) for a whole configuration (N, 2) (IV.15); used to check the gradient."""
    xy = np.asarray(xy, dtype=float)
    diff = xy[:, None, :] - xy[None, :, :]
    d2 = np.sum(diff * diff, axis=-1)
    n = xy.shape[0]
    off = ~np.eye(n, dtype=bool)
    val = np.where(off & (d2 < R * R), (d2 - R * R) / (np.where(off, d2, 2 * r * r) - r * r), 0.0)
    return float(0.5 * np.sum(np.minimum(val, 0.0) ** 2))


# -- unicycle map (IV.18–IV.20) --------------------------------------------------------------

def unicycle_command(
    tau_x: float,
    tau_y: float,
    theta: float,
    *,
    k_p: float,
    K_theta: float,
    v_max: float,
    omega_max: float,
    v_sign: float = 1.0,
) -> tuple[float, float, float]:
    """IV.18–IV.20: (τ, θ) → (v, ω, e_θ), with the corrected sign and saturation.

    θ_d = atan2(τ_y, τ_x) (IV.18); e_θ = wrap(θ − θ_d) ∈ (−π, π]; v = v_sign·k_p cos(e_θ)‖τ‖
    (IV.20; v_sign = +1 is the corrected law, −1 the printed one, kept only for the negative
    test); ω = −K_θ e_θ; |v| ≤ v_max, |ω| ≤ omega_max. With ‖τ‖ ≈ 0 (or NaN) the heading is
    undefined and the robot holds still.
    """
    norm = math.hypot(tau_x, tau_y)
    if not norm > TAU_EPS:  # also catches NaN
        return 0.0, 0.0, 0.0
    e_theta = wrap_angle(theta - math.atan2(tau_y, tau_x))
    v = max(-v_max, min(v_max, v_sign * k_p * math.cos(e_theta) * norm))
    omega = max(-omega_max, min(omega_max, -K_theta * e_theta))
    return v, omega, e_theta
