"""Decentralized λ2 estimator of Yang et al. (power iteration + PI average consensus).

Reference [8] of Poonawala et al.; equations and the conditions below are from docs/maths.md §1
(derived and checked numerically there). Agent i holds s_i = (y_i, z¹_i, z²_i, ω¹_i, ω²_i):

    ẏ_i  = −k1 z¹_i − k2 Σ_j a_ij (y_i − y_j) − k3 (z²_i − 1) y_i                 (power iteration)
    ż^q_i = γ(u^q_i − z^q_i) − K_P Σ_j c_ij (z^q_i − z^q_j) + K_I Σ_j c_ij (ω^q_i − ω^q_j)
    ω̇^q_i = −K_I Σ_j c_ij (z^q_i − z^q_j),        u¹ = y, u² = y²               (PI consensus)
    λ̂2,i = (k3/k2)(1 − z²_i)

a_ij = ψ(d_ij) are the controller's bump weights; c_ij the consensus-graph weights (§1.6). The two
K_I terms have opposite signs (otherwise the PI block is a saddle). With exact averages the
estimate converges to min(λ2, k1/k2, k3/k2), and the mean mode needs γ > k2 λ2, hence the checks
in `validate_gains`. Discretized by forward Euler; arrays are batched over agents (axis B).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from fiedler.agent.core.graph import bump

FloatArray = npt.NDArray[np.float64]

STATE_SIZE = 5  # (y, z1, z2, w1, w2)


class EstimatorGainError(ValueError):
    """Estimator gains that violate a convergence condition; the message says which and why."""


@dataclass(frozen=True, slots=True)
class EstimatorGains:
    """Gains of the Yang et al. estimator (docs/maths.md §1.3 recommended set by default)."""

    k1: float = 14.0
    k2: float = 2.0
    k3: float = 14.0
    gamma: float = 20.0
    K_P: float = 25.0
    K_I: float = 15.0


def pi_step_bound(gains: EstimatorGains, mu_max: float, samples: int = 400) -> float:
    """Largest forward-Euler step [s] for which every PI-consensus mode is stable (§1.4).

    On a consensus eigenvalue μ the (z, ω) block is [[−γ − K_P μ, K_I μ], [−K_I μ, 0]]; Euler is
    stable iff |1 + dt s| < 1 for its eigenvalues s, i.e. dt < −2 Re s / |s|². Evaluated on
    μ ∈ [0, μ_max].
    """
    mu = np.linspace(0.0, mu_max, samples)
    a = -gains.gamma - gains.K_P * mu
    b = gains.K_I * mu
    disc = a * a - 4.0 * b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        complex_bound = np.where(b > 0, -a / (b * b), np.inf)
        real_max = (np.abs(a) + np.sqrt(np.maximum(disc, 0.0))) / 2.0
        real_bound = 2.0 / real_max
    return float(np.min(np.where(disc < 0, complex_bound, real_bound)))


def validate_gains(
    gains: EstimatorGains, *, dt: float, lambda2_max: float, lambda_max: float
) -> None:
    """Raise EstimatorGainError unless the gains meet the conditions of docs/maths.md §1.2/§1.4.

    lambda2_max bounds λ2 (≤ N for bump weights), lambda_max bounds λ_N of both the Laplacian and
    the consensus graph (≤ N, and ≤ 2·max degree). dt is the estimator's Euler step [s].
    """
    g = gains
    problems = []
    if g.k1 / g.k2 <= lambda2_max:
        problems.append(
            f"k1/k2 = {g.k1 / g.k2:.3g} must exceed the largest possible λ2 ({lambda2_max:.3g}); "
            "otherwise the estimate saturates at k1/k2 and switches the controller off"
        )
    if g.k3 / g.k2 <= lambda2_max:
        problems.append(
            f"k3/k2 = {g.k3 / g.k2:.3g} must exceed the largest possible λ2 ({lambda2_max:.3g}); "
            "otherwise y collapses and the estimate sticks at k3/k2 (an over-estimate)"
        )
    if g.gamma <= g.k2 * lambda2_max:
        problems.append(
            f"γ = {g.gamma:.3g} must exceed k2·λ2,max = {g.k2 * lambda2_max:.3g}; "
            "otherwise the mean mode of (ȳ, z̄¹) oscillates (limit cycle)"
        )
    bound = pi_step_bound(g, lambda_max)
    if dt >= bound:
        problems.append(
            f"Euler step {dt * 1e3:.3g} ms is above the PI-consensus stability bound "
            f"{bound * 1e3:.3g} ms (γ, K_P, K_I = {g.gamma}, {g.K_P}, {g.K_I}; "
            f"μ ≤ {lambda_max:.3g}); "
            "raise estimator.substeps or lower the gains"
        )
    if dt * (g.k2 * lambda_max + g.k1) > 1.0:
        problems.append(
            f"dt·(k2·λ_N + k1) = {dt * (g.k2 * lambda_max + g.k1):.3g} must be ≤ 1 for the "
            "power iteration; raise estimator.substeps"
        )
    if problems:
        raise EstimatorGainError("estimator gains rejected:\n  - " + "\n  - ".join(problems))


def initial_estimator_state(rng: np.random.Generator) -> FloatArray:
    """s(0) = (y, y, y², 0, 0) with y ~ U(−1, 1) (§1.2: y = 0 or constant y never escapes)."""
    y = rng.uniform(-1.0, 1.0)
    return np.array([y, y, y * y, 0.0, 0.0])


def consensus_weights(
    d: FloatArray,
    rho1: float,
    rho2: float,
    mode: Literal["smooth", "binary", "weighted"],
    consensus_rho1: float,
) -> FloatArray:
    """c_ij of the PI-consensus graph (§1.6): smooth near-binary ψ(d; ρ2 − 0.3, ρ2) by default."""
    if mode == "weighted":
        return bump(d, rho1, rho2)
    if mode == "binary":
        return np.where(d < rho2, 1.0, 0.0)
    return bump(d, consensus_rho1, rho2)


def estimator_matrices(gains: EstimatorGains) -> tuple[FloatArray, FloatArray]:
    """Constant matrices (A, C) with ṡ = s·A + lap·C + (−k3 y z², 0, γ y², 0, 0) + (k3 y, …).

    lap = Σ_j w_ij (s_i − s_j) per column. Written this way one tick costs a few array calls.
    """
    g = gains
    a = np.zeros((5, 5))
    a[0, 0] = g.k3  # +k3 y   (from −k3 (z2 − 1) y)
    a[1, 0] = -g.k1  # −k1 z1
    a[0, 1], a[1, 1] = g.gamma, -g.gamma  # γ (y − z1)
    a[2, 2] = -g.gamma  # −γ z2 (+γ y² below)
    c = np.zeros((5, 5))
    c[0, 0] = -g.k2
    c[1, 1], c[3, 1] = -g.K_P, g.K_I
    c[2, 2], c[4, 2] = -g.K_P, g.K_I
    c[1, 3] = -g.K_I
    c[2, 4] = -g.K_I
    return a, c


def estimator_step(
    s: FloatArray,
    nb: FloatArray,
    a: FloatArray,
    c: FloatArray,
    gains: EstimatorGains,
    dt: float,
    substeps: int = 1,
    matrices: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Forward-Euler update of every agent's estimator state (Yang et al., docs/maths.md §1.1).

    s: (B, 5) own states; nb: (B, m, 5) neighbours' last received states (held over substeps);
    a, c: (B, m) power-iteration and consensus weights (0 for non-neighbours); dt [s] is the
    control period, split into `substeps` Euler steps.
    """
    mat_a, mat_c = estimator_matrices(gains) if matrices is None else matrices
    h = dt / substeps
    wts = np.empty(nb.shape)
    wts[..., 0] = a
    wts[..., 1:] = c[..., None]
    for _ in range(substeps):
        lap = (wts * (s[:, None, :] - nb)).sum(-2)  # (B, 5): Σ_j w_ij (s_i − s_j)
        ds = s @ mat_a + lap @ mat_c
        y = s[:, 0]
        ds[:, 0] -= gains.k3 * y * s[:, 2]
        ds[:, 2] += gains.gamma * y * y
        s = s + h * ds
    return s


