"""Reference (numpy) tick: `_fleet_tick` as it was before the compiled kernels (43a158d).

Kept only to check the production path (agent.core.kernels inside agent.core.tick) against
(tests/test_kernels.py); no shell uses it. Same inputs as agent.core.tick.fleet_tick, and
outputs with the same field names. Frozen: it imports nothing from agent.core.tick. The
release test, the peer compaction and the parameters the production TickParams derives
(formation gain, restart state, estimator matrices) are written out here from their
definitions, so the production versions are compared with this one, not with themselves.
The control law's numpy form is tests/reference_law.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from fiedler.agent.core.connectivity import det_gain, global_logdet_gradient
from fiedler.agent.core.estimator import consensus_weights, estimator_step, lambda2_estimate
from fiedler.agent.core.graph import bump, bump_terms, bump_value
from fiedler.agent.core.health import HEALTH_RESET

from tests.reference_law import (
    avoidance_coefficients,
    connectivity_gain,
    gradient_coefficients,
    local_leverage,
    unicycle_command,
)

FloatArray = np.ndarray
BoolArray = np.ndarray

FAR = 1.0e6  # [m] where invalid peers are parked so they never count as neighbours
COMPACT_ABOVE = 16  # peers: above this many, drop those out of reach first
SPLIT_BUMP_ABOVE = 2048  # distance-matrix entries: above this, ψ'/ψ on the k–j row only


@dataclass(frozen=True)
class RefState:
    """The AgentState after a reference tick."""

    est: FloatArray
    released: BoolArray
    hist: FloatArray
    ticks: int
    n_new: np.ndarray


@dataclass(frozen=True)
class RefDiagnostics:
    """FleetDiagnostics of a reference tick (no packed kernel rows)."""

    lambda2_hat: FloatArray
    lambda2_used: FloatArray
    beta2: FloatArray
    n_neighbors: np.ndarray
    released: BoolArray
    pose_ok: BoolArray
    tau_c: FloatArray
    tau_f: FloatArray
    tau_a: FloatArray
    tau: FloatArray
    e_theta: FloatArray
    v: FloatArray
    omega: FloatArray
    estimator_reset: BoolArray
    trusted: BoolArray
    health: np.ndarray


@dataclass(frozen=True)
class RefOutput:
    """FleetOutput of a reference tick."""

    v: FloatArray
    omega: FloatArray
    tau: FloatArray  # (B, 2) saturated to v_max, zero when holding
    state: RefState
    diag: RefDiagnostics


def reference_fleet_tick(own_pose, peer_xy, peer_est, peer_valid, params, state,
                         lambda2_override=None, obstacle_xy=None, estimate=None) -> RefOutput:
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _fleet_tick(own_pose, peer_xy, peer_est, peer_valid, params, state,
                           lambda2_override, obstacle_xy, estimate)


def reference_view_lambda2(xy, include, rho1, rho2):
    """linkstate.view_lambda2 before the kernel: eigvalsh of the padded Laplacian."""
    diff = xy[:, :, None, :] - xy[:, None, :, :]
    dist = np.sqrt((diff * diff).sum(-1))
    w = bump(dist, rho1, rho2)
    both = include[:, :, None] & include[:, None, :]
    w = np.where(both, w, 0.0)
    n = xy.shape[1]
    diag = np.arange(n)
    w[:, diag, diag] = 0.0
    lap = -w
    lap[:, diag, diag] = np.where(include, w.sum(-1), 2.0 * n + 1.0)
    eig = np.linalg.eigvalsh(lap)
    lam2 = eig[:, 1] if n > 1 else np.zeros(xy.shape[0])
    return np.where(include.sum(-1) >= 2, lam2, 0.0)


def restart_state(robot_ids) -> FloatArray:
    """Where a diverged estimator restarts: y = ±0.5 by id parity (odd +), s = (y, y, y², 0, 0).

    Non-zero and not a constant vector, so the power iteration escapes (docs/maths.md §1.2).
    """
    y0 = np.array([0.5 if rid % 2 else -0.5 for rid in robot_ids])
    return np.column_stack([y0, y0, y0 * y0, np.zeros_like(y0), np.zeros_like(y0)])


def nearby_peers(own_xy, peer_xy, peer_est, valid, reach):
    """Keep, per agent and in id order, only valid peers closer than `reach` [m].

    Peers beyond max(ρ2, R) change no term of τ_k. Up to COMPACT_ABOVE peers, and when every
    valid peer is in reach, the arrays are returned as they are.
    """
    if valid.shape[-1] <= COMPACT_ABOVE:
        return peer_xy, peer_est, valid
    dist2 = np.where(valid, ((peer_xy - own_xy[:, None, :]) ** 2).sum(-1), np.inf)
    keep = valid & (dist2 < reach * reach)
    width = int(keep.sum(-1).max()) if keep.size else 0
    if width == keep.shape[-1]:
        return peer_xy, peer_est, valid
    out_xy = np.zeros((keep.shape[0], width, 2))
    out_est = np.zeros((keep.shape[0], width, peer_est.shape[-1]))
    out_ok = np.zeros((keep.shape[0], width), dtype=bool)
    for b in range(keep.shape[0]):
        kept = np.flatnonzero(keep[b])  # ascending: id order
        dropped = np.flatnonzero(~keep[b])[: width - kept.size]  # padding, marked invalid
        cols = np.concatenate([kept, dropped])
        out_xy[b], out_est[b] = peer_xy[b, cols], peer_est[b, cols]
        out_ok[b, : kept.size] = True
    return out_xy, out_est, out_ok


def release_test(p, released, hist, n_new, ticks, lam_hat, pest, nb, own_ok, lambda2_override,
                 estimate, advanced):
    """The release test (docs/maths.md §1.3): (released, hist) after this tick.

    Each new estimate enters a window of the last window_ticks new ones. A robot is released
    (and stays so) once its pose is usable, the hold time is over, λ̂2 > 0, λ̂2 varied by at
    most tolerance·|λ̂2| over a full window, and every neighbour's λ̂2 is within
    neighbor_tolerance·|λ̂2| of its own. An estimator stage supplies the neighbour condition
    (agree), and an exact one (settle False) needs no window. Laws that do not use λ̂2
    (oracle, IV.2, Section III) wait for the hold time alone.
    """
    hist = hist.copy()
    for b in np.flatnonzero(advanced):
        hist[b, n_new[b] % p.window_ticks] = lam_hat[b]
    held = ticks >= p.hold_ticks
    if lambda2_override is not None or p.mode != "decentralized":
        ready = np.full(lam_hat.shape, held)
    else:
        if estimate is not None and not estimate.settle:
            settled = np.ones(lam_hat.shape, dtype=bool)
        else:  # a window with a NaN (not yet full) is not settled
            settled = hist.max(-1) - hist.min(-1) <= p.tolerance * np.abs(lam_hat)
        if estimate is not None:
            agree = estimate.agree
        else:
            nb_lam = lambda2_estimate(pest, p.gains)
            close = np.abs(nb_lam - lam_hat[:, None]) <= p.neighbor_tolerance * np.abs(
                lam_hat)[:, None]
            agree = np.all(close | ~nb, axis=-1)
        ready = held & settled & agree & (lam_hat > 0.0)
    return released | (ready & own_ok), hist


def _unicycle(
    p, tau: FloatArray, own: FloatArray, move: BoolArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """IV.18–IV.20 per moving agent; zero for the others. Also τ saturated to v_max."""
    n_b = tau.shape[0]
    v = np.zeros(n_b)
    omega = np.zeros(n_b)
    e_theta = np.zeros(n_b)
    tau_sat = np.zeros((n_b, 2))
    for b in np.flatnonzero(move):
        tx, ty = float(tau[b, 0]), float(tau[b, 1])
        v[b], omega[b], e_theta[b] = unicycle_command(
            tx,
            ty,
            float(own[b, 2]),
            k_p=p.k_p,
            K_theta=p.K_theta,
            v_max=p.v_max,
            omega_max=p.omega_max,
            v_sign=p.v_sign,
        )
        norm = math.hypot(tx, ty)
        scale = p.v_max / norm if norm > p.v_max else 1.0
        if math.isfinite(norm):
            tau_sat[b] = (tx * scale, ty * scale)
    return v, omega, e_theta, tau_sat


def _fleet_tick(
    own_pose: FloatArray,
    peer_xy: FloatArray,
    peer_est: FloatArray,
    peer_valid: BoolArray,
    p,
    state,
    lambda2_override: FloatArray | None,
    obstacle_xy: FloatArray | None,
    estimate,
) -> RefOutput:
    if np.isfinite(own_pose.sum() + peer_xy.sum() + peer_est.sum()):  # the usual case
        own_ok = np.ones(own_pose.shape[0], dtype=bool)
        valid, own = peer_valid, own_pose
    else:
        own_ok = np.isfinite(own_pose.sum(-1))
        valid = peer_valid & np.isfinite(peer_xy.sum(-1) + peer_est.sum(-1))
        own = np.where(own_ok[:, None], own_pose, 0.0)
        peer_xy = np.where(valid[..., None], peer_xy, FAR)
        peer_est = np.where(valid[..., None], peer_est, 0.0)
    peer_xy, peer_est, valid = nearby_peers(own[:, :2], peer_xy, peer_est, valid, max(p.rho2, p.R))
    n_b, n_m = valid.shape
    all_valid = bool(valid.all())

    # Every distance among {k} ∪ peers, and the bump terms of all of them, in one pass.
    nodes = np.empty((n_b, n_m + 1, 2))
    nodes[:, 0] = own[:, :2]
    nodes[:, 1:] = peer_xy if all_valid else np.where(valid[..., None], peer_xy, FAR)
    diff = nodes[:, :, None, :] - nodes[:, None, :, :]
    dist = np.sqrt((diff * diff).sum(-1))
    d = dist[:, 0, 1:]
    if dist.size <= SPLIT_BUMP_ABOVE:  # one call: cheapest for a single agent
        psi, log_slope_all = bump_terms(dist, p.rho1, p.rho2)
        log_slope = log_slope_all[:, 0, 1:]
    else:  # ψ'/ψ is only needed on the k–j row: half the exp() work for large fleets
        psi = bump_value(dist, p.rho1, p.rho2)
        log_slope = bump_terms(d, p.rho1, p.rho2)[1]
    rel = diff[:, 0, 1:, :]  # x_k − x_j
    nb = valid & (d < p.rho2)
    pest = peer_est if all_valid else np.where(valid[..., None], peer_est, 0.0)

    # λ2 estimate: from an estimator stage, or one synchronous Yang step on peer_est here.
    if estimate is None:
        a = psi[:, 0, 1:] * nb
        if p.consensus == "smooth":
            c = bump_value(d, p.consensus_rho1, p.rho2) * nb
        else:
            c = consensus_weights(d, p.rho1, p.rho2, p.consensus, p.consensus_rho1) * nb
        est = estimator_step(state.est, pest, a, c, p.gains, p.dt, p.substeps)
        if not own_ok.all():
            est = np.where(own_ok[:, None], est, state.est)
        advanced = own_ok
        health = np.zeros(n_b, dtype=np.int64)
    else:
        est, advanced, health = estimate.est, estimate.advanced & own_ok, estimate.health.copy()
    est_reset = np.zeros(n_b, dtype=bool)
    released0, hist0 = state.released, state.hist
    if not np.isfinite(est.sum()):
        # A diverged estimator (e.g. far too much message delay, docs/maths.md §1.5) must not
        # leave the robot stuck: restart it from a non-zero state and hold until it re-settles.
        est_reset = ~np.all(np.isfinite(est), axis=-1)
        est = np.where(est_reset[:, None], restart_state(p.robot_ids), est)
        health |= np.where(est_reset, HEALTH_RESET, 0)
        released0 = released0 & ~est_reset
        hist0 = np.where(est_reset[:, None], np.nan, hist0)
    if estimate is None or p.kind == "yang":
        lam_hat = lambda2_estimate(est, p.gains)
    else:
        lam_hat = estimate.lam_hat
    lam_used = lam_hat if lambda2_override is None else np.asarray(lambda2_override, float)

    ticks = state.ticks + 1
    if released0.all():
        released, hist = released0, hist0
    else:
        released, hist = release_test(p, released0, hist0, state.n_new, ticks, lam_hat, pest,
                                      nb, own_ok, lambda2_override, estimate, advanced)
    trusted = (health == 0) | (lambda2_override is not None)

    # Connectivity (IV.3a/b or IV.2 / Section III) and avoidance (IV.15) as weights on x_k − x_j.
    if p.mode == "decentralized":
        lev = local_leverage(
            psi[:, 0, 1:],
            psi[:, 1:, 1:],
            nb,
            local_graph=p.local_graph,
            weight_floor=p.weight_floor,
        )
        beta2 = connectivity_gain(lam_used, p.alpha_bar, p.lambda_floor)
        coef_c = (-p.k_c * beta2)[:, None] * gradient_coefficients(lev, log_slope, d)
        tau_c = (coef_c[..., None] * rel).sum(-2)
    else:
        beta2, tau_c = _centralized_terms(p, nodes, valid)
    coef_a = -p.k_a * avoidance_coefficients(d * d, valid, p.r, p.R)
    tau_a = (coef_a[..., None] * rel).sum(-2)
    if obstacle_xy is not None and obstacle_xy.shape[1] > 0:
        tau_a = tau_a + _obstacle_push(own, obstacle_xy, p)
    tau_f = np.where(p.has_goal, -p.k_f, 0.0)[:, None] * (own[:, :2] - p.goals)
    tau = tau_c + tau_f + tau_a

    move = released & own_ok & ~p.pinned & trusted
    v, omega, e_theta, tau_sat = _unicycle(p, tau, own, move)

    new_state = RefState(
        est=est, released=released, hist=hist, ticks=ticks, n_new=state.n_new + advanced
    )
    diag = RefDiagnostics(
        lambda2_hat=lam_hat,
        lambda2_used=lam_used,
        beta2=beta2,
        n_neighbors=nb.sum(-1),
        released=released,
        pose_ok=own_ok,
        tau_c=tau_c,
        tau_f=tau_f,
        tau_a=tau_a,
        tau=tau,
        e_theta=e_theta,
        v=v,
        omega=omega,
        estimator_reset=est_reset,
        trusted=trusted,
        health=health,
    )
    return RefOutput(v=v, omega=omega, tau=tau_sat, state=new_state, diag=diag)


def _centralized_terms(p, nodes: FloatArray, valid: BoolArray) -> tuple[FloatArray, FloatArray]:
    n_b = nodes.shape[0]
    beta = np.zeros(n_b)
    tau_c = np.zeros((n_b, 2))
    for b in range(n_b):
        g_b, det_m = global_logdet_gradient(
            nodes[b, 0], nodes[b, 1:][valid[b]], p.rho1, p.rho2, weight_floor=p.weight_floor
        )
        beta[b] = -1.0 if p.mode == "logdet" else det_gain(det_m, p.alpha_bar_det, p.alpha_lower)
        tau_c[b] = -p.k_c * beta[b] * g_b
    return beta, tau_c


def _obstacle_push(own: FloatArray, obstacle_xy: FloatArray, p) -> FloatArray:
    """−k_a ∇V_a (IV.15) of static obstacles (B, K, 2) on every agent; NaN rows ignored."""
    rel = own[:, None, :2] - obstacle_xy
    d2 = (rel * rel).sum(-1)
    coef = -p.k_a * avoidance_coefficients(d2, np.isfinite(d2), p.r, p.R)
    return (np.where(np.isfinite(rel), rel, 0.0) * coef[..., None]).sum(-2)
