"""Compiled kernels of the simulator (numba): message delivery, the world's step, det M, d_min.

Only `fiedler simulate` (agent.sim.simulator) runs these; the agent's kernels are in
agent.core.kernels, and `warm()` here compiles both. tests/test_kernels.py checks the world
step against the loopback bridge's functions, det M against the numpy matrix-tree minor and
the delivery's view merge against linkstate.merge_views.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numba
import numpy as np
from fiedler.agent.core import kernels as core_kernels
from fiedler.agent.core import spectrum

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


# ---------------------------------------------------------------------------------------------
# The released fleet's ticks, compiled (issue 19). Once every robot of a batched link-state
# run is released, a tick is: the mocap frame, delivery, each view's λ2, the true λ2 and d_min,
# the control law, publication and the world's step, with no decision left to Python. These
# run K ticks per call with the arithmetic of the Python tick in agent.sim.simulator (the same
# kernels, called in the same order), which tests/test_sim_block.py holds bit for bit.


@numba.njit(cache=True)
def _block_frame(k: int, step: int, x: np.ndarray, noise: np.ndarray, pos_noise: bool,
                 rad_noise: bool, meas: np.ndarray, out_pose: np.ndarray) -> bool:
    """Tick k's true poses into out_pose and its mocap frame into meas; False (nothing
    changed) when a true pose is not finite: the Python tick handles that."""
    n = x.shape[0]
    for i in range(n):
        for c in range(3):
            if not math.isfinite(x[i, c]):
                return False
    for i in range(n):
        for c in range(3):
            out_pose[k, i, c] = x[i, c]
            meas[i, c] = x[i, c]
        if pos_noise:
            meas[i, 0] += noise[k, i, 0]
            meas[i, 1] += noise[k, i, 1]
        if rad_noise:
            meas[i, 2] += noise[k, i, 2]
    return True


@numba.njit(cache=True)
def _block_views(step: int, meas: np.ndarray, arrive: np.ndarray, pos_tick: np.ndarray,
                 ring_pos: np.ndarray, reach2: float, rx_xy: np.ndarray, rx_frame: np.ndarray,
                 view_xy: np.ndarray, view_stamp: np.ndarray, ring_vxy: np.ndarray,
                 ring_vstamp: np.ndarray, max_age_view: int, include: np.ndarray) -> None:
    """Delivery, each agent's own pose into its view, and the view's fresh entries."""
    n = meas.shape[0]
    deliver(step, arrive, pos_tick, ring_pos, meas, reach2, rx_xy, rx_frame, True, view_xy,
            view_stamp, ring_vxy, ring_vstamp)
    for i in range(n):
        view_xy[i, i, 0], view_xy[i, i, 1] = meas[i, 0], meas[i, 1]
        view_stamp[i, i] = step
    for b in range(n):
        for i in range(n):
            st = view_stamp[b, i]
            include[b, i] = st != -1 and step - st <= max_age_view


@numba.njit(cache=True)
def _block_law(k: int, step: int, meas: np.ndarray, lam: np.ndarray, split: float,
               bit_disconnected: int, rx_xy: np.ndarray, rx_frame: np.ndarray, max_age_rx: int,
               others: np.ndarray, released: np.ndarray, goals: np.ndarray, fgain: np.ndarray,
               movable: np.ndarray, no_obstacles: np.ndarray, no_tau_c: np.ndarray,
               no_beta: np.ndarray, induced: bool, ka: np.ndarray, cache: tuple,
               out_lam: np.ndarray, out_health: np.ndarray, out_cmd: np.ndarray,
               out_packed: np.ndarray) -> None:
    """The released fleet's control step (simulator._tick_batched with link state's estimate:
    health, trust, kernels.tick_terms) into tick k's rows."""
    n, m = others.shape
    peer_xy = np.empty((n, m, 2))
    valid = np.empty((n, m), dtype=np.bool_)
    trusted = np.empty(n, dtype=np.bool_)
    own_ok = np.ones(n, dtype=np.bool_)
    for b in range(n):
        for q in range(m):
            j = others[b, q]
            peer_xy[b, q, 0], peer_xy[b, q, 1] = rx_xy[b, j, 0], rx_xy[b, j, 1]
            valid[b, q] = rx_frame[b, j] >= 0 and step - 1 - rx_frame[b, j] < max_age_rx
        h = bit_disconnected if lam[b] <= split else 0
        out_health[k, b] = h
        out_lam[k, b] = lam[b]
        trusted[b] = h == 0
    out = core_kernels.tick_terms(
        meas, peer_xy, valid, no_obstacles, lam, goals, fgain, released, own_ok, movable,
        trusted, no_tau_c, no_beta, True, induced, ka[0], ka[1], ka[2], ka[3], ka[4], ka[5],
        ka[6], ka[7], ka[8], ka[9], ka[10], ka[11], ka[12], ka[13], cache)
    for b in range(n):
        out_cmd[k, b, 0] = out[b, core_kernels.V]
        out_cmd[k, b, 1] = out[b, core_kernels.OMEGA]
        for c in range(out.shape[1]):
            out_packed[k, b, c] = out[b, c]


