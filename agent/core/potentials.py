"""Formation (IV.14) and collision-avoidance (IV.15–IV.16) potentials and their gradients.

Poonawala, Satici, Eckert, Spong, Section IV-C/D; the avoidance potential is that of their
reference [9]: V_aij = (min{0, (d² − R²)/(d² − r²)})², V_a = Σ_i Σ_{j≠i} ½ V_aij (the printed
upper limit N − 1 is a typo for N). Each pair appears twice with ½, so (algorithm.md §5)

    ∇_{x_k} V_a = Σ_{j: d_kj < R} 4(R² − r²)(d² − R²)/(d² − r²)³ (x_k − x_j).

Inside d ≤ r the formula turns attractive; d² is clamped at 1.0001 r² so a discrete-time
overshoot keeps repelling. Batched over agents (leading axis B).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

R2_CLAMP = 1.0001  # d² ≥ 1.0001 r²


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
