"""Compiled kernels of the tick's hot path (numba): the control terms (λ2: agent.core.spectrum).

A tick of one agent is ~100 numpy calls on 6×6 arrays, so call overhead, not arithmetic, sets
its cost (docs/runtime-facts.md §6). These kernels do the arithmetic of the numpy control law
(agent.core.graph and the formulas frozen in tests/reference_law.py), element by element in
one compiled loop per agent. They are the production path of `fleet_tick` (and so of
`fiedler agent` and `fiedler simulate`); tests/reference_tick.py keeps the numpy
implementation and tests/test_kernels.py checks both agree to ~1e-12. The simulator's own
kernels (delivery, world step, det M) are in agent.sim.kernels.

Compilation: `cache=True`, into NUMBA_CACHE_DIR; the CLI sets it (unless the user did) to a
directory the project controls, ~/.cache/fiedler/numba (agent/runtime/jit_cache.py).
Several processes compiling the same cache at once race (numba #4807, #10128), so
`fiedler run` calls `warm()` once before it spawns agents, unless agent/runtime/jit_cache.py's
marker says the cache already holds this code for this config and machine; every later
process loads the cache (~0.3 s). Every argument is passed on each call (omitted defaults
cost ~70 µs of dispatch, docs/runtime-facts.md §6).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from fiedler.agent.core.spectrum import (  # re-exported: the tick's callers use kernels.*
    linkstate_estimate,
    tracked_lambda2,
    view_lambda2,
)

_TINY = 1e-150  # as agent.core.graph._TINY
R2_CLAMP = 1.0001  # as R2_CLAMP of tests/reference_law.py (d² ≥ 1.0001 r², IV.15)
TAU_EPS = 1e-9  # [m/s] ‖τ‖ below which the heading is undefined (as reference_law.TAU_EPS)


@numba.njit(cache=True, inline="always")
def _bump(d: float, rho1: float, rho2: float) -> float:
    """ψ(d) (II.1), the logistic form of graph.bump_value."""
    s = 1.0 / max(d - rho1, _TINY) - 1.0 / max(rho2 - d, _TINY)
    return 1.0 / (1.0 + math.exp(-s))


@numba.njit(cache=True, inline="always")
def _log_slope(d: float, rho1: float, rho2: float) -> float:
    """ψ'/ψ (d) as graph.bump_terms: −(1 − ψ)(1/a² + 1/b²)."""
    ia = 1.0 / max(d - rho1, _TINY)
    ib = 1.0 / max(rho2 - d, _TINY)
    one_minus_psi = 1.0 / (1.0 + math.exp(ia - ib))
    return -one_minus_psi * (ia * ia + ib * ib)


@numba.njit(cache=True)
def _inverse_diagonal(a: np.ndarray, m: int, out: np.ndarray) -> None:
    """out[:m] = diag(A⁻¹) of the SPD m×m block of A (Cholesky A = LLᵀ, diag = Σ (L⁻¹)²)."""
    for j in range(m):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        ljj = math.sqrt(s)
        a[j, j] = ljj
        for i in range(j + 1, m):
            t = a[i, j]
            for k in range(j):
                t -= a[i, k] * a[j, k]
            a[i, j] = t / ljj
    # L⁻¹ column by column (forward substitution), accumulating squares per row of L⁻ᵀ
    col = np.empty(m)
    for j in range(m):
        out[j] = 0.0
    for c in range(m):
        for i in range(m):
            col[i] = 0.0
        col[c] = 1.0 / a[c, c]
        for i in range(c + 1, m):
            t = 0.0
            for k in range(c, i):
                t -= a[i, k] * col[k]
            col[i] = t / a[i, i]
        # (A⁻¹)_cc = Σ_i (L⁻¹)_ic²
        s = 0.0
        for i in range(c, m):
            s += col[i] * col[i]
        out[c] = s