@numba.njit(cache=True)
def _block_metrics(k: int, xy: np.ndarray, lam2: float, with_det: bool, rho1: float,
                   rho2: float, metrics: np.ndarray, out_l2: np.ndarray,
                   out_dmin: np.ndarray) -> None:
    """simulator.fleet_metrics of the true positions xy (N, 2), given their λ2: into metrics
    (λ2, det M, d_min, pair i, pair j) and the series' rows."""
    d, i, j = min_distance(xy)
    metrics[0] = lam2
    metrics[1] = det_m(xy, rho1, rho2) if with_det else np.nan
    metrics[2] = d
    metrics[3], metrics[4] = i, j
    out_l2[k], out_dmin[k] = lam2, d


@numba.njit(cache=True)
def _block_publish(k: int, step: int, meas: np.ndarray, view_xy: np.ndarray,
                   view_stamp: np.ndarray, pos_tick: np.ndarray, ring_pos: np.ndarray,
                   ring_vxy: np.ndarray, ring_vstamp: np.ndarray, arrive: np.ndarray,
                   latency: np.ndarray, loss_u: np.ndarray, loss_p: float, sent: bool,
                   x: np.ndarray, cmd: np.ndarray, wheel_base: np.ndarray, wheel_max: float,
                   dt: float, with_log: bool, metrics: np.ndarray, out_meas: np.ndarray,
                   out_fleet: np.ndarray, out_pair: np.ndarray) -> None:
    """Tick k's log rows, its publication (simulator._publish, no jitter) and the world's step."""
    n = meas.shape[0]
    if with_log:
        for i in range(n):
            for c in range(3):
                out_meas[k, i, c] = meas[i, c]
        out_fleet[k, 0], out_fleet[k, 1], out_fleet[k, 2] = metrics[0], metrics[1], metrics[2]
        out_pair[k, 0], out_pair[k, 1] = int(metrics[3]), int(metrics[4])
    slot = step % pos_tick.shape[0]
    pos_tick[slot] = step
    for i in range(n):
        ring_pos[slot, i, 0], ring_pos[slot, i, 1] = meas[i, 0], meas[i, 1]
        for r in range(view_stamp.shape[1]):
            ring_vxy[slot, i, r, 0] = view_xy[i, r, 0]
            ring_vxy[slot, i, r, 1] = view_xy[i, r, 1]
            ring_vstamp[slot, i, r] = view_stamp[i, r]
        for j in range(n):
            due = latency[i, j] + step
            if i == j or not sent or (loss_p > 0.0 and loss_u[k, i, j] < loss_p):
                due = -1
            arrive[slot, i, j] = due
    new = step_unicycles(x, np.ascontiguousarray(cmd[k, :, 0]),
                         np.ascontiguousarray(cmd[k, :, 1]), wheel_base, wheel_max, dt)
    for i in range(n):
        for c in range(3):
            x[i, c] = new[i, c]


