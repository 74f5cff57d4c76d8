"""Compiled kernels of the tick's hot path (numba): the per-agent control terms and λ2 of a view.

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
) -> np.ndarray:
    """The control step of B agents after the estimate (IV.3, IV.7–IV.9, IV.14–IV.20).

    τ_k = −k_c β2(λ2) g_k − k_f (x_k − x_kd) − k_a ∇V_a, then (v, ω). Only valid peers with
    d_kj < ρ2 are neighbours, and G_k is grounded at k over them (induced) or a star. Returns
    (B, N_OUT): v, ω, e_θ, τ saturated to v_max (zero unless moving), τ_c, τ_a, τ_f, τ, β2, |N_k|.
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
                for i in range(m):
                    xi, yi = peer_xy[b, nbr[i], 0], peer_xy[b, nbr[i], 1]
                    for j in range(i + 1, m):
                        ex, ey = xi - peer_xy[b, nbr[j], 0], yi - peer_xy[b, nbr[j], 1]
                        w = _bump(math.sqrt(ex * ex + ey * ey), rho1, rho2)
                        lap[i, j] = -w
                        lap[j, i] = -w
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


@numba.njit(cache=True)
def _kth_smallest_tridiagonal(diag: np.ndarray, off: np.ndarray, n: int, k: int) -> float:
    """The k-th smallest eigenvalue of the symmetric tridiagonal (diag, off), k ≥ 1, by
    Sturm-count bisection to full precision."""
    lo, hi = math.inf, -math.inf
    for i in range(n):  # Gershgorin: every eigenvalue lies in [lo, hi]
        rad = (abs(off[i - 1]) if i > 0 else 0.0) + (abs(off[i]) if i < n - 1 else 0.0)
        lo = min(lo, diag[i] - rad)
        hi = max(hi, diag[i] + rad)
    lo -= 1e-300 + 1e-15 * abs(lo)
    hi += 1e-300 + 1e-15 * abs(hi)
    scale = max(abs(lo), abs(hi), 1e-300)
    pivmin = 1e-300
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi or hi - lo <= 4e-16 * scale:
            break
        # number of eigenvalues < mid (LDLᵀ pivots of T − mid I)
        count = 0
        q = diag[0] - mid
        if abs(q) < pivmin:
            q = -pivmin
        if q < 0.0:
            count += 1
        for i in range(1, n):
            q = diag[i] - mid - off[i - 1] * off[i - 1] / q
            if abs(q) < pivmin:
                q = -pivmin
            if q < 0.0:
                count += 1
        if count >= k:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


@numba.njit(cache=True, inline="always")
def _fill_laplacian(xy: np.ndarray, b: int, idx: np.ndarray, m: int, rho1: float, rho2: float,
                    a: np.ndarray) -> None:
    """a[:m, :m] ← the bump-weighted Laplacian (II.1–II.2) of view b's nodes idx[:m]."""
    for i in range(m):
        a[i, i] = 0.0
    for i in range(m):
        xi, yi = xy[b, idx[i], 0], xy[b, idx[i], 1]
        for j in range(i + 1, m):
            ex, ey = xi - xy[b, idx[j], 0], yi - xy[b, idx[j], 1]
            w = _bump(math.sqrt(ex * ex + ey * ey), rho1, rho2)
            a[i, j] = -w
            a[j, i] = -w
            a[i, i] += w
            a[j, j] += w