@numba.njit(cache=True)
def all_finite(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> bool:
    """Every entry of the three arrays finite (the tick's usual case), without a warning."""
    s = 0.0  # x·0 is NaN for ±inf and NaN: one non-finite entry makes the sum NaN
    for x in a.ravel():
        s += x * 0.0
    for x in b.ravel():
        s += x * 0.0
    for x in c.ravel():
        s += x * 0.0
    return s == 0.0


# Columns of tick_terms' packed output, one row per agent.
V, OMEGA, E_THETA, TAU_SAT, TAU_C, TAU_A, TAU_F, TAU, BETA2, N_NB = 0, 1, 2, 3, 5, 7, 9, 11, 13, 14
N_OUT = 15
LAW_CACHE_PEERS = 64  # neighbours an agent's cached pair weights hold at most (B·64² floats)
NO_LAW_CACHE = (np.zeros(0, dtype=np.int64), np.zeros((0, 0), dtype=np.int64),
                np.zeros((0, 0, 2)), np.zeros((0, 0, 0)))


def law_cache(n_agents: int, n_peers: int) -> tuple:
    """tick_terms' cache of B agents' neighbour pair weights (none yet): between deliveries
    an agent's peers have not moved, so their ψ need not be computed again."""
    k = min(n_peers, LAW_CACHE_PEERS)
    return (np.full(n_agents, -1, dtype=np.int64), np.zeros((n_agents, k), dtype=np.int64),
            np.zeros((n_agents, k, 2)), np.zeros((n_agents, k, k)))


@numba.njit(cache=True, inline="always")
def _avoid(dx: float, dy: float, d2: float, k_a: float, rr: float, big_rr: float,
           clamp: float) -> tuple[float, float]:
    """−k_a a_kj (x_k − x_j) of IV.15 (reference_law.avoidance_coefficients), one pair."""
    if not d2 < big_rr:
        return 0.0, 0.0
    d2c = max(d2, clamp)
    coef = -k_a * (4.0 * (big_rr - rr) * (d2c - big_rr) / (d2c - rr) ** 3)
    return coef * dx, coef * dy


@numba.njit(cache=True)
def tick_terms(
    own: np.ndarray,  # (B, 3) [m, m, rad]
    peer_xy: np.ndarray,  # (B, M, 2)
    valid: np.ndarray,  # (B, M) bool
    obstacles: np.ndarray,  # (B, K, 2), non-finite rows ignored
    lam_used: np.ndarray,  # (B,) λ2 the law uses
    goals: np.ndarray,  # (B, 2)
    formation_gain: np.ndarray,  # (B,) −k_f where a goal exists, else 0
    released: np.ndarray,  # (B,) bool
    own_ok: np.ndarray,  # (B,) bool: own pose usable
    movable: np.ndarray,  # (B,) bool: not pinned
    trusted: np.ndarray,  # (B,) bool: the estimate may be acted on
    tau_c_in: np.ndarray,  # (B, 2) τ_c of the centralized laws (used unless decentralized)
    beta_in: np.ndarray,  # (B,)
    decentralized: bool,
    induced: bool,
    rho1: float,
    rho2: float,
    r: float,
    R: float,
    k_c: float,
    k_a: float,
    alpha_bar: float,
    lambda_floor: float,
    weight_floor: float,
    k_p: float,
    K_theta: float,
    v_max: float,
    omega_max: float,
    v_sign: float,
    cache: tuple,  # law_cache(B, M), or NO_LAW_CACHE
) -> np.ndarray:
    """The control step of B agents after the estimate (IV.3, IV.7–IV.9, IV.14–IV.20).

    τ_k = −k_c β2(λ2) g_k − k_f (x_k − x_kd) − k_a ∇V_a, then (v, ω). Only valid peers with
    d_kj < ρ2 are neighbours, and G_k is grounded at k over them (induced) or a star. Returns
    (B, N_OUT): v, ω, e_θ, τ saturated to v_max (zero unless moving), τ_c, τ_a, τ_f, τ, β2, |N_k|.
    With a law_cache, an agent whose neighbours and their positions are those of its last call
    takes their pair weights from it (the same bits: ψ of the same positions).
    """
    n_b, n_m = valid.shape
    n_k = obstacles.shape[1]
    out = np.zeros((n_b, N_OUT))
    nbr = np.empty(n_m, dtype=np.int64)
    dk = np.empty(n_m)
    lap = np.empty((n_m, n_m))
    inv_diag = np.empty(n_m)
    w_k = np.empty(n_m)
    rr, big_rr = r * r, R * R
    clamp = R2_CLAMP * rr
    c_n, c_nbr, c_xy, c_off = cache
    cached = c_n.shape[0] == n_b
    for b in range(n_b):
        ox, oy = own[b, 0], own[b, 1]
        ax, ay = 0.0, 0.0
        m = 0
        for j in range(n_m):
            if not valid[b, j]:
                continue
            dx, dy = ox - peer_xy[b, j, 0], oy - peer_xy[b, j, 1]
            d2 = dx * dx + dy * dy
            px, py = _avoid(dx, dy, d2, k_a, rr, big_rr, clamp)
            ax += px
            ay += py
            d = math.sqrt(d2)
            if d < rho2:
                nbr[m] = j
                dk[m] = d
                m += 1
        for q in range(n_k):
            dx, dy = ox - obstacles[b, q, 0], oy - obstacles[b, q, 1]
            d2 = dx * dx + dy * dy
            if math.isfinite(d2):
                px, py = _avoid(dx, dy, d2, k_a, rr, big_rr, clamp)
                ax += px
                ay += py
        cx, cy = tau_c_in[b, 0], tau_c_in[b, 1]
        g = beta_in[b]
        if decentralized:
            lam = max(lam_used[b], lambda_floor)
            g = min(1.0 - (alpha_bar * alpha_bar) / (lam * lam), 0.0)
            cx, cy = 0.0, 0.0
            if induced and m > 0:
                # L grounded at k: diag(w_k + W_nn·1) − W_nn over the neighbours (IV.8–IV.9)
                for i in range(m):
                    w_k[i] = max(_bump(dk[i], rho1, rho2), weight_floor)
                keep = cached and m <= c_off.shape[1]
                same = keep and c_n[b] == m
                for i in range(m if same else 0):
                    j = nbr[i]
                    if (c_nbr[b, i] != j or c_xy[b, i, 0] != peer_xy[b, j, 0]
                            or c_xy[b, i, 1] != peer_xy[b, j, 1]):
                        same = False
                        break
                for i in range(m):
                    xi, yi = peer_xy[b, nbr[i], 0], peer_xy[b, nbr[i], 1]
                    for j in range(i + 1, m):
                        if same:
                            w = c_off[b, i, j]
                        else:
                            ex, ey = xi - peer_xy[b, nbr[j], 0], yi - peer_xy[b, nbr[j], 1]
                            w = _bump(math.sqrt(ex * ex + ey * ey), rho1, rho2)
                            if keep:
                                c_off[b, i, j] = w
                        lap[i, j] = -w
                        lap[j, i] = -w
                if keep and not same:
                    c_n[b] = m
                    for i in range(m):
                        c_nbr[b, i] = nbr[i]
                        c_xy[b, i, 0] = peer_xy[b, nbr[i], 0]
                        c_xy[b, i, 1] = peer_xy[b, nbr[i], 1]
                for i in range(m):
                    s = w_k[i]
                    for j in range(m):
                        if j != i:
                            s -= lap[i, j]
                    lap[i, i] = s
                _inverse_diagonal(lap, m, inv_diag)
            for i in range(m):
                lev = w_k[i] * inv_diag[i] if induced else 1.0
                if lev > 0.0:
                    j = nbr[i]
                    c = (-k_c * g) * (lev * _log_slope(dk[i], rho1, rho2) / max(dk[i], 1e-12))
                    cx += c * (ox - peer_xy[b, j, 0])
                    cy += c * (oy - peer_xy[b, j, 1])
        fx = formation_gain[b] * (ox - goals[b, 0])
        fy = formation_gain[b] * (oy - goals[b, 1])
        tx, ty = cx + fx + ax, cy + fy + ay
        row = out[b]
        row[TAU_C], row[TAU_C + 1] = cx, cy
        row[TAU_A], row[TAU_A + 1] = ax, ay
        row[TAU_F], row[TAU_F + 1] = fx, fy
        row[TAU], row[TAU + 1] = tx, ty
        row[BETA2] = g
        row[N_NB] = m
        if not (released[b] and own_ok[b] and movable[b] and trusted[b]):
            continue  # holds still
        norm = math.hypot(tx, ty)  # IV.18–IV.20 (reference_law.unicycle_command)
        if norm > TAU_EPS:
            e = _wrap(own[b, 2] - math.atan2(ty, tx))
            row[V] = max(-v_max, min(v_max, v_sign * k_p * math.cos(e) * norm))
            row[OMEGA] = max(-omega_max, min(omega_max, -K_theta * e))
            row[E_THETA] = e
        if math.isfinite(norm):
            scale = v_max / norm if norm > v_max else 1.0
            row[TAU_SAT], row[TAU_SAT + 1] = tx * scale, ty * scale
    return out


@numba.njit(cache=True, inline="always")
def _wrap(a: float) -> float:
    w = math.atan2(math.sin(a), math.cos(a))
    return math.pi if w == -math.pi else w


def warm(tracked: bool = False) -> None:
    """Compile (or load from the cache) the kernels with the argument types the tick uses:
    those an agent needs (tick, λ2 of a view); agent.sim.kernels.warm adds the simulator's.

    tracked: also the tracked λ2 of views of TRACK_FROM robots and more. Its first compile
    takes ~15 s (numba links and optimises its whole call tree), so only fleets that use it
    pay it: `fiedler run`'s warm-up reaches it through the stage of such a fleet.
    """
    own = np.zeros((1, 3))
    xy = np.array([[[0.5, 0.0], [0.0, 0.5]]])
    ok = np.ones((1, 2), dtype=np.bool_)
    one = np.ones(1)
    yes = np.ones(1, dtype=np.bool_)
    all_finite(own, xy, own)
    tick_terms(own, xy, ok, np.zeros((1, 0, 2)), one, np.zeros((1, 2)), one,
               yes, yes, yes, yes, np.zeros((1, 2)), one, True, True,
               0.7, 2.3, 0.4, 0.9, 1.0, 1.0, 0.5, 0.05, 1e-12, 1.0, 1.0, 0.3, 1.0, 1.0,
               NO_LAW_CACHE)
    view_lambda2(np.zeros((1, 3, 2)), np.ones((1, 3), dtype=np.bool_), 0.7, 2.3)
    linkstate_estimate(np.zeros((1, 3, 2)), np.zeros((1, 3), dtype=np.int64), 0, 1, 0.7, 2.3,
                       np.zeros(1, dtype=np.bool_), 1e-6, 16, 32)
    if not tracked:
        return
    from fiedler.agent.core.linkstate import tracker_state  # (linkstate imports this module)

    five = np.array([[[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.5, 0.0], [2.0, 0.0]]])
    for keep in (True, False):  # the kept graph's kernels, and those computing it each call
        state = tracker_state(1, 5, keep, keep)
        for _ in range(2):  # the full solve, then a tracked one
            tracked_lambda2(five, np.ones((1, 5), dtype=np.bool_), 0.7, 2.3, 1e-6, 6, state)
