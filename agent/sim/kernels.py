"""Compiled kernels of the simulator (numba): message delivery, the world's step, det M, d_min.

Only `fiedler simulate` (agent.sim.simulator) runs these; the agent's kernels are in
agent.core.kernels, and `warm()` here compiles both. tests/test_kernels.py checks the world
step against the loopback bridge's functions, det M against the numpy matrix-tree minor and
the delivery's view merge against linkstate.merge_views.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from fiedler.agent.core import kernels as core_kernels

_TINY = 1e-150  # as agent.core.graph._TINY


# ψ and the angle wrap are copies of agent.core.kernels' _bump and _wrap, not calls into
# them: numba's cache does not notice edits to a jitted function of another file (numba's
# "Notes on Caching", cache invalidation), so a call would keep a stale copy compiled in here.
@numba.njit(cache=True, inline="always")
def _bump(d: float, rho1: float, rho2: float) -> float:
    """ψ(d) (II.1), the logistic form of graph.bump_value."""
    s = 1.0 / max(d - rho1, _TINY) - 1.0 / max(rho2 - d, _TINY)
    return 1.0 / (1.0 + math.exp(-s))


@numba.njit(cache=True, inline="always")
def _wrap(a: float) -> float:
    """An angle into (−π, π] (unicycle.wrap_angle)."""
    w = math.atan2(math.sin(a), math.cos(a))
    return math.pi if w == -math.pi else w


@numba.njit(cache=True)
def min_distance(xy: np.ndarray) -> tuple[float, int, int]:
    """Closest pair of xy (N, 2): (distance, i, j) with i < j."""
    n = xy.shape[0]
    best, bi, bj = math.inf, 0, min(1, n - 1)
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
            d = math.sqrt(dx * dx + dy * dy)
            if d < best:
                best, bi, bj = d, i, j
    return best, bi, bj


@numba.njit(cache=True)
def det_m(xy: np.ndarray, rho1: float, rho2: float) -> float:
    """det M (II.2) of the bump-weighted graph on xy (N, 2): N times the minor L[1:, 1:]
    (matrix-tree theorem, as graph.det_reduced_laplacian), by LU with partial pivoting.
    0 when that minor is not positive (a disconnected graph)."""
    n = xy.shape[0]
    if n < 2:
        return 0.0
    m = n - 1
    a = np.zeros((m, m))
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
            w = _bump(math.sqrt(dx * dx + dy * dy), rho1, rho2)
            if i > 0:
                a[i - 1, i - 1] += w
                a[i - 1, j - 1] -= w
                a[j - 1, i - 1] -= w
            a[j - 1, j - 1] += w
    det = 1.0
    for k in range(m):
        piv, best = k, abs(a[k, k])
        for r in range(k + 1, m):
            if abs(a[r, k]) > best:
                piv, best = r, abs(a[r, k])
        if best == 0.0:
            return 0.0
        if piv != k:
            for c in range(m):
                a[k, c], a[piv, c] = a[piv, c], a[k, c]
            det = -det
        det *= a[k, k]
        for r in range(k + 1, m):
            f = a[r, k] / a[k, k]
            for c in range(k + 1, m):
                a[r, c] -= f * a[k, c]
    return n * det if det > 0.0 else 0.0


@numba.njit(cache=True)
def step_unicycles(x: np.ndarray, v: np.ndarray, omega: np.ndarray, wheel_base: np.ndarray,
                   wheel_max: float, dt: float) -> np.ndarray:
    """The world's step (unicycle.limit_wheel_speeds then integrate_unicycle, IV.17) per robot."""
    n = x.shape[0]
    new = np.empty_like(x)
    for k in range(n):
        vk, wk = v[k], omega[k]
        half = 0.5 * wheel_base[k] * wk
        right, left = vk + half, vk - half
        peak = max(abs(right), abs(left))
        if peak > wheel_max:
            s = wheel_max / peak
            vk, wk = vk * s, wk * s
        px, py, th = x[k, 0], x[k, 1], x[k, 2]
        if abs(wk) < 1e-9:
            c, s = math.cos(th), math.sin(th)
            new[k, 0], new[k, 1] = px + vk * dt * c, py + vk * dt * s
            new[k, 2] = _wrap(th + wk * dt)
        else:
            th1 = th + wk * dt
            rad = vk / wk
            new[k, 0] = px + rad * (math.sin(th1) - math.sin(th))
            new[k, 1] = py - rad * (math.cos(th1) - math.cos(th))
            new[k, 2] = _wrap(th1)
    return new


@numba.njit(cache=True)
def deliver(step: int, arrive: np.ndarray, ring_tick: np.ndarray, ring_pos: np.ndarray,
            measured: np.ndarray, reach2: float, rx_xy: np.ndarray, rx_frame: np.ndarray,
            merge: bool, view_xy: np.ndarray, view_stamp: np.ndarray, ring_vxy: np.ndarray,
            ring_vstamp: np.ndarray) -> None:
    """The simulator's message delivery of one tick, in place, oldest publication first.

    arrive (D, N, N): tick at which receiver i gets sender j's copy of ring slot d. A copy is
    used only from a sender within reach (reach2 = reach² [m²], its position in the message,
    the rule of AgentEstimator.receive): then the receiver keeps the sender's position if
    newer (rx_xy, rx_frame) and, with `merge`, merges the sender's link-state view
    (ring_vxy, ring_vstamp) into its own robot by robot, newest stamp first (merge_views).
    """
    depth, n, _ = arrive.shape
    n_rob = view_stamp.shape[1]
    order = np.argsort(ring_tick, kind="mergesort")
    for o in range(depth):
        slot = order[o]
        tick = ring_tick[slot]
        for i in range(n):
            mx, my = measured[i, 0], measured[i, 1]
            for j in range(n):
                if arrive[slot, i, j] != step:
                    continue
                gx, gy = ring_pos[slot, j, 0] - mx, ring_pos[slot, j, 1] - my
                if not gx * gx + gy * gy < reach2:
                    continue
                if tick > rx_frame[i, j]:
                    rx_frame[i, j] = tick
                    rx_xy[i, j, 0] = ring_pos[slot, j, 0]
                    rx_xy[i, j, 1] = ring_pos[slot, j, 1]
                if merge:
                    for r in range(n_rob):
                        st = ring_vstamp[slot, j, r]
                        if st > view_stamp[i, r]:
                            view_stamp[i, r] = st
                            view_xy[i, r, 0] = ring_vxy[slot, j, r, 0]
                            view_xy[i, r, 1] = ring_vxy[slot, j, r, 1]


def warm(tracked: bool = False) -> None:
    """Compile (or load from the cache) the agent's kernels and the simulator's (tracked: also
    the tracked λ2 of large views, core_kernels.warm)."""
    core_kernels.warm(tracked)
    min_distance(np.zeros((3, 2)))
    det_m(np.zeros((3, 2)), 0.7, 2.3)
    ar = np.full((2, 2, 2), -1, dtype=np.int64)
    deliver(0, ar, np.zeros(2, dtype=np.int64), np.zeros((2, 2, 2)), np.zeros((2, 3)), 1.0,
            np.zeros((2, 2, 2)), np.zeros((2, 2), dtype=np.int64), True, np.zeros((2, 2, 2)),
            np.zeros((2, 2), dtype=np.int64), np.zeros((2, 2, 2, 2)),
            np.zeros((2, 2, 2), dtype=np.int64))
    step_unicycles(np.zeros((2, 3)), np.ones(2), np.ones(2), np.ones(2), 0.5, 0.01)