@numba.njit(cache=True)
def _tridiagonalise(a: np.ndarray, m: int, d: np.ndarray, e: np.ndarray, hv: np.ndarray,
                    hb: np.ndarray, p: np.ndarray) -> None:
    """Householder reduction of a[:m, :m] (destroyed) to tridiagonal (d, e); the reflectors
    I − hb[k]·hv[k]hv[k]ᵀ are kept for `_back_transform`."""
    for k in range(m - 2):
        hb[k] = 0.0
        alpha = 0.0
        for i in range(k + 1, m):
            alpha += a[i, k] * a[i, k]
        alpha = math.sqrt(alpha)
        if alpha == 0.0:
            e[k] = 0.0
            d[k] = a[k, k]
            continue
        if a[k + 1, k] > 0.0:
            alpha = -alpha
        v = hv[k]
        for i in range(k + 1, m):
            v[i] = a[i, k]
        v[k + 1] -= alpha
        vnorm2 = 0.0
        for i in range(k + 1, m):
            vnorm2 += v[i] * v[i]
        if vnorm2 == 0.0:
            d[k] = a[k, k]
            e[k] = a[k + 1, k]
            continue
        beta = 2.0 / vnorm2
        hb[k] = beta
        # p = β A v, K = β vᵀp / 2, q = p − K v; A ← A − v qᵀ − q vᵀ
        for i in range(k + 1, m):
            s = 0.0
            for j in range(k + 1, m):
                s += a[i, j] * v[j]
            p[i] = beta * s
        kk = 0.0
        for i in range(k + 1, m):
            kk += v[i] * p[i]
        kk *= 0.5 * beta
        for i in range(k + 1, m):
            p[i] -= kk * v[i]
        for i in range(k + 1, m):
            for j in range(k + 1, m):
                a[i, j] -= v[i] * p[j] + p[i] * v[j]
        d[k] = a[k, k]
        e[k] = alpha
    d[m - 2] = a[m - 2, m - 2]
    e[m - 2] = a[m - 1, m - 2]
    d[m - 1] = a[m - 1, m - 1]


@numba.njit(cache=True)
def view_lambda2(xy: np.ndarray, include: np.ndarray, rho1: float, rho2: float) -> np.ndarray:
    """λ2 of the bump-weighted Laplacian (II.1–II.2) of each agent's included nodes, (B,).

    xy (B, N, 2), include (B, N). Householder tridiagonalisation of the included nodes'
    Laplacian, then bisection: λ2 to ~1e-15·‖L‖. Fewer than two included nodes: 0.
    """
    n_b, n = include.shape
    out = np.zeros(n_b)
    a = np.empty((n, n))
    hv = np.empty((n, n))
    hb = np.empty(n)
    idx = np.empty(n, dtype=np.int64)
    p = np.empty(n)
    d = np.empty(n)
    e = np.empty(n)
    for b in range(n_b):
        m = 0
        for i in range(n):
            if include[b, i]:
                idx[m] = i
                m += 1
        if m < 2:
            continue
        _fill_laplacian(xy, b, idx, m, rho1, rho2, a)
        _tridiagonalise(a, m, d, e, hv, hb, p)
        out[b] = _kth_smallest_tridiagonal(d, e, m, 2)
    return out


TRACK_BLOCK = 2  # Ritz vectors a tracked view keeps: λ2 and λ3, so a double λ2 is certified


@numba.njit(cache=True)
def _inverse_iteration(d: np.ndarray, e: np.ndarray, m: int, sigma: float, y: np.ndarray,
                       other: np.ndarray, orthogonal: bool) -> None:
    """y ← the eigenvector of the tridiagonal (d, e) nearest sigma: three steps of inverse
    iteration, Gaussian elimination with partial pivoting (y ⊥ `other` when `orthogonal`)."""
    u0 = np.empty(m)
    u1 = np.empty(m)
    u2 = np.empty(m)
    mult = np.empty(m)
    swap = np.zeros(m, dtype=np.bool_)
    scale = 0.0
    for i in range(m):
        scale = max(scale, abs(d[i] - sigma) + (abs(e[i]) if i < m - 1 else 0.0))
    tiny = max(scale, 1e-300) * 1e-15
    c0, c1, c2 = d[0] - sigma, (e[0] if m > 1 else 0.0), 0.0
    for i in range(m - 1):  # row i+1 of T − σI: (e[i], d[i+1] − σ, e[i+1])
        l0, l1, l2 = e[i], d[i + 1] - sigma, (e[i + 1] if i + 2 < m else 0.0)
        if abs(l0) > abs(c0):
            swap[i] = True
            c0, c1, c2, l0, l1, l2 = l0, l1, l2, c0, c1, c2
        if abs(c0) < tiny:
            c0 = tiny
        u0[i], u1[i], u2[i] = c0, c1, c2
        mult[i] = l0 / c0
        c0, c1, c2 = l1 - mult[i] * c1, l2 - mult[i] * c2, 0.0
    u0[m - 1] = c0 if abs(c0) >= tiny else tiny
    for i in range(m):  # a start that no eigenvector is orthogonal to, in practice
        y[i] = 1.0 + ((0.6180339887 * (i + 1)) % 1.0)
    for _ in range(3):
        if orthogonal:
            dot = 0.0
            for i in range(m):
                dot += other[i] * y[i]
            for i in range(m):
                y[i] -= dot * other[i]
        for i in range(m - 1):
            if swap[i]:
                y[i], y[i + 1] = y[i + 1], y[i]
            y[i + 1] -= mult[i] * y[i]
        for i in range(m - 1, -1, -1):
            s = y[i]
            if i + 1 < m:
                s -= u1[i] * y[i + 1]
            if i + 2 < m:
                s -= u2[i] * y[i + 2]
            y[i] = s / u0[i]
        norm = 0.0
        for i in range(m):
            norm += y[i] * y[i]
        norm = math.sqrt(norm)
        for i in range(m):
            y[i] /= norm
    if orthogonal:
        dot = 0.0
        for i in range(m):
            dot += other[i] * y[i]
        norm = 0.0
        for i in range(m):
            y[i] -= dot * other[i]
            norm += y[i] * y[i]
        norm = math.sqrt(norm)
        for i in range(m):
            y[i] /= max(norm, 1e-300)