@numba.njit(cache=True)
def _block_begin(k: int, step: int, x: np.ndarray, frame: tuple, wire: tuple,
                 view_xy: np.ndarray, view_stamp: np.ndarray, meas: np.ndarray,
                 include: np.ndarray, out_pose: np.ndarray) -> bool:
    """A block tick up to the views' λ2: frame, delivery, views (False: not this tick)."""
    noise, pos_noise, rad_noise, reach2, max_age_view = frame
    arrive, pos_tick, ring_pos, ring_vxy, ring_vstamp, _, rx_xy, rx_frame = wire
    if not _block_frame(k, step, x, noise, pos_noise, rad_noise, meas, out_pose):
        return False
    _block_views(step, meas, arrive, pos_tick, ring_pos, reach2, rx_xy, rx_frame, view_xy,
                 view_stamp, ring_vxy, ring_vstamp, max_age_view, include)
    return True


@numba.njit(cache=True)
def _block_end(k: int, step: int, x: np.ndarray, meas: np.ndarray, lam: np.ndarray,
               wire: tuple, view_xy: np.ndarray, view_stamp: np.ndarray, law: tuple,
               world: tuple, with_log: bool, metrics: np.ndarray, outs: tuple) -> None:
    """A block tick from the views' λ2 on: the law, the log rows, publication, the world."""
    arrive, pos_tick, ring_pos, ring_vxy, ring_vstamp, latency, rx_xy, rx_frame = wire
    (split, bit_disconnected, max_age_rx, others, released, goals, fgain, movable, no_obst,
     no_tau_c, no_beta, induced, ka, cache) = law
    state_every, loss_u, loss_p, wheel_base, wheel_max, dt = world
    (out_meas, out_lam, out_health, out_cmd, out_packed, out_fleet, out_pair, _l2,
     _dmin) = outs
    _block_law(k, step, meas, lam, split, bit_disconnected, rx_xy, rx_frame, max_age_rx,
               others, released, goals, fgain, movable, no_obst, no_tau_c, no_beta, induced,
               ka, cache, out_lam, out_health, out_cmd, out_packed)
    _block_publish(k, step, meas, view_xy, view_stamp, pos_tick, ring_pos, ring_vxy,
                   ring_vstamp, arrive, latency, loss_u, loss_p, step % state_every == 0, x,
                   out_cmd, wheel_base, wheel_max, dt, with_log, metrics, out_meas, out_fleet,
                   out_pair)


@numba.njit(cache=True)
def released_block(start: int, n_ticks: int, fleet_every: int, x: np.ndarray, frame: tuple,
                   wire: tuple, view_xy: np.ndarray, view_stamp: np.ndarray, law: tuple,
                   world: tuple, rho: tuple, with_det: bool, with_log: bool,
                   metrics: np.ndarray, out_pose: np.ndarray, outs: tuple) -> int:
    """n_ticks ticks of a released link-state fleet from tick `start`, every view's λ2 and the
    true λ2 solved exactly (view_lambda2): returns the ticks done (fewer only when a true pose
    is not finite). x, the wire, the views and metrics (λ2, det M, d_min, pair i, pair j) are
    updated in place; out_pose and outs (simulator._ReleasedBlock.run) get the ticks' rows."""
    rho1, rho2, world_rho1, world_rho2 = rho
    n = x.shape[0]
    meas = np.empty((n, 3))
    include = np.empty((n, n), dtype=np.bool_)
    ones = np.ones((1, n), dtype=np.bool_)
    for k in range(n_ticks):
        step = start + k
        if not _block_begin(k, step, x, frame, wire, view_xy, view_stamp, meas, include,
                            out_pose):
            return k
        lam = core_kernels.view_lambda2(view_xy, include, rho1, rho2)
        if step % fleet_every == 0:
            xy = np.ascontiguousarray(x[:, :2])
            lam2 = core_kernels.view_lambda2(xy.reshape(1, n, 2), ones, world_rho1,
                                             world_rho2)[0]
            _block_metrics(k, xy, lam2, with_det, world_rho1, world_rho2, metrics, outs[7],
                           outs[8])
        _block_end(k, step, x, meas, lam, wire, view_xy, view_stamp, law, world, with_log,
                   metrics, outs)
    return n_ticks


