"""λ2 of link-state views (II.1–II.2), compiled (numba): exactly, and tracked with a certificate.

`view_lambda2` solves each view exactly: Householder tridiagonalisation of the included nodes'
bump Laplacian, then Sturm-count bisection (equal to eigvalsh to ~1e-15·‖L‖,
tests/test_kernels.py). `tracked_lambda2` keeps each view's Ritz pair from tick to tick and
returns a λ2 certified within a relative tolerance, falling back to the exact solve
(docs/decisions.md §39, tests/test_sim_scale.py). `linkstate_estimate` is the link-state stage
of B agents around the exact solve. agent.core.kernels re-exports all three.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_TINY = 1e-150  # as agent.core.graph._TINY


# A copy of agent.core.kernels' _bump, not a call into it: numba's cache does not notice edits
# to a jitted function of another file (numba's "Notes on Caching"), as in agent.sim.kernels.
@numba.njit(cache=True, inline="always")
def _bump(d: float, rho1: float, rho2: float) -> float:
    """ψ(d) (II.1), the logistic form of graph.bump_value."""
    s = 1.0 / max(d - rho1, _TINY) - 1.0 / max(rho2 - d, _TINY)
    return 1.0 / (1.0 + math.exp(-s))


@numba.njit(cache=True)
def _kth_smallest_tridiagonal(diag: np.ndarray, off: np.ndarray, n: int, k: int) -> float:
    """The k-th smallest eigenvalue of the symmetric tridiagonal (diag, off), k ≥ 1, by
    Sturm-count bisection, then Newton on det(T − μI) once λ_k is alone in the bracket, to
    full precision.

    Newton's step μ − det/det' = μ − 1/Σ q_i'/q_i comes with the Sturm count of the same
    LDLᵀ pivots q_i, so each step also narrows the bracket; a step that leaves the bracket
    is a bisection instead. A multiple λ_k is never alone: it is bisected to the end.
    """
    lo, hi = math.inf, -math.inf
    for i in range(n):  # Gershgorin: every eigenvalue lies in [lo, hi]
        rad = (abs(off[i - 1]) if i > 0 else 0.0) + (abs(off[i]) if i < n - 1 else 0.0)
        lo = min(lo, diag[i] - rad)
        hi = max(hi, diag[i] + rad)
    lo -= 1e-300 + 1e-15 * abs(lo)
    hi += 1e-300 + 1e-15 * abs(hi)
    scale = max(abs(lo), abs(hi), 1e-300)
    pivmin = 1e-300
    below_lo, below_hi = 0, n  # eigenvalues < lo, < hi
    mid = 0.5 * (lo + hi)
    for _ in range(200):
        if not lo < mid < hi:
            mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi or hi - lo <= 4e-16 * scale:
            break
        # number of eigenvalues < mid (LDLᵀ pivots of T − mid I) and Σ q_i'/q_i
        count = 0
        q = diag[0] - mid
        dq = -1.0
        if abs(q) < pivmin:
            q = -pivmin
        if q < 0.0:
            count += 1
        slope = dq / q
        for i in range(1, n):
            r = off[i - 1] * off[i - 1] / q
            dq = -1.0 + r * dq / q
            q = diag[i] - mid - r
            if abs(q) < pivmin:
                q = -pivmin
            if q < 0.0:
                count += 1
            slope += dq / q
        if count >= k:
            hi, below_hi = mid, count
        else:
            lo, below_lo = mid, count
        if below_lo == k - 1 and below_hi == k and slope != 0.0 and math.isfinite(slope):
            step = -1.0 / slope
            if abs(step) <= 1e-16 * scale:
                return min(max(mid + step, lo), hi)
            mid += step
        else:
            mid = 0.5 * (lo + hi)
    return 0.5 * (lo + hi)


@numba.njit(cache=True)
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


@numba.njit(cache=True, inline="always")
def _dot(a: np.ndarray, ca: int, b: np.ndarray, cb: int, m: int) -> float:
    """Σ_i a[i, ca]·b[i, cb] in four running sums, which overlap where one is a chain of adds."""
    s0 = s1 = s2 = s3 = 0.0
    i = 0
    while i + 4 <= m:
        s0 += a[i, ca] * b[i, cb]
        s1 += a[i + 1, ca] * b[i + 1, cb]
        s2 += a[i + 2, ca] * b[i + 2, cb]
        s3 += a[i + 3, ca] * b[i + 3, cb]
        i += 4
    while i < m:
        s0 += a[i, ca] * b[i, cb]
        i += 1
    return (s0 + s1) + (s2 + s3)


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
        for i in range(m):
            s[i, c] -= mean
        norm0 = math.sqrt(_dot(s, c, s, c, m))
        if norm0 < 1e-300:
            continue
        for _ in range(2):
            for q in range(out):
                dot = _dot(s, q, s, c, m)
                for i in range(m):
                    s[i, c] -= dot * s[i, q]
        norm = math.sqrt(_dot(s, c, s, c, m))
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


@numba.njit(cache=True)
def _laplacian_times(ei: np.ndarray, ej: np.ndarray, ew: np.ndarray, n_e: int, m: int,
                     x: np.ndarray, c0: int, c1: int, y: np.ndarray) -> None:
    """y[:, c0:c1] ← L x[:, c0:c1] for the edge list (ei, ej, ew)[:n_e]. A run of edges from
    node i sums into a register, not into y[i] through memory: the same bits, in half the time."""
    for c in range(c0, c1):
        for i in range(m):
            y[i, c] = 0.0
        k = 0
        while k < n_e:
            i = ei[k]
            xi = x[i, c]
            acc = y[i, c]
            while k < n_e and ei[k] == i:
                j = ej[k]
                t = ew[k] * (xi - x[j, c])
                acc += t
                y[j, c] -= t
                k += 1
            y[i, c] = acc


@numba.njit(cache=True)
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
def _edges_and_drift(xy: np.ndarray, ref_xy: np.ndarray, ref_w: np.ndarray, b: int,
                     idx: np.ndarray, m: int, rho1: float, rho2: float, ei: np.ndarray,
                     ej: np.ndarray, ew: np.ndarray, row_abs: np.ndarray,
                     row_sum: np.ndarray) -> tuple[int, float]:
    """View b's edges now (pairs within ρ2: the sparse Laplacian) and ‖L − L_ref‖∞, the most
    any eigenvalue moved since the reference (Weyl), plus the sums' rounding. The reference's
    weights come from ref_w (B, N, N) when it holds them (`_reference_weights`), the same bits
    as computing them again from ref_xy."""
    n_e = 0
    rr = rho2 * rho2
    cached = ref_w.shape[1] == xy.shape[1]
    for i in range(m):
        row_abs[i] = 0.0
        row_sum[i] = 0.0
    for i in range(m):
        xi, yi = xy[b, idx[i], 0], xy[b, idx[i], 1]
        rx, ry = ref_xy[b, idx[i], 0], ref_xy[b, idx[i], 1]
        for j in range(i + 1, m):
            ex, ey = xi - xy[b, idx[j], 0], yi - xy[b, idx[j], 1]
            dd = ex * ex + ey * ey
            if cached:
                w_ref = ref_w[b, idx[i], idx[j]]
                if dd >= rr and w_ref == 0.0:
                    continue  # ψ is 0 beyond ρ2: neither an edge nor a change
                w = _bump(math.sqrt(dd), rho1, rho2) if dd < rr else 0.0
            else:
                fx, fy = rx - ref_xy[b, idx[j], 0], ry - ref_xy[b, idx[j], 1]
                dr = fx * fx + fy * fy
                if dd >= rr and dr >= rr:
                    continue
                w = _bump(math.sqrt(dd), rho1, rho2)
                w_ref = _bump(math.sqrt(dr), rho1, rho2)
            delta = w - w_ref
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
    return n_e, shift + 2e-12 * m  # rounding of the bisection and of the sums (‖L‖ ≤ 2(m − 1))


@numba.njit(cache=True)
def _reference_weights(xy: np.ndarray, b: int, idx: np.ndarray, m: int, rho1: float,
                       rho2: float, ref_w: np.ndarray) -> None:
    """ref_w[b, i, j] = ref_w[b, j, i] (robot indices) ← ψ of view b's included pairs now, as
    `_edges_and_drift` computes a reference weight from ref_xy (both halves: a row is a
    node's pairs, read in one sweep)."""
    for i in range(m):
        rx, ry = xy[b, idx[i], 0], xy[b, idx[i], 1]
        for j in range(i + 1, m):
            fx, fy = rx - xy[b, idx[j], 0], ry - xy[b, idx[j], 1]
            w = _bump(math.sqrt(fx * fx + fy * fy), rho1, rho2)
            ref_w[b, idx[i], idx[j]] = w
            ref_w[b, idx[j], idx[i]] = w


@numba.njit(cache=True)
def _certified_ritz(ei: np.ndarray, ej: np.ndarray, ew: np.ndarray, n_e: int, m: int,
                    s: np.ndarray, b1: float, b2: float, tol: float, iters: int,
                    xs: np.ndarray) -> float:
    """From the TRACK_BLOCK orthonormal columns of s, Rayleigh–Ritz and then up to `iters`
    LOBPCG steps ([X, R, P], ⟂ 1) until θ1 is certified within tol·θ1 (`_certified_lower`):
    returns θ1 with its Ritz vectors in xs, or −1 when it was not certified."""
    width = 3 * TRACK_BLOCK
    a_s = np.empty((m, width))
    axs = np.empty((m, TRACK_BLOCK))
    ps = np.empty((m, TRACK_BLOCK))
    g = np.empty((width, width))
    vals = np.empty(width)
    cv = np.empty((width, width))
    cols = TRACK_BLOCK
    for it in range(iters + 1):
        if it > 0:  # the LOBPCG basis [X, R, P]
            for c in range(TRACK_BLOCK):
                for i in range(m):
                    s[i, c] = xs[i, c]
                    s[i, TRACK_BLOCK + c] = axs[i, c] - vals[c] * xs[i, c]
                    if it > 1:
                        s[i, 2 * TRACK_BLOCK + c] = ps[i, c]
            cols = _orthonormal_columns(s, m, 3 * TRACK_BLOCK if it > 1 else 2 * TRACK_BLOCK,
                                        TRACK_BLOCK)
        if it > 0:  # the Ritz vectors' images are known
            for i in range(m):
                for c in range(TRACK_BLOCK):
                    a_s[i, c] = axs[i, c]
        _laplacian_times(ei, ej, ew, n_e, m, s, TRACK_BLOCK if it > 0 else 0, cols, a_s)
        for r in range(cols):
            for c in range(r, cols):
                g[r, c] = g[c, r] = _dot(s, r, a_s, c, m)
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
        n11 = n22 = n12 = 0.0
        for i in range(m):
            r1 = axs[i, 0] - vals[0] * xs[i, 0]
            r2 = axs[i, 1] - vals[1] * xs[i, 1]
            n11 += r1 * r1
            n22 += r2 * r2
            n12 += r1 * r2
        low = _certified_lower(vals[0], vals[1], n11, n22, n12, b1, b2)
        if vals[0] > 0.0 and vals[0] - low <= tol * vals[0]:
            return vals[0]
    return -1.0


@numba.njit(cache=True)
def _solve_and_reference(xy: np.ndarray, include: np.ndarray, b: int, idx: np.ndarray, m: int,
                         rho1: float, rho2: float, vec: np.ndarray, ref_xy: np.ndarray,
                         ref_include: np.ndarray, ref_lam: np.ndarray,
                         ref_w: np.ndarray) -> float:
    """view_lambda2's exact solve of view b (the same bits), plus λ3, λ4 and the vectors
    (inverse iteration on the tridiagonal, back through the reflectors) as its reference."""
    n = include.shape[1]
    a = np.empty((m, m))
    hv = np.empty((m, m))
    hb = np.empty(m)
    p = np.empty(m)
    d = np.empty(m)
    e = np.empty(m)
    _fill_laplacian(xy, b, idx, m, rho1, rho2, a)
    _tridiagonalise(a, m, d, e, hv, hb, p)
    lam2 = _kth_smallest_tridiagonal(d, e, m, 2)
    ref_lam[b, 0] = -1.0
    if m <= TRACK_BLOCK + 1:
        return lam2
    lam3 = _kth_smallest_tridiagonal(d, e, m, 3)
    lam4 = _kth_smallest_tridiagonal(d, e, m, 4)
    y1 = np.empty(m)
    y2 = np.empty(m)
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
    if ref_w.shape[1] == n:
        _reference_weights(xy, b, idx, m, rho1, rho2, ref_w)
    ref_lam[b, 0], ref_lam[b, 1] = lam3, lam4
    return lam2


_EPS = 2.0 ** -52


@numba.njit(cache=True)
def _scan_edges(cur_w: np.ndarray, b: int, idx: np.ndarray, m: int, edges: np.ndarray,
                ew: np.ndarray, slot: np.ndarray) -> int:
    """View b's edge list (i < j, scan order) from its weights; slot: each pair's edge or −1."""
    n_e = 0
    for i in range(m):
        for j in range(i + 1, m):
            w = cur_w[b, idx[i], idx[j]]
            at = -1
            if w > 0.0:
                edges[b, 0, n_e], edges[b, 1, n_e], ew[b, n_e] = i, j, w
                at = n_e
                n_e += 1
            slot[b, idx[i], idx[j]] = at
            slot[b, idx[j], idx[i]] = at
    return n_e


@numba.njit(cache=True)
def _reset_current(xy: np.ndarray, b: int, idx: np.ndarray, m: int, ref_w: np.ndarray,
                   kept: tuple) -> None:
    """After view b's exact solve, its current graph is the reference's (no drift)."""
    cur_xy, cur_w, drift, edges, ew, slot, count = kept
    for i in range(m):
        k = idx[i]
        cur_xy[b, k, 0], cur_xy[b, k, 1] = xy[b, k, 0], xy[b, k, 1]
        drift[b, 0, k] = 0.0
        drift[b, 1, k] = 0.0
        for j in range(m):
            cur_w[b, k, idx[j]] = ref_w[b, k, idx[j]]
    count[b, 0] = _scan_edges(cur_w, b, idx, m, edges, ew, slot)
    count[b, 1] = 0


@numba.njit(cache=True)
def _current_edges(xy: np.ndarray, b: int, idx: np.ndarray, m: int, rho1: float, rho2: float,
                   ref_w: np.ndarray, kept: tuple, moved: np.ndarray) -> tuple[int, float, bool]:
    """_edges_and_drift from the last call's graph, weighing again only moved entries' pairs:
    between deliveries a view moves in its own entry alone (m − 1 pairs, not m(m − 1)/2). Few
    moved: the row sums are updated in place, each update's rounding added to the bound
    (count[b, 1]). Returns (edges, bound, nothing moved)."""
    cur_xy, cur_w, drift, edges, ew, slot, count = kept
    c = 0
    for i in range(m):
        k = idx[i]
        moved[i] = xy[b, k, 0] != cur_xy[b, k, 0] or xy[b, k, 1] != cur_xy[b, k, 1]
        if moved[i]:
            c += 1
            cur_xy[b, k, 0], cur_xy[b, k, 1] = xy[b, k, 0], xy[b, k, 1]
    if c == 0:
        return count[b, 0], 0.0, True
    rr = rho2 * rho2
    pattern = False  # an edge appeared or vanished: the list is scanned again
    few = 4 * c <= m
    if not few:
        count[b, 1] = 0
        for i in range(m):
            drift[b, 0, idx[i]] = 0.0
            drift[b, 1, idx[i]] = 0.0
    for i in range(m):
        ki = idx[i]
        if few and not moved[i]:
            continue
        xi, yi = xy[b, ki, 0], xy[b, ki, 1]
        for j in range(0 if few else i + 1, m):
            if j == i or (few and moved[j] and j < i):
                continue  # each pair once
            kj = idx[j]
            old = w = cur_w[b, ki, kj]
            if moved[i] or moved[j]:
                ex, ey = xi - xy[b, kj, 0], yi - xy[b, kj, 1]
                dd = ex * ex + ey * ey
                w = _bump(math.sqrt(dd), rho1, rho2) if dd < rr else 0.0
                if w != old:
                    cur_w[b, ki, kj] = w
                    cur_w[b, kj, ki] = w
                    if (old == 0.0) != (w == 0.0):
                        pattern = True
                    elif w > 0.0:
                        ew[b, slot[b, ki, kj]] = w
            r = ref_w[b, ki, kj]
            if few:
                if w == old:
                    continue
                da = abs(w - r) - abs(old - r)
                ds = (w - r) - (old - r)
                count[b, 1] += 1
            else:
                ds = w - r
                da = abs(ds)
                if ds == 0.0:
                    continue
            drift[b, 0, ki] += da
            drift[b, 0, kj] += da
            drift[b, 1, ki] += ds
            drift[b, 1, kj] += ds
    if pattern:
        count[b, 0] = _scan_edges(cur_w, b, idx, m, edges, ew, slot)
    shift = 0.0
    for i in range(m):
        shift = max(shift, drift[b, 0, idx[i]] + abs(drift[b, 1, idx[i]]))
    # each in-place update rounds its two sums by at most 2ε·(m + 2) each (|row| ≤ m)
    return count[b, 0], shift + 2e-12 * m + count[b, 1] * 4.0 * _EPS * (m + 2), False


@numba.njit(cache=True)
def tracked_lambda2(xy: np.ndarray, include: np.ndarray, rho1: float, rho2: float, tol: float,
                    iters: int, state: tuple) -> np.ndarray:
    """λ2 of each view's included nodes (as view_lambda2), within tol·λ2, certified (issue 19).

    State (linkstate.tracker_state), (B, …), in place: vec (B, TRACK_BLOCK, N) the Ritz vectors;
    ref_xy (B, N, 2), ref_include (B, N) the graph of the last full solve and ref_lam (B, 2)
    its exact λ3, λ4 (< 0: no reference yet); solved (B,); ref_w (B, N, N) the reference's
    weights or (1, 1, 1); where kept, the last call's graph and value (an unmoved view returns
    it). A view whose nodes are the reference's starts from its vectors, takes up
    to `iters` LOBPCG steps on the sparse Laplacian and returns the Ritz value θ1 ≥ λ2 once
    the lower bound (`_certified_lower`, with λ3, λ4 ≥ the reference's − ‖L − L_ref‖∞, Weyl)
    is within tol·θ1. Otherwise, it makes view_lambda2's full solve (the same bits), which
    resets the reference: solved[b] = True.
    """
    vec, ref_xy, ref_include, ref_lam, solved, ref_w = state[:6]
    graph, last = state[6:13], state[13]
    edges, ew_kept = graph[3], graph[4]
    n_b, n = include.shape
    kept = graph[1].shape[1] == n
    out = np.zeros(n_b)
    idx = np.empty(n, dtype=np.int64)
    moved = np.empty(n, dtype=np.bool_)
    cap = 1 if kept else max(n * (n - 1) // 2, 1)
    ei = np.empty(cap, dtype=np.int64)
    ej = np.empty(cap, dtype=np.int64)
    ew = np.empty(cap)
    row_abs = np.empty(n)
    row_sum = np.empty(n)
    s = np.empty((n, 3 * TRACK_BLOCK))
    xs = np.empty((n, TRACK_BLOCK))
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
            if kept:
                n_e, shift, still = _current_edges(xy, b, idx, m, rho1, rho2, ref_w, graph,
                                                   moved)
                if still:  # the graph of the last call: its value
                    out[b] = last[b]
                    continue
                e_i, e_j, e_w = edges[b, 0], edges[b, 1], ew_kept[b]
            else:
                n_e, shift = _edges_and_drift(xy, ref_xy, ref_w, b, idx, m, rho1, rho2, ei,
                                              ej, ew, row_abs, row_sum)
                e_i, e_j, e_w = ei, ej, ew
            for c in range(TRACK_BLOCK):
                for i in range(m):
                    s[i, c] = vec[b, c, idx[i]]
            theta = -1.0
            if _orthonormal_columns(s, m, TRACK_BLOCK, 0) == TRACK_BLOCK:
                theta = _certified_ritz(e_i, e_j, e_w, n_e, m, s, ref_lam[b, 0] - shift,
                                        ref_lam[b, 1] - shift, tol, iters, xs)
            if theta > 0.0:
                out[b] = theta
                if kept:
                    last[b] = theta
                for c in range(TRACK_BLOCK):
                    for i in range(m):
                        vec[b, c, idx[i]] = xs[i, c]
                continue
        out[b] = _solve_and_reference(xy, include, b, idx, m, rho1, rho2, vec, ref_xy,
                                      ref_include, ref_lam, ref_w)
        solved[b] = True
        if kept and ref_lam[b, 0] >= 0.0:
            _reset_current(xy, b, idx, m, ref_w, graph)
            last[b] = out[b]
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