ROUND_MARGIN = 1.5  # γ_eff must exceed the mean mode's growth rate s by this factor
ROUND_RATE_FLOOR = 1.0  # [1/s] s below this (λ̂2 ≈ 0, start-up) is taken as this
ROUND_TICKS_MAX = 16  # ticks one round integrates at most (a longer wait is a late round)


def round_mean_gamma(h: FloatArray, degree: FloatArray, gains: EstimatorGains) -> FloatArray:
    """γ_eff [1/s] of the mean mode over a round of h [s] with neighbours held (§1.2).

    Within a round the neighbours' round-r states are held, so −K_P Σ_j c_ij (z_i − z_j(r))
    anchors z_i to its round start at rate K_P d_i (d_i = Σ_j c_ij): z's mean then moves by
    F = γ/(γ + K_P d_i) · (1 − e^{−(γ + K_P d_i) h}) of (u − z) in a round, γ_eff = −ln(1 − F)/h.
    """
    rate = gains.gamma + gains.K_P * degree
    frac = gains.gamma / rate * -np.expm1(-rate * h)
    return -np.log1p(-frac) / h


def round_ticks(span: int, s_rate: float, degree: float, gains: EstimatorGains,
                dt: float) -> int:
    """Ticks of ODE time a round that spanned `span` ticks integrates (docs/estimators.md, rounds).

    The most k ≤ span with γ_eff(k·dt) ≥ ROUND_MARGIN · s, s = k3 (1 − z²_i) = k2 λ̂2,i the
    mean mode's growth rate: the condition γ > k2 λ2 of §1.2 with the round's held neighbours.
    One tick is always allowed (a single Euler step holds nothing, γ_eff = γ).
    """
    span = min(span, ROUND_TICKS_MAX)
    if span <= 1:
        return 1
    need = ROUND_MARGIN * max(s_rate, ROUND_RATE_FLOOR)
    h = np.arange(2, span + 1) * dt
    ok = round_mean_gamma(h, np.full(h.shape, degree), gains) >= need
    return 1 + int(np.argmin(ok)) if not ok.all() else span


def lambda2_estimate(s: FloatArray, gains: EstimatorGains) -> FloatArray:
    """λ̂2 = (k3/k2)(1 − z²) for each agent (…, 5) → (…)."""
    return (gains.k3 / gains.k2) * (1.0 - s[..., 2])


def centralized_power_iteration_limit(lambda2: float, gains: EstimatorGains) -> float:
    """What the estimator converges to with exact averages: min(λ2, k1/k2, k3/k2) (§1.2)."""
    return min(lambda2, gains.k1 / gains.k2, gains.k3 / gains.k2)