@numba.njit(cache=True)
def _back_transform(hv: np.ndarray, hb: np.ndarray, m: int, y: np.ndarray) -> None:
    """y ← Q y, Q = H_0 ⋯ H_{m−3} the reflectors of `_tridiagonalise` (T's vector → L's)."""
    for k in range(m - 3, -1, -1):
        if hb[k] == 0.0:
            continue
        s = 0.0
        for i in range(k + 1, m):
            s += hv[k, i] * y[i]
        s *= hb[k]
        for i in range(k + 1, m):
            y[i] -= s * hv[k, i]


@numba.njit(cache=True)
def _orthonormal_columns(s: np.ndarray, m: int, cols: int, first: int) -> int:
    """Columns first… of s[:m, :cols] made orthonormal to the earlier ones, ⊥ 1 (each node's
    mean out), and to each other (Gram–Schmidt twice); near-dependent ones dropped. Returns
    how many columns are left."""
    out = first
    for c in range(first, cols):
        mean = 0.0
        for i in range(m):
            mean += s[i, c]
        mean /= m
        norm0 = 0.0
        for i in range(m):
            s[i, c] -= mean
            norm0 += s[i, c] * s[i, c]
        norm0 = math.sqrt(norm0)
        if norm0 < 1e-300:
            continue
        for _ in range(2):
            for q in range(out):
                dot = 0.0
                for i in range(m):
                    dot += s[i, q] * s[i, c]
                for i in range(m):
                    s[i, c] -= dot * s[i, q]
        norm = 0.0
        for i in range(m):
            norm += s[i, c] * s[i, c]
        norm = math.sqrt(norm)
        if norm <= 1e-10 * norm0:
            continue
        for i in range(m):
            s[i, out] = s[i, c] / norm
        out += 1
    return out


