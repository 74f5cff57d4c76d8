"""Centralized connectivity control: the law IV.2 and the Section III ascent of log det M.

Poonawala, Satici, Eckert, Spong, Sections III and IV-B. Both need the whole graph, so the tick
calls them only in the centralized modes (control.mode: centralized, logdet). The decentralized
law IV.3 is computed by agent.core.kernels.tick_terms; its numpy form is frozen in
tests/reference_law.py. With R_kj the effective resistance between k and j, (IV.8) gives

    ∇_{x_k} log det M = Σ_j R_kj ψ'(d_kj) (x_k − x_j)/d_kj,

evaluated as [w_kj R_kj] · (ψ'/ψ)(d_kj) · (x_k − x_j)/d_kj, with the k–j weights clipped at
`weight_floor` (docs/maths.md §3.2–§3.4).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from fiedler.agent.core.graph import bump, bump_log_derivative

FloatArray = npt.NDArray[np.float64]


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