@numba.njit(cache=True)
def released_block_tracked(start: int, n_ticks: int, fleet_every: int, x: np.ndarray,
                           frame: tuple, wire: tuple, view_xy: np.ndarray,
                           view_stamp: np.ndarray, law: tuple, world: tuple, rho: tuple,
                           with_det: bool, with_log: bool, metrics: np.ndarray,
                           out_pose: np.ndarray, outs: tuple, track: tuple, views: tuple,
                           truth: tuple) -> tuple[int, int]:
    """released_block for fleets of linkstate.TRACK_FROM robots and more: each view's λ2 and
    the true λ2 tracked (kernels.tracked_lambda2 on the Lambda2Trackers' arrays `views` and
    `truth`, each linkstate.tracker_state's tuple; track = (tol, iters)), the
    bits of the trackers' calls. Returns the ticks done and the exact solves of the views."""
    rho1, rho2, world_rho1, world_rho2 = rho
    tol, iters = track
    n = x.shape[0]
    meas = np.empty((n, 3))
    include = np.empty((n, n), dtype=np.bool_)
    ones = np.ones((1, n), dtype=np.bool_)
    solves = 0
    for k in range(n_ticks):
        step = start + k
        if not _block_begin(k, step, x, frame, wire, view_xy, view_stamp, meas, include,
                            out_pose):
            return k, solves
        lam = core_kernels.tracked_lambda2(view_xy, include, rho1, rho2, tol, iters, views)
        for b in range(n):
            solves += views[4][b]
        if step % fleet_every == 0:
            xy = np.ascontiguousarray(x[:, :2])
            lam2 = core_kernels.tracked_lambda2(xy.reshape(1, n, 2), ones, rho1, rho2, tol,
                                                iters, truth)[0]
            _block_metrics(k, xy, lam2, with_det, world_rho1, world_rho2, metrics, outs[7],
                           outs[8])
        _block_end(k, step, x, meas, lam, wire, view_xy, view_stamp, law, world, with_log,
                   metrics, outs)
    return n_ticks, solves


def _keyed_on_callees(dispatcher: object, *modules: object) -> None:
    """Make a cached kernel's cache stale whenever the files of the kernels it calls change.

    numba checks a cached kernel against its own file only (the index's source stamp, a hash
    of that file), while the code it saved holds its callees compiled in: an edited core
    kernel would still run in its old form here. The stamp gets the callees' files' hashes
    too. Where numba keeps its index otherwise, the kernel is not cached at all (compiled once
    per process) rather than risk stale code.
    """
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    stamp = getattr(cache_file, "_source_stamp", None)
    if stamp is None:
        if hasattr(dispatcher, "_cache"):  # (no _cache at all: NUMBA_DISABLE_JIT, nothing cached)
            dispatcher._cache = numba.core.caching.NullCache()  # type: ignore[attr-defined]
        return
    hashes = tuple(hashlib.sha256(Path(m.__file__).read_bytes()).digest()  # type: ignore[attr-defined]
                   for m in modules)
    cache_file._source_stamp = (stamp, *hashes)


_keyed_on_callees(released_block, core_kernels, spectrum)
_keyed_on_callees(released_block_tracked, core_kernels, spectrum)