@numba.njit(cache=True)
def _jacobi_eigh(g: np.ndarray, n: int, vals: np.ndarray, vecs: np.ndarray) -> None:
    """Eigenpairs of the small symmetric g[:n, :n] (destroyed) by cyclic Jacobi, ascending."""
    for i in range(n):
        for j in range(n):
            vecs[i, j] = 1.0 if i == j else 0.0
    for _ in range(60):
        off = 0.0
        diag = 0.0
        for i in range(n):
            diag += g[i, i] * g[i, i]
            for j in range(i + 1, n):
                off += g[i, j] * g[i, j]
        if off <= 1e-32 * max(diag, 1e-300):
            break
        for p in range(n):
            for q in range(p + 1, n):
                if g[p, q] == 0.0:
                    continue
                theta = (g[q, q] - g[p, p]) / (2.0 * g[p, q])
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    gkp, gkq = g[k, p], g[k, q]
                    g[k, p], g[k, q] = c * gkp - s * gkq, s * gkp + c * gkq
                for k in range(n):
                    gpk, gqk = g[p, k], g[q, k]
                    g[p, k], g[q, k] = c * gpk - s * gqk, s * gpk + c * gqk
                for k in range(n):
                    vkp, vkq = vecs[k, p], vecs[k, q]
                    vecs[k, p], vecs[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    for i in range(n):
        vals[i] = g[i, i]
    for i in range(1, n):  # insertion sort of the pairs
        j = i
        while j > 0 and vals[j - 1] > vals[j]:
            vals[j - 1], vals[j] = vals[j], vals[j - 1]
            for k in range(n):
                vecs[k, j - 1], vecs[k, j] = vecs[k, j], vecs[k, j - 1]
            j -= 1


@numba.njit(cache=True, inline="always")
def _laplacian_times(ei: np.ndarray, ej: np.ndarray, ew: np.ndarray, n_e: int, m: int,
                     x: np.ndarray, c: int, y: np.ndarray, cy: int) -> None:
    """y[:, cy] ← L x[:, c] for the Laplacian of the edge list (ei, ej, ew)[:n_e]."""
    for i in range(m):
        y[i, cy] = 0.0
    for k in range(n_e):
        i, j = ei[k], ej[k]
        t = ew[k] * (x[i, c] - x[j, c])
        y[i, cy] += t
        y[j, cy] -= t


@numba.njit(cache=True, inline="always")
def _certified_lower(th1: float, th2: float, n11: float, n22: float, n12: float, b1: float,
                     b2: float) -> float:
    """A lower bound of λ2 from the Ritz pair (θ1, θ2) with residuals r1, r2 (n11 = r1·r1 …):
    Temple's, λ2 ≥ θ1 − ‖r1‖²/(b1 − θ1) for b1 ≤ λ3, and Lehmann's for the pair, with b2 ≤ λ4,
    which holds when λ2 = λ3 (the sharper of the two; 0 when neither applies)."""
    low = 0.0
    if th1 < b1:
        low = max(low, th1 - n11 / (b1 - th1))
    if th2 < b2:
        a11, a22 = th1 - b2, th2 - b2
        c11, c22 = a11 * a11 + n11, a22 * a22 + n22
        qa = c11 * c22 - n12 * n12
        qb = -(a11 * c22 + a22 * c11)
        if qa > 0.0:
            tau = (-qb + math.sqrt(max(qb * qb - 4.0 * qa * a11 * a22, 0.0))) / (2.0 * qa)
            if tau < 0.0:
                low = max(low, b2 + 1.0 / tau)
    return low


@numba.njit(cache=True)
def tracked_lambda2(xy: np.ndarray, include: np.ndarray, rho1: float, rho2: float, tol: float,
                    iters: int, vec: np.ndarray, ref_xy: np.ndarray, ref_include: np.ndarray,
                    ref_lam: np.ndarray, solved: np.ndarray) -> np.ndarray:
    """λ2 of each view's included nodes (as view_lambda2), within tol·λ2, certified (issue 19).

    Tracking state, (B, …), updated in place: vec (B, TRACK_BLOCK, N) the last Ritz vectors;
    ref_xy (B, N, 2), ref_include (B, N) the graph of the last full solve and ref_lam (B, 2)
    its exact λ3, λ4 (ref_lam[b, 0] < 0: no reference yet). A view whose nodes are the
    reference's starts from its vectors, takes up to `iters` LOBPCG steps on the sparse
    Laplacian and returns the Ritz value θ1 ≥ λ2 once the lower bound (`_certified_lower`,
    with λ3, λ4 ≥ the reference's − ‖L − L_ref‖∞, Weyl) is within tol·θ1. Otherwise, it makes
    view_lambda2's full solve (the same bits), which resets the reference: solved[b] = True.
    """
    n_b, n = include.shape
    out = np.zeros(n_b)
    a = np.empty((n, n))
    hv = np.empty((n, n))
    hb = np.empty(n)
    idx = np.empty(n, dtype=np.int64)
    p = np.empty(n)
    d = np.empty(n)
    e = np.empty(n)
    cap = max(n * (n - 1) // 2, 1)
    ei = np.empty(cap, dtype=np.int64)
    ej = np.empty(cap, dtype=np.int64)
    ew = np.empty(cap)
    row_abs = np.empty(n)
    row_sum = np.empty(n)
    width = 3 * TRACK_BLOCK
    s = np.empty((n, width))
    a_s = np.empty((n, width))
    xs = np.empty((n, TRACK_BLOCK))
    axs = np.empty((n, TRACK_BLOCK))
    ps = np.empty((n, TRACK_BLOCK))
    g = np.empty((width, width))
    vals = np.empty(width)
    cv = np.empty((width, width))
    y1 = np.empty(n)
    y2 = np.empty(n)
    for b in range(n_b):
        solved[b] = False
        m = 0
        for i in range(n):
            if include[b, i]:
                idx[m] = i
                m += 1
        if m < 2:
            ref_lam[b, 0] = -1.0
            continue
        tracked = m > TRACK_BLOCK + 1 and ref_lam[b, 0] >= 0.0
        for i in range(n):
            if include[b, i] != ref_include[b, i]:
                tracked = False
        if tracked:
            # The edges of now and of the reference: L's sparse form and ‖L − L_ref‖∞.
            n_e = 0
            for i in range(m):
                row_abs[i] = 0.0
                row_sum[i] = 0.0
            for i in range(m):
                xi, yi = xy[b, idx[i], 0], xy[b, idx[i], 1]
                rx, ry = ref_xy[b, idx[i], 0], ref_xy[b, idx[i], 1]
                for j in range(i + 1, m):
                    ex, ey = xi - xy[b, idx[j], 0], yi - xy[b, idx[j], 1]
                    fx, fy = rx - ref_xy[b, idx[j], 0], ry - ref_xy[b, idx[j], 1]
                    dd, dr = ex * ex + ey * ey, fx * fx + fy * fy
                    if dd >= rho2 * rho2 and dr >= rho2 * rho2:
                        continue
                    w = _bump(math.sqrt(dd), rho1, rho2)
                    delta = w - _bump(math.sqrt(dr), rho1, rho2)
                    row_abs[i] += abs(delta)
                    row_abs[j] += abs(delta)
                    row_sum[i] += delta
                    row_sum[j] += delta
                    if w > 0.0:
                        ei[n_e], ej[n_e], ew[n_e] = i, j, w
                        n_e += 1
            shift = 0.0
            for i in range(m):
                shift = max(shift, row_abs[i] + abs(row_sum[i]))
            shift += 2e-12 * m  # rounding of the bisection and of the sums (‖L‖ ≤ 2(m − 1))
            b1, b2 = ref_lam[b, 0] - shift, ref_lam[b, 1] - shift
            for c in range(TRACK_BLOCK):
                for i in range(m):
                    s[i, c] = vec[b, c, idx[i]]
            cols = _orthonormal_columns(s, m, TRACK_BLOCK, 0)
            tracked = cols == TRACK_BLOCK
            have_p = False
            for it in range(iters + 1):
                if not tracked:
                    break
                if it > 0:  # the LOBPCG basis [X, R, P]
                    for c in range(TRACK_BLOCK):
                        for i in range(m):
                            s[i, c] = xs[i, c]
                            s[i, TRACK_BLOCK + c] = axs[i, c] - vals[c] * xs[i, c]
                            if have_p:
                                s[i, 2 * TRACK_BLOCK + c] = ps[i, c]
                    cols = _orthonormal_columns(s, m, 3 * TRACK_BLOCK if have_p
                                                else 2 * TRACK_BLOCK, TRACK_BLOCK)
                for c in range(cols):
                    if it > 0 and c < TRACK_BLOCK:  # the Ritz vectors' images are known
                        for i in range(m):
                            a_s[i, c] = axs[i, c]
                    else:
                        _laplacian_times(ei, ej, ew, n_e, m, s, c, a_s, c)
                for r in range(cols):
                    for c in range(r, cols):
                        dot = 0.0
                        for i in range(m):
                            dot += s[i, r] * a_s[i, c]
                        g[r, c] = dot
                        g[c, r] = dot
                _jacobi_eigh(g, cols, vals, cv)
                for c in range(TRACK_BLOCK):  # Ritz vectors, their images, and P
                    for i in range(m):
                        x = 0.0
                        ax = 0.0
                        pp = 0.0
                        for r in range(cols):
                            x += s[i, r] * cv[r, c]
                            ax += a_s[i, r] * cv[r, c]
                            if r >= TRACK_BLOCK:
                                pp += s[i, r] * cv[r, c]
                        xs[i, c] = x
                        axs[i, c] = ax
                        ps[i, c] = pp
                have_p = it > 0
                n11 = n22 = n12 = 0.0
                for i in range(m):
                    r1 = axs[i, 0] - vals[0] * xs[i, 0]
                    r2 = axs[i, 1] - vals[1] * xs[i, 1]
                    n11 += r1 * r1
                    n22 += r2 * r2
                    n12 += r1 * r2
                low = _certified_lower(vals[0], vals[1], n11, n22, n12, b1, b2)
                if vals[0] > 0.0 and vals[0] - low <= tol * vals[0]:
                    out[b] = vals[0]
                    for c in range(TRACK_BLOCK):
                        for i in range(m):
                            vec[b, c, idx[i]] = xs[i, c]
                    break
            else:
                tracked = False
        if tracked:
            continue
        # The full solve: view_lambda2's, plus λ3, λ4 and the vectors for the ticks after.
        _fill_laplacian(xy, b, idx, m, rho1, rho2, a)
        _tridiagonalise(a, m, d, e, hv, hb, p)
        lam2 = _kth_smallest_tridiagonal(d, e, m, 2)
        out[b] = lam2
        solved[b] = True
        ref_lam[b, 0] = -1.0
        if m <= TRACK_BLOCK + 1:
            continue
        lam3 = _kth_smallest_tridiagonal(d, e, m, 3)
        lam4 = _kth_smallest_tridiagonal(d, e, m, 4)
        _inverse_iteration(d, e, m, lam2, y1, y2, False)
        _inverse_iteration(d, e, m, lam3, y2, y1, True)
        _back_transform(hv, hb, m, y1)
        _back_transform(hv, hb, m, y2)
        for i in range(n):
            ref_include[b, i] = include[b, i]
            ref_xy[b, i, 0] = xy[b, i, 0]
            ref_xy[b, i, 1] = xy[b, i, 1]
            vec[b, 0, i] = 0.0
            vec[b, 1, i] = 0.0
        for i in range(m):
            vec[b, 0, idx[i]] = y1[i]
            vec[b, 1, idx[i]] = y2[i]
        ref_lam[b, 0], ref_lam[b, 1] = lam3, lam4
    return out


@numba.njit(cache=True)
def linkstate_estimate(xy: np.ndarray, stamp: np.ndarray, frame: int, max_age: int,
                       rho1: float, rho2: float, released: np.ndarray, split: float,
                       bit_incomplete: int, bit_disconnected: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The link-state estimator stage of B agents (exchange.AgentEstimator.step, linkstate).

    Entries known (stamp ≥ 0) and at most max_age frames old are the graph; returns λ2 of it
    (view_lambda2), whether the view is complete, and the health bits: incomplete before the
    first release, disconnected when λ2 ≤ split.
    """
    n_b, n = stamp.shape
    include = np.empty((n_b, n), dtype=np.bool_)
    complete = np.ones(n_b, dtype=np.bool_)
    for b in range(n_b):
        for i in range(n):
            ok = stamp[b, i] != -1 and frame - stamp[b, i] <= max_age
            include[b, i] = ok
            if not ok:
                complete[b] = False
    lam = view_lambda2(xy, include, rho1, rho2)
    health = np.zeros(n_b, dtype=np.int64)
    for b in range(n_b):
        if not complete[b] and not released[b]:
            health[b] |= bit_incomplete
        if lam[b] <= split:
            health[b] |= bit_disconnected
    return lam, complete, health


def warm() -> None:
    """Compile (or load from the cache) the kernels with the argument types the tick uses:
    those an agent needs (tick, λ2 of a view); agent.sim.kernels.warm adds the simulator's."""
    own = np.zeros((1, 3))
    xy = np.array([[[0.5, 0.0], [0.0, 0.5]]])
    ok = np.ones((1, 2), dtype=np.bool_)
    one = np.ones(1)
    yes = np.ones(1, dtype=np.bool_)
    all_finite(own, xy, own)
    tick_terms(own, xy, ok, np.zeros((1, 0, 2)), one, np.zeros((1, 2)), one,
               yes, yes, yes, yes, np.zeros((1, 2)), one, True, True,
               0.7, 2.3, 0.4, 0.9, 1.0, 1.0, 0.5, 0.05, 1e-12, 1.0, 1.0, 0.3, 1.0, 1.0)
    view_lambda2(np.zeros((1, 3, 2)), np.ones((1, 3), dtype=np.bool_), 0.7, 2.3)
    linkstate_estimate(np.zeros((1, 3, 2)), np.zeros((1, 3), dtype=np.int64), 0, 1, 0.7, 2.3,
                       np.zeros(1, dtype=np.bool_), 1e-6, 16, 32)
    five = np.array([[[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.5, 0.0], [2.0, 0.0]]])
    state = (np.zeros((1, TRACK_BLOCK, 5)), np.zeros((1, 5, 2)), np.zeros((1, 5), dtype=np.bool_),
             np.full((1, 2), -1.0), np.zeros(1, dtype=np.bool_))
    for _ in range(2):  # the full solve, then a tracked one
        tracked_lambda2(five, np.ones((1, 5), dtype=np.bool_), 0.7, 2.3, 1e-6, 6, *state)
